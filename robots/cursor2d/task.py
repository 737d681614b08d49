"""The 2D Fitts target task: a ring of targets in ISO 9241-9 order, a click moves on to the next.

Pure logic. The log it keeps is the authors' raw trial file (time, instrument, click, clutch), from
the first click on, and the metrics come from the same ``modeling.metrics`` code that recomputes
the published tables; the bookkeeping is ``robots.target_task``'s, shared with the 3D task.
"""

from __future__ import annotations

import math

import numpy as np

from robots.cursor2d.config import Cursor2DConfig
from robots.target_task import TargetTask, ring_targets


class FittsTask(TargetTask):
    def __init__(self, config: Cursor2DConfig) -> None:
        self.config = config
        self.center_px = (config.canvas_width_px // 2, config.canvas_height_px // 2)
        super().__init__(
            n_targets=config.n_targets,
            trials=config.trials,
            seed=config.seed,
            target_radius=config.target_width_px / 2,
            rest_point=(self.center_px[0], self.center_px[1], 0.0),
            first_trial=config.first_trial,
        )

    def _new_targets(self, rng: np.random.Generator) -> np.ndarray:
        return ring_targets(
            self.center_px,
            self.config.ring_diameter_px,
            n=self.config.n_targets,
            theta0=float(rng.uniform(0, 2 * math.pi)),
            direction=int(rng.choice((-1, 1))),
        )

    def record(
        self, now_s: float, position: tuple[float, float, float], *, engaged: bool, clicks: int, scale: float
    ) -> None:
        """One instrument sample as the follower applied it, with the clicks that took effect now."""
        self._record(now_s, position, engaged, clicks, scale, ())
