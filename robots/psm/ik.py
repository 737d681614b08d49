"""Inverse kinematics of the PSM with Pinocchio, for a Cartesian setpoint every control cycle.

``PsmIk.solve`` runs damped least squares on the 6-D pose error (``log6`` of the offset from the
tool to the target, in the tool frame, with the frame Jacobian in the same frame), clipping the
joints to their limits after every step. Per cycle it is warm-started from the last solution, a
step of 1 kHz motion away, so one iteration converges. A seed far from the target (a first
command, a jump) starts instead from the closed form of the PSM's geometry: the wrist-pitch point
follows from the tool pose, joints 1–3 from that point (``kinematics.outer_joints_for``) and
joints 4–6 from the rotations in between; the iterations then only check it, or handle the limits.

The insertion's lower limit is raised so that the shaft's end stays ``min_shaft_end_m`` from the
RCM (the dVRK's 45 mm). A target that cannot be reached within the limits gives ``converged=False``
with the closest configuration found: the caller holds its last good configuration and says so.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import pinocchio as pin
from scipy.linalg import lapack

from robots.psm import kinematics
from robots.psm.model import urdf


@dataclass(frozen=True)
class IkConfig:
    max_iterations: int = 6  # per run: a warm start needs 1–2 (5 after a 5 mm jump), the closed form 0–1
    position_tolerance_m: float = 1e-6
    rotation_tolerance_rad: float = 1e-5
    # λ² of the damped least squares: small against the Jacobian's smallest squared singular value
    # (≥ 1.4e-4 inside the limits), so the step is Newton's there and stays bounded near singularities
    damping: float = 1e-9
    max_step_rad: float = 0.5  # per iteration and joint; the insertion's step is capped at a tenth
    # a seed farther than this from the target starts from the closed form instead
    cold_start_position_m: float = 0.005
    cold_start_rotation_rad: float = 0.3
    min_shaft_end_m: float = field(default_factory=lambda: kinematics.table().rcm_min_distance_m)

    def __post_init__(self) -> None:
        positive = {
            "position_tolerance_m": self.position_tolerance_m,
            "rotation_tolerance_rad": self.rotation_tolerance_rad,
            "damping": self.damping,
            "max_step_rad": self.max_step_rad,
            "cold_start_position_m": self.cold_start_position_m,
            "cold_start_rotation_rad": self.cold_start_rotation_rad,
        }
        for name, value in positive.items():
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"IkConfig.{name} must be a finite number > 0, got {value}")
        if not 1 <= self.max_iterations <= 1000:
            raise ValueError(f"IkConfig.max_iterations must be in [1, 1000], got {self.max_iterations}")
        table = kinematics.table()
        longest_m = table.links[2].upper - table.wrist_pitch_offset_m
        if not 0.0 <= self.min_shaft_end_m < longest_m:
            raise ValueError(
                f"IkConfig.min_shaft_end_m must be in [0, {longest_m:.4f}) m (the shaft end's reach), "
                f"got {self.min_shaft_end_m}"
            )


@dataclass(frozen=True)
class IkResult:
    q: np.ndarray  # (6,) within the limits: the solution, or the closest found if not converged
    converged: bool
    iterations: int  # damped least-squares steps of the run that gave ``q``
    position_error_m: float
    rotation_error_rad: float


class PsmIk:
    """The PSM's IK and forward kinematics on a Pinocchio model built from ``model.urdf()``.

    One instance per control loop: it reuses its ``pin.Data`` and buffers, so it is not thread-safe.
    """

    def __init__(self, config: IkConfig | None = None) -> None:
        self.config = config or IkConfig()
        self.model = pin.buildModelFromXML(urdf())
        self.data = self.model.createData()
        self._tool = self.model.getFrameId("tool")
        table = kinematics.table()
        self.lower = self.model.lowerPositionLimit.copy()
        self.upper = self.model.upperPositionLimit.copy()
        self.lower[2] = max(self.lower[2], self.config.min_shaft_end_m + table.wrist_pitch_offset_m)
        self._max_step = np.full(kinematics.N_JOINTS, self.config.max_step_rad)
        self._max_step[2] = self.config.max_step_rad / 10.0  # metres: the insertion spans 0.24 m
        self._tooltip_t = table.tooltip_rotation.T.copy()
        self._wrist_a_m = table.links[5].a
        # the fixed rotations Rx(α)·Rz(θ₀) that joints 4–6 turn after, for the closed form
        self._fixed_rotations = [kinematics.link_transform(link, 0.0)[:3, :3] for link in table.links]
        self._damping = self.config.damping * np.eye(6)

    def forward(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The tool's position (3,) and rotation (3×3) in the RCM frame for joint values ``q``."""
        pin.framesForwardKinematics(self.model, self.data, np.asarray(q, dtype=float))
        pose = self.data.oMf[self._tool]
        return pose.translation.copy(), pose.rotation.copy()

    def solve(self, position_m: np.ndarray, rotation: np.ndarray, q_seed: np.ndarray) -> IkResult:
        """Joint values that put the tool at ``position_m`` (3,) with ``rotation`` (3×3, orthonormal)."""
        position_m = np.asarray(position_m, dtype=float)
        rotation = np.asarray(rotation, dtype=float)
        q_seed = np.asarray(q_seed, dtype=float)
        if position_m.shape != (3,) or rotation.shape != (3, 3) or q_seed.shape != (kinematics.N_JOINTS,):
            raise ValueError(
                "PsmIk.solve needs position (3,), rotation (3, 3) and q_seed (6,), got "
                f"{position_m.shape}, {rotation.shape}, {q_seed.shape}"
            )
        # a NaN or inf anywhere makes this non-finite; three dots cost less than three isfinite() passes
        if not math.isfinite(position_m @ position_m + np.vdot(rotation, rotation) + q_seed @ q_seed):
            raise ValueError("PsmIk.solve needs finite position, rotation and q_seed")
        target = pin.SE3(rotation, position_m)
        seed = self._clip(q_seed.copy())
        warm = self._iterate(seed.copy(), target, from_seed=True)
        if warm is not None and warm.converged:
            return warm
        # far from the seed, or the warm start ran into a limit or a slow region
        cold = self._iterate(self._closed_form(position_m, rotation, seed), target, from_seed=False)
        assert cold is not None  # from_seed=False always iterates
        if warm is None or cold.converged or cold.position_error_m < warm.position_error_m:
            return cold
        return warm

    def _clip(self, q: np.ndarray) -> np.ndarray:
        np.maximum(q, self.lower, out=q)
        return np.minimum(q, self.upper, out=q)

    def _iterate(self, q: np.ndarray, target: pin.SE3, *, from_seed: bool) -> IkResult | None:
        """Damped least squares from ``q`` (changed in place); ``None`` if ``from_seed`` and too far."""
        config = self.config
        for iteration in range(config.max_iterations + 1):
            pin.forwardKinematics(self.model, self.data, q)
            # the error as a twist in the tool frame: its angular part's norm is the rotation error,
            # the offset's translation norm the position error (log6's linear part is not that)
            offset = pin.updateFramePlacement(self.model, self.data, self._tool).actInv(target)
            error = pin.log6(offset).vector
            translation = offset.translation
            error_m, error_rad = math.sqrt(translation @ translation), math.sqrt(error[3:] @ error[3:])
            if (
                from_seed
                and iteration == 0
                and (error_m > config.cold_start_position_m or error_rad > config.cold_start_rotation_rad)
            ):
                return None
            converged = error_m <= config.position_tolerance_m and error_rad <= config.rotation_tolerance_rad
            if converged or iteration == config.max_iterations:
                break
            # in the tool frame, as the error; from the joint placements of the forward kinematics
            jacobian = pin.computeFrameJacobian(self.model, self.data, q, self._tool, pin.LOCAL)
            # dq = Jᵀ (J Jᵀ + λ²I)⁻¹ e by Cholesky (LAPACK dposv: a few µs; np.linalg.solve takes ~10)
            normal = jacobian @ jacobian.T
            normal += self._damping
            weights, info = lapack.dposv(normal, error)[1:]
            if info != 0:
                break  # not positive definite: only non-finite values do that; report what we have
            step = jacobian.T @ weights
            np.maximum(step, -self._max_step, out=step)
            np.minimum(step, self._max_step, out=step)
            self._clip(np.add(q, step, out=q))
        return IkResult(
            q=q,
            converged=converged,
            iterations=iteration,
            position_error_m=error_m,
            rotation_error_rad=error_rad,
        )

    def _closed_form(self, position_m: np.ndarray, rotation: np.ndarray, q_seed: np.ndarray) -> np.ndarray:
        """The PSM's analytic IK (within the limits, roll nearest ``q_seed``); ``q_seed`` if undefined.

        Frame 6 (the wrist-yaw axis z6) sits ``a`` along frame 5's x axis, which is perpendicular to
        z6 and, because the shaft through the RCM is perpendicular to the wrist-pitch axis, also to
        z6 × p: so x5 is the direction of p's component perpendicular to z6, and the wrist-pitch
        point is p − a·x5. The other sign would bend the wrist past 90°, outside its limits.
        """
        wrist_yaw = rotation @ self._tooltip_t  # frame 6's rotation
        z6 = wrist_yaw[:, 2]
        perpendicular = position_m - (position_m @ z6) * z6
        norm = math.sqrt(perpendicular @ perpendicular)
        if norm <= self._wrist_a_m:
            return q_seed.copy()  # the wrist-pitch point would be behind the jaw pivot: unreachable
        x5 = perpendicular / norm
        wrist_point = position_m - self._wrist_a_m * x5  # not the RCM: its x5 component is norm − a
        q = q_seed.copy()
        q[:3] = kinematics.outer_joints_for(wrist_point)
        pin.forwardKinematics(self.model, self.data, q)
        frame3 = self.data.oMi[3].rotation  # the insertion's frame: set by joints 1–3 alone
        frame5 = np.column_stack([x5, z6, _cross(x5, z6)])  # z6 is frame 5's y: α₆ = −π/2
        fixed4, fixed5, fixed6 = self._fixed_rotations[3:]
        # frame 5's z is Rz(q4)·(F5 e_z) in frame 3 (after F4): q4 is the angle between the two
        seen = fixed4.T @ frame3.T @ frame5[:, 2]
        unturned = fixed5[:, 2]
        roll = math.atan2(seen[1], seen[0]) - math.atan2(unturned[1], unturned[0])
        q[3] = self._nearest_turn(roll, q_seed[3], 3)
        frame4 = frame3 @ fixed4 @ _rz(q[3])
        q[4] = _rz_angle(fixed5.T @ frame4.T @ frame5)
        q[5] = _rz_angle(fixed6.T @ frame5.T @ wrist_yaw)
        return self._clip(q)

    def _nearest_turn(self, angle_rad: float, seed_rad: float, joint: int) -> float:
        """``angle_rad`` + 2πk within joint ``joint``'s limits, nearest to ``seed_rad``."""
        lower, upper = float(self.lower[joint]), float(self.upper[joint])
        candidates = [angle_rad + 2.0 * math.pi * turns for turns in (-2, -1, 0, 1, 2)]
        inside = [angle for angle in candidates if lower <= angle <= upper] or candidates
        return min(inside, key=lambda angle: abs(angle - seed_rad))


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    # np.cross costs ~15 µs on 3-vectors, this ~2
    return np.array([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]])


def _rz(angle_rad: float) -> np.ndarray:
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _rz_angle(rotation: np.ndarray) -> float:
    """The angle of a rotation about z (the joint's turn between two frames)."""
    return math.atan2(rotation[1, 0], rotation[0, 0])
