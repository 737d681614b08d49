from __future__ import annotations

import math
from dataclasses import dataclass, fields

import numpy as np

from teleop_core.rotations import parse_rotation

# options that only one of the two variants reads: setting one for the other is a mistake, not a no-op
_ONLY_2D = ("screen_width_px", "screen_height_px")
_ONLY_3D = ("length_unit_m", "workspace_lower_m", "workspace_upper_m", "frame_rotation")


@dataclass(frozen=True)
class SimOperatorConfig:
    """The simulated operator: which user (``seed``), how often it is sampled, and its workspace.

    ``dims=2`` (the paper's game): the workspace is the screen in px (x right, y down), the pointer
    clamps at its edges, and the follower reports px on the same screen.

    ``dims=3`` (a hand-held master such as the dVRK MTM, driving the PSM): the workspace is the box
    ``workspace_lower_m`` … ``workspace_upper_m`` in the leader's frame, in metres (the default,
    0.3 × 0.2 × 0.2 m, is about an MTM's comfortable hand workspace); the hand clamps at its faces.
    The follower reports the tool tip and the targets in metres in its own frame, and the gateway
    maps leader motion to follower motion as s·R·Δh, with R its ``--frame-rotation``; give the
    operator the same text in ``frame_rotation`` (``w,x,y,z`` or ``rpy:R,P,Y`` in degrees), as a
    surgeon knows how the camera is aligned with the hands. Nothing checks that the two agree (the
    operator sees only the follower's state, never the gateway's options): if they differ by an
    angle θ, each stroke lands θ off its aim, the operator corrects stroke by stroke, and from a θ
    of about 60–90° on (depending on the user's gain) its corrections no longer converge and it
    gives up on every target. Set both, or neither.

    Units in 3D: the operator model's parameters are given in screen px (peak hand speed 2500 px/s,
    noise floors 1 px, …) and its between-user distributions were fitted there. Rather than re-fit
    them, the device measures 3D lengths in px-equivalents of ``length_unit_m`` each, on both sides
    (hand and instrument, so the scale s stays the ratio of the two). The default 0.2 mm is one
    px of a 2560 px wide, ~0.55 m monitor, which makes the peak hand speed 0.5 m/s, the hand's noise
    floor 0.2 mm, and puts the PSM task (5 mm radius targets 5.7–7.8 cm apart) at the 2D game's
    difficulty (20 px radius, 222 px apart): 25 px-eq radius, 285–390 px-eq apart.
    """

    seed: int = 0  # the simulated user and its motor noise, see ``OperatorParams.sample``
    rate_hz: float = 250.0
    dims: int = 2
    screen_width_px: float = 2560.0
    screen_height_px: float = 1080.0
    length_unit_m: float = 0.0002
    workspace_lower_m: tuple[float, float, float] = (-0.15, -0.10, -0.10)
    workspace_upper_m: tuple[float, float, float] = (0.15, 0.10, 0.10)
    frame_rotation: str = "1,0,0,0"  # leader → follower, as the gateway's --frame-rotation

    def __post_init__(self) -> None:
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise ValueError(f"SimOperatorConfig.seed must be an integer ≥ 0, got {self.seed!r}")
        if not (math.isfinite(self.rate_hz) and 1.0 <= self.rate_hz <= 10_000.0):
            raise ValueError(f"SimOperatorConfig.rate_hz must be in [1, 10000] Hz, got {self.rate_hz}")
        if isinstance(self.dims, bool) or self.dims not in (2, 3):
            raise ValueError(f"SimOperatorConfig.dims must be 2 or 3, got {self.dims!r}")
        for name in ("screen_width_px", "screen_height_px"):
            value = getattr(self, name)
            if not (math.isfinite(value) and 100.0 <= value <= 100_000.0):
                raise ValueError(f"SimOperatorConfig.{name} must be in [100, 100000] px, got {value}")
        if not (math.isfinite(self.length_unit_m) and 1e-6 <= self.length_unit_m <= 1e-2):
            raise ValueError(
                f"SimOperatorConfig.length_unit_m must be in [1e-6, 0.01] m, got {self.length_unit_m}"
            )
        for name in ("workspace_lower_m", "workspace_upper_m"):
            self._coerce_vector(name)
        for axis, (low, high) in enumerate(zip(self.workspace_lower_m, self.workspace_upper_m, strict=True)):
            if not 0.01 <= high - low <= 5.0:
                raise ValueError(
                    f"SimOperatorConfig.workspace_upper_m − workspace_lower_m must be in [0.01, 5] m on "
                    f"every axis, got {high - low:g} m on axis {'xyz'[axis]}"
                )
        try:
            rotation = self.rotation_matrix()
        except (AttributeError, ValueError) as exc:  # AttributeError: not text
            raise ValueError(f"SimOperatorConfig.frame_rotation: {exc}") from None
        defaults = {spec.name: spec.default for spec in fields(self)}
        changed = {name for name in _ONLY_2D + _ONLY_3D if getattr(self, name) != defaults[name]}
        if np.allclose(rotation, np.eye(3)):
            changed.discard("frame_rotation")  # the identity however it is written
        other_dims, other_names = (3, _ONLY_3D) if self.dims == 2 else (2, _ONLY_2D)
        for name in other_names:
            if name in changed:
                raise ValueError(f"SimOperatorConfig.{name} applies only with dims={other_dims}")

    def _coerce_vector(self, name: str) -> None:
        """Check an x,y,z option and store it as a tuple of floats (TOML hands over lists)."""
        value = getattr(self, name)
        try:
            vector = tuple(float(c) for c in value)
        except (TypeError, ValueError):
            vector = ()
        if len(vector) != 3 or not all(math.isfinite(c) for c in vector):
            raise ValueError(f"SimOperatorConfig.{name} must be 3 finite numbers x,y,z, got {value!r}")
        object.__setattr__(self, name, vector)

    def rotation_matrix(self) -> np.ndarray:
        """R of ``frame_rotation``: follower displacement = s·R·(leader displacement)."""
        return parse_rotation(self.frame_rotation)

    @property
    def unit_per_px(self) -> float:
        """Leader and follower length units (px in 2D, m in 3D) per px of the operator model."""
        return 1.0 if self.dims == 2 else self.length_unit_m
