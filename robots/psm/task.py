"""The 3D target task: the tool tip reaches targets on the board and above it, in ISO-like order.

The 3D version of the paper's 2D task (``robots.cursor2d.task``), with the same bookkeeping
(``robots.target_task``): a click moves on to the next target, the log starts at the first click,
and a trial's metrics come from ``modeling.metrics`` with lengths in mm. Seen from above the
targets are the 2D task's ring of diametric pairs; one target of every pair rests on the board and
the other hangs above it, so most movements also have depth, the hard direction under an
endoscope, and overshooting a target on the board pushes into it. That push is the force penalty, the
time-averaged magnitude of the board's contact force, as the paper's sensor under its peg board
measured. Pure logic: the time and the measured tool tip are passed in.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from modeling.metrics import force_penalty
from robots.psm.scene import TaskScene
from robots.target_task import TargetTask, ring_targets

_FIT_TOLERANCE_M = 1e-9  # a target touching the box's face is still inside it


@dataclass(frozen=True)
class ReachTaskConfig:
    """Targets of ``target_radius_m`` on a plan-view ring of ``ring_diameter_m`` around the box centre.

    Of each diametric pair one target rests on the board and the other's bottom is ``min_height_m``
    to ``max_height_m`` above it (drawn per pair); which of the two is raised, the ring's
    orientation and its direction are drawn per trial from ``seed``. With the defaults successive
    targets are 5.7–7.8 cm apart.
    """

    n_targets: int = 10
    target_radius_m: float = 0.005
    trials: int = 1  # 0 = keep starting new trials
    first_trial: int = 0  # the session's number of this follower's first trial
    seed: int = 0
    ring_diameter_m: float = 0.06
    min_height_m: float = 0.02
    max_height_m: float = 0.05

    def __post_init__(self) -> None:
        if self.n_targets < 2 or self.n_targets % 2:
            raise ValueError(f"n_targets must be even and ≥ 2 (targets come in pairs), got {self.n_targets}")
        if self.trials < 0:
            raise ValueError(f"trials must be ≥ 0 (0 = unlimited), got {self.trials}")
        if self.first_trial < 0:
            raise ValueError(f"first_trial must be ≥ 0, got {self.first_trial}")
        if not (math.isfinite(self.target_radius_m) and self.target_radius_m > 0):
            raise ValueError(f"target_radius_m must be a finite length > 0 m, got {self.target_radius_m}")
        if not (math.isfinite(self.ring_diameter_m) and self.ring_diameter_m > 2 * self.target_radius_m):
            raise ValueError(
                f"ring_diameter_m must exceed 2·target_radius_m = {2 * self.target_radius_m} m so that "
                f"a pair's targets do not overlap, got {self.ring_diameter_m}"
            )
        if not (math.isfinite(self.max_height_m) and 0 <= self.min_height_m <= self.max_height_m):
            raise ValueError(
                f"need 0 ≤ min_height_m ≤ max_height_m (finite, m), got {self.min_height_m} and {self.max_height_m}"
            )


class ReachTask(TargetTask):
    """The task a PSM backend runs: ``record`` once per control cycle, ``view`` for its state.

    ``targets`` (K×3, m, RCM frame) are the current trial's; ``take_events`` gives trial_start
    (targets in m), click, trial_end (metrics, lengths in mm, ``force_penalty`` in N, ``scale``
    the median over the trial) and task_done.
    """

    extra_columns = ("contact_force_n",)
    metric_length_per_unit = 1000.0  # the trials table has 3D lengths in mm

    def __init__(self, config: ReachTaskConfig, scene: TaskScene) -> None:
        self.config = config
        self.scene = scene
        self.board_z_m = scene.board_top_z_m + config.target_radius_m  # the centre of a target on the board
        self.center_m = (scene.box_center_m[0], scene.box_center_m[1], self.board_z_m)
        _check_fits(config, scene)
        super().__init__(
            n_targets=config.n_targets,
            trials=config.trials,
            seed=config.seed,
            target_radius=config.target_radius_m,
            rest_point=self.center_m,
            first_trial=config.first_trial,
        )

    def record(
        self,
        now_s: float,
        position_m: np.ndarray | Sequence[float],
        *,
        engaged: bool,
        clicks: int,
        scale: float,
        contact_force_n: float,
    ) -> None:
        """One control cycle: the measured tool tip (m), the clicks that took effect in this cycle,
        and the magnitude of the contact force on the board (N)."""
        # tolist: a copy of a buffer the caller may reuse, in one call instead of three numpy scalars
        tip_m = position_m.tolist() if isinstance(position_m, np.ndarray) else position_m
        self._record(now_s, tip_m, engaged, clicks, scale, (contact_force_n,))

    def _new_targets(self, rng: np.random.Generator) -> np.ndarray:
        n = self.config.n_targets
        plan_m = ring_targets(
            self.center_m[:2],
            self.config.ring_diameter_m,
            n=n,
            theta0=float(rng.uniform(0, 2 * math.pi)),
            direction=int(rng.choice((-1, 1))),
        )
        height_m = np.zeros(n)
        raised = 2 * np.arange(n // 2) + rng.integers(0, 2, size=n // 2)  # one target of each pair
        height_m[raised] = rng.uniform(self.config.min_height_m, self.config.max_height_m, size=n // 2)
        return np.column_stack((plan_m, self.board_z_m + height_m))

    def _extra_metrics(self, time_s: np.ndarray, extras: np.ndarray) -> dict[str, float]:
        return {"force_penalty": force_penalty(time_s, extras[:, 0])}


def _check_fits(config: ReachTaskConfig, scene: TaskScene) -> None:
    """Every target inside the task box, and the ones on the board over the board."""
    reach_m = config.ring_diameter_m / 2 + config.target_radius_m
    room_m = min(*scene.board_half_m, *scene.box_half_m[:2])
    if reach_m > room_m + _FIT_TOLERANCE_M:
        raise ValueError(
            f"ReachTaskConfig.ring_diameter_m = {config.ring_diameter_m} puts targets {reach_m:.4f} m from "
            f"the centre, beyond the board and box (half size {room_m} m): need ring_diameter_m ≤ "
            f"{2 * (room_m - config.target_radius_m):.4f}"
        )
    top_m = scene.board_top_z_m + config.max_height_m + 2 * config.target_radius_m
    box_top_m = float(scene.box_upper_m[2])
    if top_m > box_top_m + _FIT_TOLERANCE_M:
        raise ValueError(
            f"ReachTaskConfig.max_height_m = {config.max_height_m} raises targets to z = {top_m:.4f} m, above "
            f"the task box (top z = {box_top_m} m): need max_height_m ≤ "
            f"{box_top_m - scene.board_top_z_m - 2 * config.target_radius_m:.4f}"
        )
