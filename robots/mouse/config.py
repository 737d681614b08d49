from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path


@dataclass(frozen=True)
class MouseConfig:
    """The mouse leader: a window that shows only what comes back over the bus; the pointer drives.

    The window shows the follower's canvas 1:1 in px, centred on the first instrument position the
    follower reports (cursor2d: the ring centre; again after every wait for the follower): the
    delayed instrument (white), the current target (green), the next one (yellow), the clutch (yours
    and whether the follower reports engaged), the trial, target k of n and the clicks (as the
    follower numbers and counts them), and the round trip. Until feedback comes (or after
    ``feedback_timeout_s`` without any) it says it is waiting for the follower.

    Input: every pointer motion event is one sample, in window px (the gateway scales motion, so only
    motion matters), and while the pointer is still a keep-alive sample goes out at ``keep_alive_hz``
    (the follower holds after 100 ms without a command). The pointer stops at the window's edges, as
    in the authors' full-screen game (``confine_pointer`` keeps it in the window while it has the
    focus); within ``edge_warning_px`` of an edge that edge turns red: time to clutch. Space toggles
    the clutch, a left click clicks, Esc aborts the trial shown (a ``trial_abort`` task event: the
    study runner re-runs it), closing the window stops the leader.

    Headless: without DISPLAY or WAYLAND_DISPLAY, SDL's dummy video driver runs the window unseen
    (set SDL_VIDEODRIVER to choose another). ``events``: a JSON-lines file of input events replayed
    into the window at their times (s from the start), one object a line: ``{"t_s": 0.5, "type":
    "motion", "pos": [640, 360]}``, ``"button_down"``/``"button_up"`` (``"button"``: 1 = left, the
    default), ``"key_down"``/``"key_up"`` (``"key"``: a pygame key name, e.g. ``"space"``,
    ``"escape"``), ``"quit"`` (the window is closed).
    """

    width_px: int = 1280
    height_px: int = 720
    fullscreen: bool = False  # the whole screen, as the authors' game (then width/height are ignored)
    fps: float = 60.0  # redraws per second, at most
    keep_alive_hz: float = 30.0  # samples per second while the pointer is still, at least
    confine_pointer: bool = True
    edge_warning_px: int = 100
    feedback_timeout_s: float = 1.0
    events: Path | None = None

    def __post_init__(self) -> None:
        for name in ("width_px", "height_px"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or not 200 <= value <= 16384:
                raise ValueError(f"MouseConfig.{name} must be an integer in [200, 16384] px, got {value!r}")
        if not (math.isfinite(self.fps) and 1.0 <= self.fps <= 240.0):
            raise ValueError(f"MouseConfig.fps must be in [1, 240], got {self.fps}")
        if not (math.isfinite(self.keep_alive_hz) and 20.0 <= self.keep_alive_hz <= 1000.0):
            raise ValueError(
                f"MouseConfig.keep_alive_hz must be in [20, 1000] Hz (the follower's watchdog holds "
                f"after 100 ms without a command), got {self.keep_alive_hz}"
            )
        if not 0 <= self.edge_warning_px <= min(self.width_px, self.height_px) // 2:
            raise ValueError(
                f"MouseConfig.edge_warning_px must be in [0, {min(self.width_px, self.height_px) // 2}] px, "
                f"got {self.edge_warning_px}"
            )
        if not (math.isfinite(self.feedback_timeout_s) and 0.1 <= self.feedback_timeout_s <= 60.0):
            raise ValueError(
                f"MouseConfig.feedback_timeout_s must be in [0.1, 60] s, got {self.feedback_timeout_s}"
            )
