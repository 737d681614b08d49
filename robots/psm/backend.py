"""The ``psm-mujoco`` follower: the dVRK PSM in MuJoCo, driven by Cartesian setpoints (CRTK ``servo_cp``).

``apply`` runs in the Zenoh callback, under the runner's lock, so it only checks, clamps and stores
the setpoint. ``step`` runs in the 1 kHz loop and does the work: IK warm-started from the last
solution, the joint setpoints moved toward it within the arm's joint speed limits, the jaw's rate
limit (720°/s, the dVRK's), the physics stepped in real time, and the task's record of the tip.
What the state reports is measured in the physics, not the IK's target: the tip's pose, the joints,
the jaw, and the contact force on the board (the force on the board, world = RCM frame).

The Cartesian point that is commanded and reported is the tip of the closed jaws (site ``jaw_tip``,
10.2 mm past the jaw pivot that the dVRK's ``measured_cp`` reports): the task is about what the
instrument touches, and a target on the board must be reachable without driving the jaws into it.

Bad input neither crashes the follower nor makes the arm jump. A target outside the task box is
clamped to it (flag ``clamped``; the box lies inside the reachable set); a non-finite setpoint is
rejected and the last one kept (``rejected``); an IK that does not converge (an orientation beyond
the wrist's limits) holds the last good configuration (``ik_failed``, logged once per episode),
and a target near the failed one is not solved again for up to 50 cycles, so holding such a pose
costs no more than following; and since the joint setpoints move at most at the joints' speed
limits (``joint_speed_limited``), even an orientation that jumps is followed smoothly.
``joint_limit`` says the IK's solution has a joint at its limit, ``rcm_limit`` that the insertion
is at the minimum that keeps the shaft's end 45 mm from the RCM (``PsmIk`` raises the insertion's
lower limit to enforce it).
"""

from __future__ import annotations

import functools
import logging
import math

import mujoco
import numpy as np

from robots.base import BackendState, CameraFrame, FollowerBackend, Setpoint, TaskOccurrence
from robots.psm import kinematics, model
from robots.psm.camera import CameraSnapshot, OffscreenCamera
from robots.psm.config import PsmMujocoConfig
from robots.psm.ik import PsmIk
from robots.psm.scene import TaskScene
from robots.psm.task import ReachTask
from teleop_core.rotations import matrix_to_quat, quat_to_matrix

log = logging.getLogger(__name__)

ARM_JOINTS = tuple(link.joint for link in kinematics.table().links)
JAW_RATE_RAD_S = math.radians(720.0)
MAX_SUBSTEPS = 5  # physics steps per cycle after an overrun; a longer stall is not caught up
CAMERA = "endoscope"
FLAGS = ("clamped", "rejected", "ik_failed", "joint_limit", "rcm_limit", "joint_speed_limited")
_LIMIT_TOLERANCE = 1e-9  # rad or m: a joint this close to a limit is at it
# After a failed IK, a target this close to the failed one is taken to fail too and not solved again,
# for up to RETRY_CYCLES cycles: a leader holding an unreachable pose (with a hand's tremor) would
# otherwise cost a warm and a cold solve every cycle (3× a normal cycle: the loop overran). The
# retry bounds how long a target that became reachable, within this of the failed one, is held.
_RETRY_POSITION_M = 1e-3
_RETRY_ROTATION_RAD = 0.02
RETRY_CYCLES = 50
_CURRENT_RGBA = (0.1, 0.85, 0.2, 0.9)
_NEXT_RGBA = (0.95, 0.75, 0.1, 0.6)
_LATER_RGBA = (0.7, 0.7, 0.7, 0.35)


def _index(indices: list[int]) -> slice | np.ndarray:
    """Consecutive indices as a slice: numpy reads and writes a slice several times faster."""
    if indices == list(range(indices[0], indices[0] + len(indices))):
        return slice(indices[0], indices[0] + len(indices))
    return np.array(indices)


@functools.cache
def compiled_model(scene: TaskScene, n_targets: int) -> mujoco.MjModel:
    """Compiled once per process and shared: nothing writes to it (each backend has its own MjData)."""
    return mujoco.MjModel.from_xml_string(model.mjcf(scene, n_targets=n_targets))


def home_joint_positions(scene: TaskScene) -> np.ndarray:
    """The start: the jaw tip at the task box's centre, the wrist straight (the shaft aims at it)."""
    center_m = np.asarray(scene.box_center_m, dtype=float)
    # with the wrist straight the tip is on the shaft's line, this far past the wrist-pitch axis
    past_wrist_m = kinematics.table().links[5].a + kinematics.table().jaw_tip_length_m
    q = np.zeros(kinematics.N_JOINTS)
    q[:3] = kinematics.outer_joints_for(center_m * (1.0 - past_wrist_m / np.linalg.norm(center_m)))
    return q


class PsmMujoco(FollowerBackend):
    name = "psm-mujoco"
    config_class = PsmMujocoConfig
    control_rate_hz = 1000.0  # the physics' timestep; the dVRK's teleoperation loop runs at 1 kHz too

    def __init__(self, config: PsmMujocoConfig, scene: TaskScene | None = None) -> None:
        super().__init__(config)
        self.scene = scene or TaskScene()
        self.model = compiled_model(self.scene, config.n_targets)
        self.ik = PsmIk()
        table = kinematics.table()
        self._qpos = _index([self.model.joint(name).qposadr[0] for name in ARM_JOINTS])
        self._arm_ctrl = _index([self.model.actuator(name).id for name in ARM_JOINTS])
        self._jaw_ctrl = self.model.actuator("jaw").id
        self._jaw_tendon = self.model.tendon("jaw").id
        self._jaw_range = (table.jaw_lower, table.jaw_upper)
        self._tip = self.model.site("jaw_tip").id
        self._board = self.model.geom("board").id
        targets = [self.model.body(f"target{i}") for i in range(config.n_targets)]
        self._target_mocap = [int(body.mocapid[0]) for body in targets]
        self._target_geom = [int(body.geomadr[0]) for body in targets]
        self._parked_m = [self.model.body_pos[body.id].copy() for body in targets]
        self._joint_lower, self._joint_upper = table.lower, table.upper
        self._tip_length_m = table.jaw_tip_length_m  # the inverse of kinematics.jaw_tip, per solve
        self._speed_limit = self.ik.model.velocityLimit.copy()  # rad/s and m/s, from the URDF
        self._wrench = np.zeros(6)
        self._delta = np.zeros(kinematics.N_JOINTS)
        self._timestep_s = float(self.model.opt.timestep)
        self._camera = (
            OffscreenCamera(
                self.model,
                camera=CAMERA,
                width_px=config.camera_width_px,
                height_px=config.camera_height_px,
                jpeg_quality=config.jpeg_quality,
            )
            if config.camera_hz > 0
            else None
        )
        self.reset(0.0)  # builds the task too, so a configuration it cannot use fails here

    def reset(self, now_s: float) -> None:
        self.data = mujoco.MjData(self.model)
        self.task = ReachTask(self.config, self.scene)
        q = home_joint_positions(self.scene)
        self.data.qpos[self._qpos] = q
        self.data.ctrl[self._arm_ctrl] = q
        mujoco.mj_forward(self.model, self.data)
        self._q_ik = q.copy()  # the last good IK solution: the next solve's warm start
        self._q_cmd = q.copy()  # the joint setpoints the actuators track
        pose = kinematics.forward(q)
        position_m, rotation = kinematics.jaw_tip(pose), pose[:3, :3].copy()
        self._target_m = position_m
        self._target_rotation = rotation
        self._target_changed = False
        self._jaw_target_rad = self._jaw_cmd_rad = 0.0
        self._applied = Setpoint(
            position=(float(position_m[0]), float(position_m[1]), float(position_m[2])),
            orientation=matrix_to_quat(rotation),
            engaged=False,
        )
        self._clicks_seen: int | None = None
        self._clicks_pending = 0
        self._owed_s = 0.0
        self._force_n = np.zeros(3)
        self._flags = dict.fromkeys(FLAGS, False)
        self._ik_failed_cycles = 0
        self._failed_target: tuple[np.ndarray, np.ndarray] | None = None  # the last target the IK failed
        self._cycles_since_solve = 0
        self._geom_rgba = self.model.geom_rgba.copy()
        self._shown: tuple[int, int] | None = None
        self._show_targets()

    def apply(self, setpoint: Setpoint, now_s: float) -> Setpoint:
        values = (*setpoint.position, *(setpoint.orientation or ()), setpoint.grip)
        rotation = self._target_rotation
        try:
            if not all(math.isfinite(v) for v in values):
                raise ValueError("non-finite")
            if setpoint.orientation is not None:
                rotation = quat_to_matrix(setpoint.orientation)  # None: keep the current orientation
        except ValueError:
            if not self._flags["rejected"]:
                log.warning("%s: rejected a setpoint that is not a finite pose: %s", self, setpoint)
            self._flags["rejected"] = True
            return self._applied
        self._flags["rejected"] = False
        position_m = self.scene.clamp_to_box(setpoint.position)
        self._flags["clamped"] = position_m != tuple(setpoint.position)
        self._target_m = np.array(position_m)
        self._target_rotation = rotation
        self._target_changed = True
        self._jaw_target_rad = min(max(setpoint.grip, self._jaw_range[0]), self._jaw_range[1])
        # clicks are a cumulative counter: the first one seen sets the baseline (a follower may
        # start after the leader); every increase after it takes effect in the next cycle
        if self._clicks_seen is not None:
            self._clicks_pending += max(setpoint.clicks - self._clicks_seen, 0)
        self._clicks_seen = setpoint.clicks
        self._applied = Setpoint(
            position=position_m,
            orientation=setpoint.orientation or self._applied.orientation,
            grip=self._jaw_target_rad,
            clicks=setpoint.clicks,
            engaged=setpoint.engaged,
            scale=setpoint.scale,
        )
        return self._applied

    def step(self, dt_s: float, now_s: float) -> None:
        self._cycles_since_solve += 1
        if self._target_changed:  # an unchanged target has the same solution: no IK while idle
            self._target_changed = False
            if not self._fails_again():
                self._solve()
        timestep_s = self._timestep_s
        self._owed_s += dt_s
        # rounded: a cycle of 0.999 ms is one step; the physics keeps to the wall clock on average
        n_steps = min(int(self._owed_s / timestep_s + 0.5), MAX_SUBSTEPS)
        self._owed_s = min(self._owed_s - n_steps * timestep_s, timestep_s)
        if n_steps:  # else the physics stands still this cycle, and so do the setpoints
            self._move_setpoints(n_steps * timestep_s)
            mujoco.mj_step(self.model, self.data, nstep=n_steps)
            # mj_step leaves the poses of before its last integration: bring them to the new joints
            mujoco.mj_kinematics(self.model, self.data)
        self._force_n = self._board_force_n()

        applied = self._applied
        clicks, self._clicks_pending = self._clicks_pending, 0
        self.task.record(
            now_s,
            self.data.site_xpos[self._tip],
            engaged=applied.engaged,
            clicks=clicks,
            scale=applied.scale,
            contact_force_n=math.sqrt(self._force_n @ self._force_n),
        )
        if clicks:
            self._show_targets()

    def _move_setpoints(self, moved_s: float) -> None:
        """Move the joint and jaw setpoints toward their targets, as far as their speed limits allow in
        ``moved_s``: the time the physics advances, not the cycle's dt_s (after a stall the physics
        catches up at most MAX_SUBSTEPS steps, and the joints must not move faster to make up)."""
        max_step = self._speed_limit * moved_s
        delta = np.subtract(self._q_ik, self._q_cmd, out=self._delta)
        self._flags["joint_speed_limited"] = bool((np.abs(delta) > max_step).any())
        # np.clip's Python wrapper costs more than these two ufuncs together
        np.minimum(delta, max_step, out=delta)
        self._q_cmd += np.maximum(delta, -max_step, out=delta)
        jaw_step_rad = JAW_RATE_RAD_S * moved_s
        self._jaw_cmd_rad += min(max(self._jaw_target_rad - self._jaw_cmd_rad, -jaw_step_rad), jaw_step_rad)
        self.data.ctrl[self._arm_ctrl] = self._q_cmd
        self.data.ctrl[self._jaw_ctrl] = self._jaw_cmd_rad

    def state(self) -> BackendState:
        tip_m = self.data.site_xpos[self._tip]
        force_n = self._force_n
        return BackendState(
            position=(float(tip_m[0]), float(tip_m[1]), float(tip_m[2])),
            orientation=matrix_to_quat(self.data.site_xmat[self._tip].reshape(3, 3)),
            grip=float(self.data.ten_length[self._jaw_tendon]),
            task=self.task.view(),
            joint_positions=tuple(self.data.qpos[self._qpos].tolist()),
            contact_force_n=(float(force_n[0]), float(force_n[1]), float(force_n[2])),
            flags=tuple(name for name, on in self._flags.items() if on),
        )

    def take_events(self) -> list[TaskOccurrence]:
        return self.task.take_events()

    @property
    def finished(self) -> bool:
        return self.task.done

    @property
    def camera_rate_hz(self) -> float:
        return self.config.camera_hz

    def camera_snapshot(self) -> CameraSnapshot:
        return CameraSnapshot.of(self.data, self._geom_rgba)

    def render(self, snapshot: CameraSnapshot) -> CameraFrame:
        if self._camera is None:
            raise RuntimeError(f"{self} has its camera off (camera_hz=0)")
        return CameraFrame(
            camera=CAMERA,
            format="jpeg",
            width_px=self._camera.width_px,
            height_px=self._camera.height_px,
            data=self._camera.render_jpeg(snapshot),
        )

    def close(self) -> None:
        if self._camera is not None:
            self._camera.close()

    def _fails_again(self) -> bool:
        """Whether the target is near the last one the IK failed, recently: it would fail again."""
        if self._failed_target is None or self._cycles_since_solve >= RETRY_CYCLES:
            return False
        failed_m, failed_rotation = self._failed_target
        offset_m = self._target_m - failed_m
        if offset_m @ offset_m > _RETRY_POSITION_M**2:
            return False
        if kinematics.rotation_angle_rad(failed_rotation, self._target_rotation) > _RETRY_ROTATION_RAD:
            return False
        self._ik_failed_cycles += 1
        return True

    def _solve(self) -> None:
        self._cycles_since_solve = 0
        tool_m = self._target_m - self._target_rotation[:, 2] * self._tip_length_m
        result = self.ik.solve(tool_m, self._target_rotation, self._q_ik)
        # the limits that shaped the solution (or, if it failed, the closest configuration found)
        q = result.q
        self._flags["joint_limit"] = bool(
            np.any(q <= self._joint_lower + _LIMIT_TOLERANCE)
            or np.any(q >= self._joint_upper - _LIMIT_TOLERANCE)
        )
        self._flags["rcm_limit"] = bool(q[2] <= self.ik.lower[2] + _LIMIT_TOLERANCE)
        if result.converged:
            if self._ik_failed_cycles:
                log.info("%s: IK converges again, after %d cycles held", self, self._ik_failed_cycles)
            self._ik_failed_cycles = 0
            self._failed_target = None
            self._q_ik = result.q
        else:
            if not self._ik_failed_cycles:
                log.warning(
                    "%s: IK did not converge for the target at %s m (%.2g m, %.2g rad off after %d "
                    "iterations): holding the last good configuration",
                    self,
                    np.round(self._target_m, 4).tolist(),
                    result.position_error_m,
                    result.rotation_error_rad,
                    result.iterations,
                )
            self._ik_failed_cycles += 1
            self._failed_target = (self._target_m, self._target_rotation)
        self._flags["ik_failed"] = not result.converged

    def _board_force_n(self) -> np.ndarray:
        """The net contact force on the board, in the world (RCM) frame."""
        total_n = np.zeros(3)
        contacts = self.data.contact
        for i in range(self.data.ncon):
            if self._board not in (contacts.geom1[i], contacts.geom2[i]):
                continue
            mujoco.mj_contactForce(self.model, self.data, i, self._wrench)
            # the wrench is in the contact frame (rows of ``frame``: normal, then the tangents) and
            # is what geom1 exerts on geom2
            force_n = contacts.frame[i].reshape(3, 3).T @ self._wrench[:3]
            total_n += force_n if contacts.geom2[i] == self._board else -force_n
        return total_n

    def _show_targets(self) -> None:
        """Place the trial's remaining targets (mocap bodies), coloured current, next and later."""
        shown = (self.task.trial, self.task.clicks_in_trial)
        if shown == self._shown:
            return
        self._shown = shown
        first = len(self._target_mocap) if self.task.done else self.task.clicks_in_trial
        for i, (mocap, geom) in enumerate(zip(self._target_mocap, self._target_geom, strict=True)):
            if i < first:
                self.data.mocap_pos[mocap] = self._parked_m[i]
                continue
            self.data.mocap_pos[mocap] = self.task.targets[i]
            self._geom_rgba[geom] = (
                _CURRENT_RGBA if i == first else _NEXT_RGBA if i == first + 1 else _LATER_RGBA
            )
