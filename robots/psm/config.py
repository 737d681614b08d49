from __future__ import annotations

import math
from dataclasses import dataclass

from robots.psm.task import ReachTaskConfig


@dataclass(frozen=True)
class PsmMujocoConfig(ReachTaskConfig):
    """The ``psm-mujoco`` follower: the reach task's options (inherited, flat, so that each is one
    ``-o KEY=VALUE``) and the endoscope camera's.

    The camera renders in software GL on a machine without a GPU (Mesa llvmpipe over EGL, one
    rasteriser thread, no shadows or multisampling: see ``robots.psm.camera``). Measured on this
    project's 2-core machine, a frame with its JPEG costs ~5 ms of CPU at 320×240 and ~9–11 ms at
    640×480: the default 320×240 at 30 Hz takes ~0.16 core, 640×480 would take ~0.3, which the
    1 kHz loop beside it cannot spare. ``camera_hz=0`` turns the camera off.
    """

    camera_hz: float = 30.0
    camera_width_px: int = 320
    camera_height_px: int = 240
    jpeg_quality: int = 80

    def __post_init__(self) -> None:
        super().__post_init__()
        if not (math.isfinite(self.camera_hz) and 0.0 <= self.camera_hz <= 60.0):
            raise ValueError(f"camera_hz must be in [0, 60] (0 = no camera), got {self.camera_hz}")
        for name, value in (
            ("camera_width_px", self.camera_width_px),
            ("camera_height_px", self.camera_height_px),
        ):
            if not 16 <= value <= 1920:
                raise ValueError(f"{name} must be in [16, 1920], got {value}")
        if not 1 <= self.jpeg_quality <= 95:
            raise ValueError(f"jpeg_quality must be in [1, 95], got {self.jpeg_quality}")
