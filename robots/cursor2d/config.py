from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Cursor2DConfig:
    """The paper's 2D target game (geometry as in the authors' ``mouse_target.py``).

    The canvas is the operator's screen in px (x right, y down); the ring of targets is centred on it.
    """

    canvas_width_px: float = 2560.0
    canvas_height_px: float = 1080.0
    ring_diameter_px: float = 222.0
    target_width_px: float = 40.0
    n_targets: int = 10
    trials: int = 1  # 0 = keep starting new trials
    first_trial: int = 0  # the session's number of this follower's first trial
    seed: int = 0  # ring orientation and direction of each trial

    def __post_init__(self) -> None:
        if not (self.canvas_width_px > 0 and self.canvas_height_px > 0):
            raise ValueError(f"canvas must be positive, got {self.canvas_width_px}×{self.canvas_height_px}")
        if (
            not 0
            < self.target_width_px
            < self.ring_diameter_px
            < min(self.canvas_width_px, self.canvas_height_px)
        ):
            raise ValueError(
                "need 0 < target_width_px < ring_diameter_px < canvas size, got "
                f"W={self.target_width_px}, D={self.ring_diameter_px}"
            )
        if self.n_targets < 2 or self.n_targets % 2:
            raise ValueError(f"n_targets must be even and ≥ 2 (targets come in pairs), got {self.n_targets}")
        if self.trials < 0:
            raise ValueError(f"trials must be ≥ 0 (0 = unlimited), got {self.trials}")
        if self.first_trial < 0:
            raise ValueError(f"first_trial must be ≥ 0, got {self.first_trial}")
