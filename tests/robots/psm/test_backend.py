"""The ``psm-mujoco`` backend on real MuJoCo and Pinocchio: following Cartesian setpoints, the safety
limits and their flags, bad input, the jaw, contact forces, a whole trial, and the endoscope camera."""

from __future__ import annotations

import dataclasses
import io
import logging
import math
import threading

import numpy as np
import pytest
from PIL import Image

from robots.base import Setpoint
from robots.psm import kinematics
from robots.psm.backend import ARM_JOINTS, MAX_SUBSTEPS, RETRY_CYCLES, PsmMujoco, home_joint_positions
from robots.psm.camera import CameraError, CameraSnapshot, gl_platform
from robots.psm.config import PsmMujocoConfig
from robots.psm.scene import TaskScene
from teleop_core import plugins
from teleop_core.rotations import matrix_to_quat, quat_to_matrix

DT_S = 1e-3
SCENE = TaskScene()
HOME_QUAT = matrix_to_quat(kinematics.forward(home_joint_positions(SCENE))[:3, :3])


class Driver:
    """Runs a backend as the follower's runner does: a setpoint per cycle, then a step, on a 1 ms clock."""

    def __init__(self, backend: PsmMujoco) -> None:
        self.backend = backend
        self.now_s = 0.0
        self.clicks = 0

    def run(self, setpoint: Setpoint | None, seconds: float) -> list:
        """Step for ``seconds`` (applying ``setpoint`` every cycle, if given); the state after each."""
        states = []
        for _ in range(round(seconds / DT_S)):
            self.now_s += DT_S
            if setpoint is not None:
                self.backend.apply(dataclasses.replace(setpoint, clicks=self.clicks), self.now_s)
            self.backend.step(DT_S, self.now_s)
            states.append(self.backend.state())
        return states

    def click(self) -> None:
        self.clicks += 1


def go(position_m, orientation=HOME_QUAT, grip: float = 0.0) -> Setpoint:
    return Setpoint(position=tuple(position_m), orientation=orientation, grip=grip, engaged=True)


def rotated(quat, axis: tuple[float, float, float], angle_rad: float) -> tuple[float, float, float, float]:
    """``quat`` turned by ``angle_rad`` about ``axis`` of its own (tool) frame."""
    axis_v = np.asarray(axis, dtype=float) / np.linalg.norm(axis)
    k = np.array([[0, -axis_v[2], axis_v[1]], [axis_v[2], 0, -axis_v[0]], [-axis_v[1], axis_v[0], 0]])
    turn = np.eye(3) + math.sin(angle_rad) * k + (1 - math.cos(angle_rad)) * k @ k
    return matrix_to_quat(quat_to_matrix(quat) @ turn)


def rotation_angle_rad(a: tuple[float, ...], b: tuple[float, ...]) -> float:
    """The angle between two orientations given as quaternions."""
    return kinematics.rotation_angle_rad(quat_to_matrix(a), quat_to_matrix(b))


@pytest.fixture
def backend() -> PsmMujoco:
    return PsmMujoco(PsmMujocoConfig(camera_hz=0))


@pytest.fixture
def driver(backend: PsmMujoco) -> Driver:
    return Driver(backend)


# ---- the start and following --------------------------------------------------------------------


def test_home_puts_the_jaw_tip_at_the_box_centre_with_the_wrist_straight(backend: PsmMujoco) -> None:
    q = home_joint_positions(SCENE)
    np.testing.assert_allclose(kinematics.jaw_tip(kinematics.forward(q)), SCENE.box_center_m, atol=1e-12)
    np.testing.assert_array_equal(q[3:], 0.0)
    state = backend.state()
    np.testing.assert_allclose(state.position, SCENE.box_center_m, atol=1e-9)
    np.testing.assert_allclose(state.joint_positions, q, atol=1e-12)
    assert rotation_angle_rad(state.orientation, HOME_QUAT) < 1e-9
    assert state.flags == () and state.contact_force_n == (0.0, 0.0, 0.0) and state.grip == 0.0
    assert state.task is not None and state.task.trial == 0 and not state.task.done


def test_it_follows_a_smooth_trajectory_and_reports_measured_joints(driver: Driver) -> None:
    center = np.array(SCENE.box_center_m)
    tracking_mm = []
    for k in range(1500):
        t_s = k * DT_S
        target = center + np.array(
            [0.03 * math.sin(math.pi * t_s), 0.02 * math.sin(0.8 * math.pi * t_s), -0.01 * t_s]
        )
        (state,) = driver.run(go(target), DT_S)
        tracking_mm.append(np.linalg.norm(np.subtract(state.position, target)) * 1e3)
        assert state.flags == ()
    # the position servo lags a moving target by a few ms; once it stops, it settles on it
    assert max(tracking_mm) < 3.0
    (state,) = driver.run(go(target), 0.3)[-1:]
    np.testing.assert_allclose(state.position, target, atol=5e-5)
    # the reported joints are the physics' own: their forward kinematics is the reported tip pose
    pose = kinematics.forward(np.array(state.joint_positions))
    np.testing.assert_allclose(kinematics.jaw_tip(pose), state.position, atol=1e-9)
    assert rotation_angle_rad(matrix_to_quat(pose[:3, :3]), state.orientation) < 1e-6


def test_an_orientation_setpoint_is_followed_and_none_keeps_the_current_one(driver: Driver) -> None:
    center = np.array(SCENE.box_center_m)
    tilted = rotated(HOME_QUAT, (1.0, 0.0, 0.0), 0.4)
    state = driver.run(go(center, tilted), 1.0)[-1]
    assert rotation_angle_rad(state.orientation, tilted) < 1e-3
    state = driver.run(go(np.add(center, (0.01, 0.0, 0.0)), orientation=None), 0.5)[-1]
    assert rotation_angle_rad(state.orientation, tilted) < 1e-3
    np.testing.assert_allclose(state.position, np.add(center, (0.01, 0.0, 0.0)), atol=5e-5)


# ---- physics in real time -----------------------------------------------------------------------


def test_physics_keeps_to_the_wall_clock_and_never_catches_up_a_stall(backend: PsmMujoco) -> None:
    rng = np.random.default_rng(0)
    elapsed_s = 0.0
    for dt_s in rng.uniform(0.6e-3, 1.4e-3, size=2000):  # a jittery 1 kHz loop
        elapsed_s += dt_s
        backend.step(dt_s, elapsed_s)
    assert backend.data.time == pytest.approx(elapsed_s, abs=1e-3)
    before_s = backend.data.time
    backend.step(0.05, elapsed_s + 0.05)  # a 50 ms stall
    assert backend.data.time - before_s == pytest.approx(MAX_SUBSTEPS * 1e-3)
    backend.step(DT_S, elapsed_s + 0.051)
    assert backend.data.time - before_s == pytest.approx((MAX_SUBSTEPS + 1) * 1e-3, abs=1.1e-3)


def test_after_a_stall_the_setpoints_move_no_faster_than_the_physics_advances(backend: PsmMujoco) -> None:
    """A 10 ms cycle advances the physics MAX_SUBSTEPS (5 ms): the joints and the jaw may move 5 ms' worth."""
    driver = Driver(backend)
    center = np.array(SCENE.box_center_m)
    driver.run(go(center), 0.1)
    ctrl = backend.data.ctrl
    arm, jaw = [backend.model.actuator(name).id for name in ARM_JOINTS], backend.model.actuator("jaw").id
    before_arm, before_jaw = ctrl[arm].copy(), float(ctrl[jaw])
    # 2 rad of roll and a wide-open jaw at once, then a 10 ms stall
    backend.apply(go(center, rotated(HOME_QUAT, (0.0, 0.0, 1.0), 2.0), grip=1.0), driver.now_s)
    physics_s = backend.data.time
    backend.step(0.01, driver.now_s + 0.01)
    advanced_s = backend.data.time - physics_s
    assert advanced_s == pytest.approx(MAX_SUBSTEPS * backend.model.opt.timestep)
    moved = np.abs(ctrl[arm] - before_arm)
    limit = backend.ik.model.velocityLimit * advanced_s
    assert np.all(moved <= limit + 1e-12), (moved, limit)
    assert moved[3] == pytest.approx(limit[3])  # the roll moved as far as it may, not twice as far
    assert abs(float(ctrl[jaw]) - before_jaw) == pytest.approx(math.radians(720) * advanced_s)
    assert "joint_speed_limited" in backend.state().flags


# ---- clamping, limits and bad input ---------------------------------------------------------------


def test_a_target_outside_the_box_is_clamped_and_flagged(driver: Driver, backend: PsmMujoco) -> None:
    outside = (0.2, -0.3, 0.1)
    applied = backend.apply(go(outside), 0.0)
    np.testing.assert_allclose(
        applied.position, (SCENE.box_upper_m[0], SCENE.box_lower_m[1], SCENE.box_upper_m[2])
    )
    states = driver.run(go(outside), 1.0)
    assert all("clamped" in s.flags for s in states)
    assert np.all(np.array([s.position for s in states]) <= SCENE.box_upper_m + 1e-4)
    assert np.all(np.array([s.position for s in states]) >= SCENE.box_lower_m - 1e-4)
    np.testing.assert_allclose(states[-1].position, applied.position, atol=5e-5)
    state = driver.run(go(SCENE.box_center_m), 0.01)[-1]
    assert "clamped" not in state.flags


@pytest.mark.parametrize(
    "bad",
    [
        Setpoint(position=(math.nan, 0.0, -0.15)),
        Setpoint(position=(0.0, math.inf, -0.15)),
        Setpoint(position=(0.0, 0.0, -0.15), orientation=(math.nan, 0.0, 0.0, 1.0)),
        Setpoint(position=(0.0, 0.0, -0.15), orientation=(0.0, 0.0, 0.0, 0.0)),
        Setpoint(position=(0.0, 0.0, -0.15), grip=-math.inf),
    ],
    ids=["nan-position", "inf-position", "nan-orientation", "zero-quaternion", "inf-grip"],
)
def test_a_non_finite_setpoint_is_rejected_and_the_last_one_kept(
    driver: Driver, backend: PsmMujoco, bad: Setpoint
) -> None:
    target = np.add(SCENE.box_center_m, (0.01, 0.01, 0.0))
    good = backend.apply(go(target), 0.0)
    assert backend.apply(bad, 0.0) == good
    before = backend.state()
    state = driver.run(None, 0.5)[-1]
    assert "rejected" in state.flags
    np.testing.assert_allclose(state.position, target, atol=5e-5)  # where the good one sent it
    assert rotation_angle_rad(state.orientation, before.orientation) < 1e-3
    state = driver.run(go(target), DT_S)[-1]
    assert "rejected" not in state.flags


def test_an_unreachable_orientation_holds_the_last_good_configuration(
    driver: Driver, backend: PsmMujoco, caplog: pytest.LogCaptureFixture
) -> None:
    center = np.array(SCENE.box_center_m)
    settled = driver.run(go(center), 0.2)[-1]
    # the wrist bends at most 80°: 120° about the tool's x asks for more, whatever the roll
    beyond = rotated(HOME_QUAT, (1.0, 0.0, 0.0), math.radians(120))
    with caplog.at_level(logging.WARNING, logger="robots.psm.backend"):
        states = driver.run(go(np.add(center, (0.005, 0.0, 0.0)), beyond), 0.5)
    assert all({"ik_failed", "joint_limit"} <= set(s.flags) for s in states)
    held = np.array([s.joint_positions for s in states])
    np.testing.assert_allclose(held, np.broadcast_to(settled.joint_positions, held.shape), atol=1e-5)
    assert len([r for r in caplog.records if "IK did not converge" in r.message]) == 1  # once, not per cycle
    state = driver.run(go(np.add(center, (0.005, 0.0, 0.0))), 0.5)[-1]
    assert "ik_failed" not in state.flags
    np.testing.assert_allclose(state.position, np.add(center, (0.005, 0.0, 0.0)), atol=5e-5)


def test_holding_an_unreachable_pose_does_not_solve_the_ik_every_cycle(
    driver: Driver, backend: PsmMujoco, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A leader holding a tilt past the wrist's limits, with a hand's tremor: the IK is solved again
    only when the retry interval is up, not in every cycle (each failed solve is a warm and a cold run)."""
    solves: list[int] = []
    solve = backend.ik.solve

    def counting_solve(*args: np.ndarray) -> object:
        solves.append(round(driver.now_s / DT_S))
        return solve(*args)

    center = np.array(SCENE.box_center_m)
    driver.run(go(center), 0.1)
    monkeypatch.setattr(backend.ik, "solve", counting_solve)
    beyond = rotated(HOME_QUAT, (1.0, 0.0, 0.0), 2.1)
    tremor_m = np.random.default_rng(5).uniform(-2e-4, 2e-4, size=(500, 3))
    states = []
    for offset_m in tremor_m:
        states += driver.run(go(center + offset_m, beyond), DT_S)
    assert all("ik_failed" in s.flags for s in states)
    cycles = len(tremor_m)
    # one solve when the pose is first commanded, then one per retry interval
    assert 1 <= len(solves) <= 1 + cycles // RETRY_CYCLES, solves
    assert min(np.diff(solves), default=RETRY_CYCLES) >= RETRY_CYCLES
    # a target that moves away from the failed one is solved at once: here, back to a reachable pose
    solves.clear()
    state = driver.run(go(center), DT_S)[-1]
    assert len(solves) == 1 and "ik_failed" not in state.flags


def test_a_jump_in_orientation_is_followed_within_the_joint_speed_limits(
    driver: Driver, backend: PsmMujoco
) -> None:
    center = np.array(SCENE.box_center_m)
    driver.run(go(center), 0.1)
    turned = rotated(HOME_QUAT, (0.0, 0.0, 1.0), 2.0)  # 2 rad of roll at once
    states = driver.run(go(center, turned), 1.5)
    assert "joint_speed_limited" in states[0].flags
    q = np.array([s.joint_positions for s in states])
    speed = np.abs(np.diff(q, axis=0)) / DT_S
    limit = backend.ik.model.velocityLimit
    assert np.all(speed <= 1.05 * limit + 1e-9), speed.max(axis=0)
    assert "joint_speed_limited" not in states[-1].flags
    assert rotation_angle_rad(states[-1].orientation, turned) < 1e-3


def test_the_shaft_end_keeps_45_mm_from_the_rcm() -> None:
    """A scene whose box reaches up to the RCM: targets there are held off at the RCM limit."""
    scene = TaskScene(box_center_m=(0.0, 0.0, -0.07), box_half_m=(0.03, 0.03, 0.04), board_top_z_m=-0.1)
    config = PsmMujocoConfig(camera_hz=0, ring_diameter_m=0.04, min_height_m=0.0, max_height_m=0.02)
    backend = PsmMujoco(config, scene)
    driver = Driver(backend)
    states = driver.run(go((0.0, 0.0, -0.035)), 1.0)  # the shaft's end would be 35 mm from the RCM
    assert "rcm_limit" in states[-1].flags
    minimum_m = kinematics.table().rcm_min_distance_m
    distances = [kinematics.shaft_end_distance_m(np.array(s.joint_positions)) for s in states]
    assert min(distances) >= minimum_m - 1e-4


# ---- the jaw and contact ------------------------------------------------------------------------------


def test_the_jaw_follows_the_grip_at_the_dvrk_rate_within_its_range(
    driver: Driver, backend: PsmMujoco
) -> None:
    center = SCENE.box_center_m
    applied = backend.apply(go(center, grip=3.0), 0.0)
    assert applied.grip == kinematics.table().jaw_upper
    states = driver.run(go(center, grip=1.0), 0.5)
    rate_rad_s = math.radians(720)
    for k in (10, 50, 100):  # the command ramps at 720°/s; the jaw follows it a little behind
        assert states[k - 1].grip <= rate_rad_s * k * DT_S + 1e-3
    assert states[-1].grip == pytest.approx(1.0, abs=2e-3)


def test_pressing_into_the_board_reports_the_force_on_it(driver: Driver) -> None:
    above = (0.0, 0.0, SCENE.board_top_z_m + 0.03)
    state = driver.run(go(above), 0.5)[-1]
    assert state.contact_force_n == (0.0, 0.0, 0.0)
    # a tip commanded 3 mm into the board presses on it
    state = driver.run(go((0.0, 0.0, SCENE.board_top_z_m - 0.003)), 1.0)[-1]
    force = np.array(state.contact_force_n)
    assert force[2] < -1.0  # the tool pushes the board down
    assert np.hypot(force[0], force[1]) < 0.1 * abs(force[2])


def test_a_whole_trial_reaching_and_clicking_each_target(driver: Driver, backend: PsmMujoco) -> None:
    events = backend.take_events()
    assert [e.kind for e in events] == ["trial_start"]
    targets = np.array(events[0].targets)
    np.testing.assert_array_equal(targets, backend.task.targets)
    for target in targets:
        driver.run(go(target), 0.6)
        driver.click()
        driver.run(go(target), DT_S)
    events = backend.take_events()
    assert [e.kind for e in events] == ["click"] * 10 + ["trial_end", "task_done"]
    metrics = events[-2].metrics
    assert metrics["target_error"] < 0.5  # mm: the tip settled on each target before the click
    # targets on the board rest on it: a tip that stops at their centres never presses into it
    assert metrics["force_penalty"] == 0.0
    assert backend.finished and backend.state().task.done


# ---- configuration and the plug-in ------------------------------------------------------------------


def test_the_plug_in_takes_flat_string_options() -> None:
    backend = plugins.make_follower("psm-mujoco", {"camera_hz": "0", "trials": "2", "seed": "3"})
    assert isinstance(backend, PsmMujoco)
    assert (backend.config.trials, backend.config.seed, backend.camera_rate_hz) == (2, 3, 0.0)


@pytest.mark.parametrize(
    ("options", "field"),
    [
        ({"camera_hz": -1.0}, "camera_hz"),
        ({"camera_hz": math.nan}, "camera_hz"),
        ({"camera_width_px": 8}, "camera_width_px"),
        ({"camera_height_px": 4000}, "camera_height_px"),
        ({"jpeg_quality": 0}, "jpeg_quality"),
        ({"n_targets": 3}, "n_targets"),
        ({"ring_diameter_m": 0.5}, "ring_diameter_m"),
    ],
)
def test_bad_options_name_the_field(options: dict, field: str) -> None:
    with pytest.raises(ValueError, match=field):
        PsmMujoco(PsmMujocoConfig(**options))


# ---- the endoscope camera ----------------------------------------------------------------------------


def render_in_thread(backend: PsmMujoco, snapshot: CameraSnapshot) -> Image.Image:
    """As the runner does: the frame is rendered in a thread of its own."""
    out: list = []
    thread = threading.Thread(target=lambda: out.append(backend.render(snapshot)))
    thread.start()
    thread.join()
    (frame,) = out
    assert frame.format == "jpeg" and frame.camera == "endoscope"
    image = Image.open(io.BytesIO(frame.data))
    assert image.format == "JPEG" and image.size == (frame.width_px, frame.height_px)
    return image


def test_the_endoscope_renders_jpeg_frames_of_the_moving_arm() -> None:
    backend = PsmMujoco(PsmMujocoConfig(camera_hz=30, camera_width_px=160, camera_height_px=120))
    try:
        driver = Driver(backend)
        assert backend.camera_rate_hz == 30
        first = backend.camera_snapshot()
        driver.run(go(np.add(SCENE.box_center_m, (0.04, 0.03, -0.02))), 0.5)
        moved = backend.camera_snapshot()
        assert not np.array_equal(first.qpos, moved.qpos)  # the first snapshot is a copy
        image_first = np.asarray(render_in_thread(backend, first), dtype=float)
        image_moved = np.asarray(render_in_thread(backend, moved), dtype=float)
        assert image_first.shape == (120, 160, 3)
        assert image_first.std() > 5.0  # a scene, not a blank frame
        assert np.abs(image_first - image_moved).mean() > 0.5  # the arm moved in view
    finally:
        backend.close()


def test_without_a_camera_render_refuses(backend: PsmMujoco) -> None:
    assert backend.camera_rate_hz == 0
    with pytest.raises(RuntimeError, match="camera_hz"):
        backend.render(backend.camera_snapshot())


def test_an_unusable_gl_platform_is_one_clear_error(monkeypatch: pytest.MonkeyPatch) -> None:
    # OSMesa cannot load in a process whose PyOpenGL platform is EGL (and is not installed here)
    monkeypatch.setenv("MUJOCO_GL", "osmesa")
    monkeypatch.setenv("PYOPENGL_PLATFORM", "egl")
    assert gl_platform() == "osmesa"
    backend = PsmMujoco(PsmMujocoConfig(camera_width_px=64, camera_height_px=48))
    try:
        with pytest.raises(CameraError, match=r"osmesa.*camera_hz=0"):
            backend.render(backend.camera_snapshot())
    finally:
        backend.close()
