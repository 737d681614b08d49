"""Motion scaling with a clutch, dVRK style, and the scale policies that choose the scale.

The follower moves ``scale`` times the leader's relative motion:
``x_cmd = x_anchor + s·(x_leader − x_leader_anchor)``. Both anchors are re-taken whenever the
clutch is released and whenever the scale changes, so neither ever makes the follower jump; while
the clutch is held the command stays where it was and the operator can reposition the hand.
Orientation is absolute, not scaled (see ``MotionScaler``).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from teleop_core.rotations import matrix_to_quat, quat_to_matrix

log = logging.getLogger(__name__)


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
    """Chooses the scale; the gateway asks on every trial start and status tick.

    A policy that moves toward its choice gradually may also expose ``target_scale`` (the scale it
    is heading for, or None): the gateway status reports it, and the gateway logs a ramp once, where
    it reaches the target, rather than at every step.
    """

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


class ScaleTable(Protocol):
    """What ``ModelScale`` needs of a model: s* for a delay (``modeling.model_file.ScaleModel``)."""

    def optimal_scale(self, delay_s: float) -> tuple[float, bool]:
        """(s*, clamped): clamped is True when the delay is outside the trained range."""
        ...


class ModelScale:
    """Follows the measured round trip with a model's optimal scale s*(RTT), without chattering.

    The RTT it is given is the gateway's filtered one (an exponential mean over every echo, time
    constant 0.5 s), which already averages out jitter; a second, slower filter would only add lag.
    What keeps the scale from chattering is hysteresis on top of it: the target changes only when
    s*(RTT) differs from it, the RTT is more than ``band_s`` away from the RTT of the last change,
    and both have held for ``dwell_s`` (so a delay spike shorter than that changes nothing). The
    first RTT measured sets the target at once. The scale returned moves toward the target at most
    ``max_rate_per_s`` scale units per second of the caller's clock; the gateway applies each step
    through ``MotionScaler.set_scale``, which re-anchors, so no step makes the follower jump.

    Before any RTT is measured the scale is ``start_scale`` (default: s* at zero delay, the model's
    lowest). A delay outside the model's trained range uses s* at the nearest end (logged once).
    Every change of target is logged with the old and new target, the RTT and the reason.
    """

    name = "model"

    def __init__(
        self,
        model: ScaleTable,
        *,
        band_s: float = 0.05,
        dwell_s: float = 1.0,
        max_rate_per_s: float = 0.5,
        start_scale: float | None = None,
        label: str = "",
    ) -> None:
        if not (math.isfinite(band_s) and band_s >= 0):
            raise ValueError(f"band_s must be ≥ 0 s, got {band_s}")
        if not (math.isfinite(dwell_s) and dwell_s >= 0):
            raise ValueError(f"dwell_s must be ≥ 0 s, got {dwell_s}")
        if not (math.isfinite(max_rate_per_s) and max_rate_per_s > 0):
            raise ValueError(f"max_rate_per_s must be > 0 scale units per s, got {max_rate_per_s}")
        self.model = model
        self.band_s = band_s
        self.dwell_s = dwell_s
        self.max_rate_per_s = max_rate_per_s
        self.start_scale = check_scale(model.optimal_scale(0.0)[0] if start_scale is None else start_scale)
        self.label = label
        self.target_scale = self.start_scale
        self.scale = self.start_scale
        self.target_changes = 0
        self._reference_rtt_s: float | None = None  # the RTT at the last change of target
        self._pending_since_s: float | None = None  # when s*(RTT) started to call for a change
        self._clamp_logged = False
        self._last_now_s: float | None = None

    def __repr__(self) -> str:
        return (
            f"ModelScale({self.label or self.model!r}, band_s={self.band_s}, dwell_s={self.dwell_s}, "
            f"max_rate_per_s={self.max_rate_per_s}, start_scale={self.start_scale})"
        )

    def scale_for(self, *, trial: int, rtt_s: float | None, now_s: float) -> float:
        elapsed_s = 0.0 if self._last_now_s is None else max(now_s - self._last_now_s, 0.0)
        self._last_now_s = now_s
        if rtt_s is not None:
            self._update_target(rtt_s, now_s)
        step = self.max_rate_per_s * elapsed_s
        gap = self.target_scale - self.scale
        self.scale = self.target_scale if abs(gap) <= step else self.scale + math.copysign(step, gap)
        return self.scale

    def _update_target(self, rtt_s: float, now_s: float) -> None:
        best, clamped = self.model.optimal_scale(rtt_s)
        if clamped and not self._clamp_logged:
            self._clamp_logged = True
            log.warning(
                "RTT %.0f ms is outside the delays the model was trained on: using s* at the nearest "
                "end (%.3f); logged once",
                rtt_s * 1e3,
                best,
            )
        reference_s = self._reference_rtt_s
        if reference_s is None:
            self._set_target(best, rtt_s, "first RTT measured")
            return
        if best == self.target_scale or abs(rtt_s - reference_s) <= self.band_s:
            self._pending_since_s = None
            return
        if self._pending_since_s is None:
            self._pending_since_s = now_s
        if now_s - self._pending_since_s >= self.dwell_s:
            moved_ms, held_s = (rtt_s - reference_s) * 1e3, now_s - self._pending_since_s
            self._set_target(
                best,
                rtt_s,
                f"RTT moved {moved_ms:+.0f} ms since the last change, beyond the ±{self.band_s * 1e3:.0f} ms "
                f"band, for {held_s:.1f} s",
            )

    def _set_target(self, scale: float, rtt_s: float, reason: str) -> None:
        scale = check_scale(scale)
        self._reference_rtt_s = rtt_s
        self._pending_since_s = None
        if scale != self.target_scale:
            log.info(
                "model policy: target scale %.3f -> %.3f at RTT %.0f ms (%s)",
                self.target_scale,
                scale,
                rtt_s * 1e3,
                reason,
            )
            self.target_scale = scale
            self.target_changes += 1
