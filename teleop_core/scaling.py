"""Motion scaling with a clutch, dVRK style, and the scale policies that choose the scale.

The follower moves ``scale`` times the leader's relative motion:
``x_cmd = x_anchor + s·(x_leader − x_leader_anchor)``. Both anchors are re-taken whenever the
clutch is released and whenever the scale changes, so neither ever makes the follower jump; while
the clutch is held the command stays where it was and the operator can reposition the hand.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Protocol

import numpy as np


def check_scale(scale: float) -> float:
    if not (math.isfinite(scale) and 0.0 < scale <= 10.0):
        raise ValueError(f"scale must be in (0, 10], got {scale}")
    return float(scale)


class MotionScaler:
    def __init__(self, scale: float, *, start_position: Sequence[float] = (0.0, 0.0, 0.0)) -> None:
        self._scale = check_scale(scale)
        self._command = np.array(start_position, dtype=float)
        self._anchor = self._command.copy()
        self._leader_anchor: np.ndarray | None = None  # None: re-anchor at the next engaged sample
        self._last_leader = np.zeros(3)  # the last engaged leader sample

    @property
    def scale(self) -> float:
        return self._scale

    @property
    def command(self) -> np.ndarray:
        return self._command.copy()

    def set_scale(self, scale: float) -> None:
        scale = check_scale(scale)
        if scale != self._scale:
            self._scale = scale
            if self._leader_anchor is not None:
                # re-anchor at the last sample, so the motion up to the next one takes the new scale
                self._anchor = self._command.copy()
                self._leader_anchor = self._last_leader.copy()

    def restart(self, start_position: Sequence[float]) -> None:
        """Follow from ``start_position`` (e.g. the follower's measured position) from now on."""
        self._command = np.array(start_position, dtype=float)
        self._leader_anchor = None

    def update(self, leader_position: Sequence[float], *, clutch: bool) -> np.ndarray:
        """The command for one (delayed) leader sample; ``clutch`` True means disengaged."""
        if clutch:
            self._leader_anchor = None
            return self._command.copy()
        leader = np.asarray(leader_position, dtype=float)
        if self._leader_anchor is None:
            self._leader_anchor = leader.copy()
            self._anchor = self._command.copy()
        self._command = self._anchor + self._scale * (leader - self._leader_anchor)
        self._last_leader = leader.copy()
        return self._command.copy()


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
