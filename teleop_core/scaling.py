"""Motion scaling with a clutch, dVRK style, and the scale policies that choose the scale.

The follower moves ``scale`` times the leader's relative motion:
``x_cmd = x_anchor + s·(x_leader − x_leader_anchor)``. Both anchors are re-taken whenever the
clutch is released and whenever the scale changes, so neither ever makes the follower jump; while
the clutch is held the command stays where it was and the operator can reposition the hand.
Orientation is absolute, not scaled (see ``MotionScaler``).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from teleop_core.rotations import matrix_to_quat, quat_to_matrix


def check_scale(scale: float) -> float:
    if not (math.isfinite(scale) and 0.0 < scale <= 10.0):
        raise ValueError(f"scale must be in (0, 10], got {scale}")
    return float(scale)


Quat = tuple[float, float, float, float]


class MotionScaler:
    """Scaled relative translation, absolute orientation with an alignment offset, and the clutch.

    ``frame_rotation`` turns the leader's frame into the follower's (a leader device mounted turned
    relative to the follower's base). Orientation follows the dVRK: on engaging, the offset
    ``(R·R_leader0)ᵀ·R_follower0`` is captured, and from then on the command is
    ``R·R_leader·offset``, so engaging never turns the follower; it is not scaled.
    """

    def __init__(
        self,
        scale: float,
        *,
        start_position: Sequence[float] = (0.0, 0.0, 0.0),
        start_orientation: Quat | None = None,
        frame_rotation: np.ndarray | None = None,
    ) -> None:
        self._scale = check_scale(scale)
        self._frame = np.eye(3) if frame_rotation is None else _checked_rotation(frame_rotation)
        self._command = np.array(start_position, dtype=float)
        self._orientation = None if start_orientation is None else quat_to_matrix(start_orientation)
        self._alignment: np.ndarray | None = None  # None: capture at the next engaged oriented sample
        self._anchor = self._command.copy()
        self._leader_anchor: np.ndarray | None = None  # None: re-anchor at the next engaged sample
        self._last_leader = np.zeros(3)  # the last engaged leader sample, in the follower's frame

    @property
    def scale(self) -> float:
        return self._scale

    @property
    def command(self) -> np.ndarray:
        return self._command.copy()

    @property
    def orientation(self) -> Quat | None:
        """The commanded orientation (w, x, y, z), or None while no leader orientation was seen."""
        return None if self._orientation is None else matrix_to_quat(self._orientation)

    def set_scale(self, scale: float) -> None:
        scale = check_scale(scale)
        if scale != self._scale:
            self._scale = scale
            if self._leader_anchor is not None:
                # re-anchor at the last sample, so the motion up to the next one takes the new scale
                self._anchor = self._command.copy()
                self._leader_anchor = self._last_leader.copy()

    def restart(self, start_position: Sequence[float], start_orientation: Quat | None = None) -> None:
        """Follow from this pose (e.g. the follower's measured one) from now on."""
        self._command = np.array(start_position, dtype=float)
        self._orientation = None if start_orientation is None else quat_to_matrix(start_orientation)
        self._leader_anchor = None
        self._alignment = None

    def update(
        self, leader_position: Sequence[float], *, clutch: bool, leader_orientation: Quat | None = None
    ) -> np.ndarray:
        """The commanded position for one (delayed) leader sample; ``clutch`` True means disengaged.

        The commanded orientation is then in ``orientation``.
        """
        if clutch:
            self._leader_anchor = None
            self._alignment = None
            return self._command.copy()
        leader = self._frame @ np.asarray(leader_position, dtype=float)
        if self._leader_anchor is None:
            self._leader_anchor = leader.copy()
            self._anchor = self._command.copy()
        self._command = self._anchor + self._scale * (leader - self._leader_anchor)
        self._last_leader = leader
        if leader_orientation is not None:
            rotation = self._frame @ quat_to_matrix(leader_orientation)
            if self._alignment is None:
                held = rotation if self._orientation is None else self._orientation
                self._alignment = rotation.T @ held
            self._orientation = rotation @ self._alignment
        return self._command.copy()


def _checked_rotation(matrix: np.ndarray) -> np.ndarray:
    rotation = np.asarray(matrix, dtype=float)
    if rotation.shape != (3, 3) or not np.allclose(rotation @ rotation.T, np.eye(3), atol=1e-6):
        raise ValueError(f"frame_rotation must be a 3×3 rotation matrix, got {rotation.tolist()}")
    if np.linalg.det(rotation) < 0:
        raise ValueError("frame_rotation must be a proper rotation (det +1), not a reflection")
    return rotation


class ScalePolicy(Protocol):
    """Chooses the scale; the gateway asks on every trial start and status tick."""

    name: str

    def scale_for(self, *, trial: int, rtt_s: float | None, now_s: float) -> float: ...


@dataclass(frozen=True)
class FixedScale:
    scale: float
    name: str = "fixed"

    def __post_init__(self) -> None:
        check_scale(self.scale)

    def scale_for(self, *, trial: int, rtt_s: float | None, now_s: float) -> float:
        return self.scale


@dataclass(frozen=True)
class ScheduleScale:
    """One scale per trial, in order (a study's plan); after the last it keeps the last."""

    scales: tuple[float, ...]
    name: str = "schedule"

    def __post_init__(self) -> None:
        if not self.scales:
            raise ValueError("a scale schedule needs at least one scale")
        for scale in self.scales:
            check_scale(scale)

    def scale_for(self, *, trial: int, rtt_s: float | None, now_s: float) -> float:
        return self.scales[min(trial, len(self.scales) - 1)]
