"""The 3D task scene in front of the RCM: the task box, the board in it, and the endoscope.

All in the PSM base (RCM) frame, metres; the shaft points along −z, so "in front of the RCM" is
below it. The box is SurRoL's 10 × 10 × 7 cm, well inside the reachable sector (|p| ≤ 0.233 m) and
far enough from the RCM that the shaft end keeps its 45 mm safety distance.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class TaskScene:
    box_center_m: tuple[float, float, float] = (0.0, 0.0, -0.15)
    box_half_m: tuple[float, float, float] = (0.05, 0.05, 0.035)
    board_top_z_m: float = -0.175  # the targets sit on it and above it
    board_half_m: tuple[float, float] = (0.05, 0.05)
    board_thickness_m: float = 0.01
    # the endoscope looks down the board from above and behind the arm, as a surgeon's camera does
    camera_position_m: tuple[float, float, float] = (0.0, -0.16, -0.04)
    camera_target_m: tuple[float, float, float] = (0.0, 0.0, -0.17)
    camera_fovy_deg: float = 60.0

    def __post_init__(self) -> None:
        lower, upper = self.box_lower_m, self.box_upper_m
        if not np.all(upper > lower):
            raise ValueError(f"TaskScene.box_half_m must be > 0 on every axis, got {self.box_half_m}")
        if not lower[2] <= self.board_top_z_m < upper[2]:
            raise ValueError(
                f"TaskScene.board_top_z_m must lie in the task box's z range [{lower[2]}, {upper[2]}), "
                f"got {self.board_top_z_m}"
            )

    @property
    def box_lower_m(self) -> np.ndarray:
        return np.subtract(self.box_center_m, self.box_half_m)

    @property
    def box_upper_m(self) -> np.ndarray:
        return np.add(self.box_center_m, self.box_half_m)

    def clamp_to_box(self, position_m: Sequence[float]) -> tuple[float, float, float]:
        """The nearest point of the task box to ``position_m`` (3,).

        min/max on three floats, not np.clip on arrays: it runs for every command the follower
        gets, and costs a fifth as much. The bounds are the same sums as ``box_lower_m`` and
        ``box_upper_m``, so the result is the same to the bit.
        """
        (x, y, z), (cx, cy, cz), (hx, hy, hz) = position_m, self.box_center_m, self.box_half_m
        return (
            min(max(x, cx - hx), cx + hx),
            min(max(y, cy - hy), cy + hy),
            min(max(z, cz - hz), cz + hz),
        )
