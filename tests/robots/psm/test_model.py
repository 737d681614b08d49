"""The generated MuJoCo and Pinocchio models against the numpy DH reference, and real physics."""

from __future__ import annotations

import math
import subprocess
import sys
from pathlib import Path

import mujoco
import numpy as np
import pinocchio as pin
import pytest

from robots.psm import kinematics
from robots.psm.model import mjcf, urdf
from robots.psm.scene import TaskScene

ARM_JOINTS = [link.joint for link in kinematics.table().links]
N_RANDOM = 1000


@pytest.fixture(scope="module")
def mj_model() -> mujoco.MjModel:
    return mujoco.MjModel.from_xml_string(mjcf())


@pytest.fixture(scope="module")
def pin_model() -> pin.Model:
    return pin.buildModelFromXML(urdf())


def random_configurations(n: int, seed: int) -> np.ndarray:
    table = kinematics.table()
    return np.random.default_rng(seed).uniform(table.lower, table.upper, size=(n, kinematics.N_JOINTS))


def rotation_angle_rad(a: np.ndarray, b: np.ndarray) -> float:
    """The angle of aᵀ·b, accurate near zero (atan2 of the sine and the cosine)."""
    relative = a.T @ b
    sine = 0.5 * np.linalg.norm(relative - relative.T) / math.sqrt(2.0)
    return math.atan2(sine, (np.trace(relative) - 1.0) / 2.0)


def set_arm(model: mujoco.MjModel, data: mujoco.MjData, q: np.ndarray) -> None:
    for name, value in zip(ARM_JOINTS, q, strict=True):
        data.qpos[model.joint(name).qposadr[0]] = value


def test_mjcf_compiles_with_and_without_a_scene() -> None:
    bare = mujoco.MjModel.from_xml_string(mjcf(None))
    full = mujoco.MjModel.from_xml_string(mjcf(TaskScene(), n_targets=3))
    for model in (bare, full):
        assert model.opt.timestep == 0.001
        assert [model.joint(i).name for i in range(model.njnt)] == [*ARM_JOINTS, "jaw_left", "jaw_right"]
        assert [model.actuator(i).name for i in range(model.nu)] == [*ARM_JOINTS, "jaw"]
        assert {model.site(i).name for i in range(model.nsite)} == {"tool", "jaw_tip"}
        assert model.body("rcm").jntnum[0] == 0 and np.all(model.body("rcm").pos == 0)
    assert bare.ncam == 0 and bare.nmocap == 0
    assert mujoco.mj_name2id(bare, mujoco.mjtObj.mjOBJ_GEOM, "board") == -1
    assert full.ncam == 1 and full.camera("endoscope") is not None
    assert full.nmocap == 3 and [full.body(f"target{i}").mocapid[0] for i in range(3)] == [0, 1, 2]
    assert full.vis.global_.offwidth >= 640 and full.vis.global_.offheight >= 480
    # the dVRK compensates gravity: so does every moving body here
    rcm = full.body("rcm").id
    moving = [i for i in range(full.nbody) if full.body_rootid[i] == rcm and full.body_weldid[i] != 0]
    assert len(moving) == 8 and all(full.body_gravcomp[i] == 1.0 for i in moving)
    with pytest.raises(ValueError, match="n_targets"):
        mjcf(n_targets=-1)


def test_forward_kinematics_agree(mj_model: mujoco.MjModel, pin_model: pin.Model) -> None:
    """MuJoCo's site ``tool``, Pinocchio's frame ``tool`` and the numpy DH, to 1e-9 m and 1e-9 rad."""
    mj_data, pin_data = mujoco.MjData(mj_model), pin_model.createData()
    tool = pin_model.getFrameId("tool")
    worst_m = worst_rad = 0.0
    for q in random_configurations(N_RANDOM, seed=10):
        reference = kinematics.forward(q)
        set_arm(mj_model, mj_data, q)
        mujoco.mj_kinematics(mj_model, mj_data)
        site = mj_data.site("tool")
        pin.framesForwardKinematics(pin_model, pin_data, q)
        frame = pin_data.oMf[tool]
        worst_m = max(
            worst_m,
            float(np.linalg.norm(site.xpos - reference[:3, 3])),
            float(np.linalg.norm(frame.translation - reference[:3, 3])),
        )
        worst_rad = max(
            worst_rad,
            rotation_angle_rad(site.xmat.reshape(3, 3), reference[:3, :3]),
            rotation_angle_rad(frame.rotation, reference[:3, :3]),
        )
    assert worst_m < 1e-9 and worst_rad < 1e-9, (worst_m, worst_rad)


def test_rcm_stays_on_the_shaft_axis_in_both_models(mj_model: mujoco.MjModel, pin_model: pin.Model) -> None:
    """The line through frame 4 (the roll body / joint) along its z passes through the origin."""
    mj_data, pin_data = mujoco.MjData(mj_model), pin_model.createData()
    roll_body, roll_joint = mj_model.body("outer_roll").id, pin_model.getJointId("outer_roll")

    def off_axis_m(point: np.ndarray, axis: np.ndarray) -> float:
        return float(np.linalg.norm(point - (point @ axis) * axis))

    worst_m = 0.0
    for q in random_configurations(N_RANDOM, seed=13):
        set_arm(mj_model, mj_data, q)
        mujoco.mj_kinematics(mj_model, mj_data)
        pin.forwardKinematics(pin_model, pin_data, q)
        frame = pin_data.oMi[roll_joint]
        worst_m = max(
            worst_m,
            off_axis_m(mj_data.xpos[roll_body], mj_data.xmat[roll_body].reshape(3, 3)[:, 2]),
            off_axis_m(frame.translation, frame.rotation[:, 2]),
        )
    assert worst_m < 1e-12, worst_m


def test_jaw_tip_is_10_mm_along_the_jaw(mj_model: mujoco.MjModel, pin_model: pin.Model) -> None:
    mj_data, pin_data = mujoco.MjData(mj_model), pin_model.createData()
    for q in random_configurations(50, seed=11):
        tool = kinematics.forward(q)
        expected = tool[:3, 3] + 0.0102 * tool[:3, 2]
        set_arm(mj_model, mj_data, q)
        mj_data.qpos[mj_model.joint("jaw_left").qposadr[0]] = 0.5  # the opening does not move it
        mujoco.mj_kinematics(mj_model, mj_data)
        pin.framesForwardKinematics(pin_model, pin_data, q)
        np.testing.assert_allclose(mj_data.site("jaw_tip").xpos, expected, rtol=0, atol=1e-12)
        np.testing.assert_allclose(
            pin_data.oMf[pin_model.getFrameId("jaw_tip")].translation, expected, atol=1e-12
        )


def test_jacobians_agree(mj_model: mujoco.MjModel, pin_model: pin.Model) -> None:
    """``mj_jacSite``, Pinocchio's LOCAL_WORLD_ALIGNED frame Jacobian and the numpy geometric one."""
    mj_data, pin_data = mujoco.MjData(mj_model), pin_model.createData()
    tool_site, tool_frame = mj_model.site("tool").id, pin_model.getFrameId("tool")
    dofs = [mj_model.joint(name).dofadr[0] for name in ARM_JOINTS]
    linear, angular = np.zeros((3, mj_model.nv)), np.zeros((3, mj_model.nv))
    worst = 0.0
    for q in random_configurations(N_RANDOM, seed=12):
        reference = kinematics.jacobian(q)
        set_arm(mj_model, mj_data, q)
        mujoco.mj_kinematics(mj_model, mj_data)
        mujoco.mj_comPos(mj_model, mj_data)  # mj_jacSite needs the com-based frames
        mujoco.mj_jacSite(mj_model, mj_data, linear, angular, tool_site)
        from_mujoco = np.vstack([linear[:, dofs], angular[:, dofs]])
        from_pinocchio = pin.computeFrameJacobian(pin_model, pin_data, q, tool_frame, pin.LOCAL_WORLD_ALIGNED)
        worst = max(worst, np.abs(from_mujoco - reference).max(), np.abs(from_pinocchio - reference).max())
        # the jaw fingers do not move the tool point
        assert not np.any(
            linear[:, [mj_model.joint("jaw_left").dofadr[0], mj_model.joint("jaw_right").dofadr[0]]]
        )
    assert worst < 1e-9, worst


def test_joint_limits_equal_the_table(mj_model: mujoco.MjModel, pin_model: pin.Model) -> None:
    table = kinematics.table()
    for link in table.links:
        joint, actuator = mj_model.joint(link.joint), mj_model.actuator(link.joint)
        assert joint.limited[0] == 1
        np.testing.assert_array_equal(joint.range, [link.lower, link.upper])
        np.testing.assert_array_equal(actuator.ctrlrange, [link.lower, link.upper])
        assert mj_model.actuator_trntype[actuator.id] == mujoco.mjtTrn.mjTRN_JOINT
        assert actuator.trnid[0] == joint.id
    assert mj_model.jnt_type[mj_model.joint("outer_insertion").id] == mujoco.mjtJoint.mjJNT_SLIDE
    np.testing.assert_array_equal(pin_model.lowerPositionLimit, table.lower)
    np.testing.assert_array_equal(pin_model.upperPositionLimit, table.upper)
    assert list(pin_model.names)[1:] == ARM_JOINTS
    # the jaw: each finger opens by half the jaw angle, the actuator drives the angle itself
    for finger in ("jaw_left", "jaw_right"):
        np.testing.assert_allclose(mj_model.joint(finger).range, [table.jaw_lower / 2, table.jaw_upper / 2])
    np.testing.assert_array_equal(mj_model.actuator("jaw").ctrlrange, [table.jaw_lower, table.jaw_upper])


def test_the_jaw_actuator_length_is_the_jaw_angle(mj_model: mujoco.MjModel) -> None:
    data = mujoco.MjData(mj_model)
    set_arm(mj_model, data, np.array([0.0, 0.0, 0.12, 0.0, 0.0, 0.0]))
    data.ctrl[:6] = data.qpos[:6]
    data.ctrl[mj_model.actuator("jaw").id] = 0.8
    for _ in range(300):
        mujoco.mj_step(mj_model, data)
    assert data.actuator("jaw").length[0] == pytest.approx(0.8, abs=1e-3)
    left, right = data.joint("jaw_left").qpos[0], data.joint("jaw_right").qpos[0]
    assert left == pytest.approx(0.4, abs=1e-3) and right == pytest.approx(0.4, abs=1e-3)
    # opposite hinges: the two fingers' tips part, symmetric about the jaw's centre line
    tips = [data.geom_xpos[mj_model.body(finger).geomadr[0]] for finger in ("jaw_left", "jaw_right")]
    tool = data.site("tool")
    sideways = [(tip - tool.xpos) @ tool.xmat.reshape(3, 3)[:, 1] for tip in tips]
    assert sideways[0] == pytest.approx(-sideways[1], abs=1e-5) and abs(sideways[0]) > 1e-3


def test_the_scene(mj_model: mujoco.MjModel) -> None:
    scene = TaskScene()
    data = mujoco.MjData(mj_model)
    mujoco.mj_forward(mj_model, data)
    board = mj_model.geom("board")
    assert mj_model.body_weldid[board.bodyid[0]] == 0  # fixed to the world
    assert board.pos[2] + board.size[2] == pytest.approx(scene.board_top_z_m, abs=1e-12)
    np.testing.assert_allclose(board.size[:2], scene.board_half_m)
    camera = data.camera("endoscope")
    np.testing.assert_allclose(camera.xpos, scene.camera_position_m)
    look = -camera.xmat.reshape(3, 3)[:, 2]  # MuJoCo cameras look along their −z
    toward = np.subtract(scene.camera_target_m, scene.camera_position_m)
    assert look @ toward > 0 and np.linalg.norm(np.cross(look, toward / np.linalg.norm(toward))) < 1e-12
    assert camera.xmat.reshape(3, 3)[2, 1] > 0  # the image's up is the world's up side
    assert mj_model.cam_fovy[mj_model.camera("endoscope").id] == scene.camera_fovy_deg
    for i in range(10):
        target = mj_model.body(f"target{i}")
        geom = mj_model.geom(target.geomadr[0])
        assert geom.contype[0] == 0 and geom.conaffinity[0] == 0
        # parked behind the camera: out of its view
        assert (data.body(f"target{i}").xpos - camera.xpos) @ look < 0


def test_the_arm_collides_with_the_board_only(mj_model: mujoco.MjModel) -> None:
    board = mj_model.geom("board").id
    arm = [g for g in range(mj_model.ngeom) if mj_model.body_rootid[mj_model.geom_bodyid[g]] != 0]
    colliding = [g for g in arm if mj_model.geom_contype[g] or mj_model.geom_conaffinity[g]]
    assert colliding, "the arm needs geoms that touch the board"

    def collide(a: int, b: int) -> bool:
        return bool(
            mj_model.geom_contype[a] & mj_model.geom_conaffinity[b]
            or mj_model.geom_contype[b] & mj_model.geom_conaffinity[a]
        )

    assert all(collide(g, board) for g in colliding)
    assert not any(collide(a, b) for a in arm for b in arm)
    # the closed jaw's fingers overlap, and nothing is near the board: no contact at all
    data = mujoco.MjData(mj_model)
    set_arm(mj_model, data, np.array([0.2, -0.1, 0.08, 0.3, 0.5, -0.4]))
    mujoco.mj_forward(mj_model, data)
    assert data.ncon == 0


def _settle_tool_above_board(model: mujoco.MjModel, data: mujoco.MjData, clearance_m: float) -> np.ndarray:
    """The arm straight down (wrist straight) with the jaw tip ``clearance_m`` above the board."""
    q = np.zeros(6)
    # at q1 = q2 = 0 the shaft is vertical: the jaw tip is at z = 0.0065 − q3 − 0.0102
    q[2] = 0.0065 - 0.0102 - TaskScene().board_top_z_m - clearance_m
    set_arm(model, data, q)
    data.ctrl[:6] = q
    mujoco.mj_forward(model, data)
    return q


def test_pressing_into_the_board_gives_a_few_newtons(mj_model: mujoco.MjModel) -> None:
    data = mujoco.MjData(mj_model)
    q = _settle_tool_above_board(mj_model, data, clearance_m=0.002)
    board = mj_model.geom("board").id
    forces = []
    force = np.zeros(6)
    data.ctrl[2] = q[2] + 0.002 + 0.003  # a press of 3 mm
    for _ in range(1000):
        mujoco.mj_step(mj_model, data)
        total = 0.0
        for i in range(data.ncon):
            assert board in (data.contact[i].geom1, data.contact[i].geom2)
            mujoco.mj_contactForce(mj_model, data, i, force)
            total += force[0]
        forces.append(total)
    settled = np.array(forces[-200:])
    assert 1.0 < settled.mean() < 10.0, settled.mean()
    assert settled.std() < 0.01 * settled.mean()  # at rest: stable at 1 ms, no chatter
    depth_m = TaskScene().board_top_z_m - data.site("jaw_tip").xpos[2]
    assert 0.001 < depth_m < 0.004  # soft: the tip sinks in by most of the press


def test_a_position_step_settles(mj_model: mujoco.MjModel) -> None:
    """Every joint and the jaw: critically damped, within 2 % by 50 ms, the tool within 0.1 mm by 200 ms."""
    data = mujoco.MjData(mj_model)
    start = np.array([0.1, -0.1, 0.12, 0.2, 0.1, -0.1])
    set_arm(mj_model, data, start)
    data.ctrl[:6] = start
    jaw = mj_model.actuator("jaw").id
    data.ctrl[jaw] = 0.2
    for finger in ("jaw_left", "jaw_right"):
        data.joint(finger).qpos[0] = 0.1
    step = np.array([0.03, -0.03, 0.005, 0.1, 0.08, -0.08])
    data.ctrl[:6] = start + step
    data.ctrl[jaw] = 0.5
    qpos = [mj_model.joint(name).qposadr[0] for name in ARM_JOINTS]
    progress = []
    for _ in range(200):
        mujoco.mj_step(mj_model, data)
        progress.append([*((data.qpos[qpos] - start) / step), (data.actuator("jaw").length[0] - 0.2) / 0.3])
    progress_array = np.array(progress)
    assert progress_array.max() < 1.01  # no overshoot to speak of, hence no oscillation
    assert np.all(np.abs(progress_array[49] - 1.0) < 0.02), progress_array[49]
    tool_error_m = np.linalg.norm(data.site("tool").xpos - kinematics.forward(start + step)[:3, 3])
    assert tool_error_m < 1e-4


def _export(out: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "teleop_core", "psm", "export", "--out", str(out)],
        capture_output=True,
        text=True,
        timeout=120,
    )


def test_export_writes_models_that_load(tmp_path: Path) -> None:
    result = _export(tmp_path / "models")
    assert result.returncode == 0, result.stderr
    mj_model = mujoco.MjModel.from_xml_path(str(tmp_path / "models" / "psm.xml"))
    assert mj_model.nu == 7 and mj_model.geom("board") is not None
    pin_model = pin.buildModelFromUrdf(str(tmp_path / "models" / "psm.urdf"))
    assert pin_model.nq == 6 and pin_model.existFrame("tool")


@pytest.mark.parametrize("problem", ["a file", "under a file"])
def test_export_to_a_bad_folder_is_one_line_and_exit_2(tmp_path: Path, problem: str) -> None:
    blocker = tmp_path / "models.txt"
    blocker.write_text("not a folder")
    result = _export(blocker if problem == "a file" else blocker / "models")
    assert result.returncode == 2
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("telescale psm: error:") and "models.txt" in lines[0]
