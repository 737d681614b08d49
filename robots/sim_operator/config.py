from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True)
class SimOperatorConfig:
    """The simulated operator: which user (``seed``), how often it is sampled, and its screen.

    The screen is the leader's workspace in px (x right, y down): the pointer clamps at its edges.
    """

    seed: int = 0  # the simulated user and its motor noise, see ``OperatorParams.sample``
    rate_hz: float = 250.0
    screen_width_px: float = 2560.0
    screen_height_px: float = 1080.0

    def __post_init__(self) -> None:
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise ValueError(f"SimOperatorConfig.seed must be an integer ≥ 0, got {self.seed!r}")
        if not (math.isfinite(self.rate_hz) and 1.0 <= self.rate_hz <= 10_000.0):
            raise ValueError(f"SimOperatorConfig.rate_hz must be in [1, 10000] Hz, got {self.rate_hz}")
        for name in ("screen_width_px", "screen_height_px"):
            value = getattr(self, name)
            if not (math.isfinite(value) and 100.0 <= value <= 100_000.0):
                raise ValueError(f"SimOperatorConfig.{name} must be in [100, 100000] px, got {value}")
