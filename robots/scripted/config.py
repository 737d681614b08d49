from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path


@dataclass(frozen=True)
class ScriptedConfig:
    """A trajectory file: CSV with ``t_s,x,y`` and optional ``z``, ``clutch`` (0/1), ``click`` (0/1).

    Positions are interpolated linearly between rows; a ``click`` of 1 on a row clicks once when
    playback passes that row; ``clutch`` holds from its row until the next.
    """

    path: Path = Path("trajectory.csv")
    rate_hz: float = 250.0
    loop: bool = False  # start again at the end instead of finishing (make the last row the first: no jump)

    def __post_init__(self) -> None:
        if not 1 <= self.rate_hz <= 5000:
            raise ValueError(f"rate_hz must be in [1, 5000], got {self.rate_hz}")
