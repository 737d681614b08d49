"""The ``mouse`` leader: a pygame-ce window; the pointer, space bar, clicks and Esc are the input.

Unlike the other devices this one is real I/O: it owns a window and its SDL event queue, and keeps
its own time (``time.monotonic``) for frames, replayed events and the feedback's age. It is
event-driven (see ``robots.base.LeaderDevice``): the leader blocks in ``wait_for_input``, which
blocks on the SDL queue (``pygame.event.wait`` with a timeout) and draws at most ``fps`` frames a
second, and samples the device once per input event, or at the keep-alive rate while none comes.
"""

from __future__ import annotations

import logging
import math
import os
import time
from typing import Any

import pygame

from robots.base import DeviceSample, LeaderDevice
from robots.mouse.config import MouseConfig
from robots.mouse.events import read_events, to_pygame
from robots.mouse.view import Scene, View
from teleop_core.messages import FollowerState

log = logging.getLogger(__name__)


def choose_video_driver() -> None:
    """SDL's dummy video driver when there is no display and SDL_VIDEODRIVER does not say otherwise."""
    if "SDL_VIDEODRIVER" in os.environ or os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"):
        return
    os.environ["SDL_VIDEODRIVER"] = "dummy"  # set once: the next window finds it set and says nothing
    log.info(
        "mouse: no DISPLAY or WAYLAND_DISPLAY, so no window is shown (SDL_VIDEODRIVER=dummy; set it to override)"
    )


class MouseDevice(LeaderDevice):
    name = "mouse"
    config_class = MouseConfig
    event_driven = True

    def __init__(self, config: MouseConfig) -> None:
        super().__init__(config)
        self._replay = read_events(config.events) if config.events is not None else []
        choose_video_driver()
        try:
            pygame.display.init()
            pygame.font.init()
            size = (0, 0) if config.fullscreen else (config.width_px, config.height_px)
            surface = pygame.display.set_mode(size, pygame.FULLSCREEN if config.fullscreen else 0)
        except pygame.error as exc:
            pygame.display.quit()
            raise ValueError(
                f"{self}: cannot open a window ({exc}); without a display run with SDL_VIDEODRIVER=dummy"
            ) from None
        pygame.display.set_caption("Telescale leader")
        pygame.mouse.set_visible(False)  # what the operator sees of the pointer is the delayed instrument
        pygame.event.set_grab(config.confine_pointer)
        self.view = View(surface)
        self.size_px = surface.get_size()
        self.reset(0.0)

    @property
    def rate_hz(self) -> float:
        return self.config.keep_alive_hz

    def reset(self, now_s: float) -> None:
        width, height = self.size_px
        self.pointer_px = (width // 2, height // 2)
        pygame.mouse.set_pos(self.pointer_px)  # so that the real pointer and ours start together
        pygame.event.clear()
        self.clutch = False
        self.clicks = 0
        self.closed = False
        self._abort_trial: int | None = None
        self._feedback: FollowerState | None = None
        self._feedback_at_s = -math.inf
        self._rtt_s: float | None = None
        self._origin_px = (0.0, 0.0)
        self._notice: tuple[str, float] | None = None  # text, until when
        self._replay_start_s = time.monotonic()
        self._replayed = 0
        self._next_frame_s = self._replay_start_s
        self.last_scene: Scene | None = None  # what the window shows now

    def observe(self, feedback: FollowerState, *, rtt_s: float | None, now_s: float) -> None:
        """Keep the newest feedback to draw; a ValueError for a 3D follower (the mouse drives the 2D task)."""
        task = feedback.task
        points = [feedback.position] + ([task.target] if task is not None else [])
        if feedback.joint_positions or any(point[2] != 0.0 for point in points):
            raise ValueError(
                f"{self}: the follower's task is 3D (joints or z ≠ 0) but the mouse drives the 2D task only: "
                "run the follower with --backend cursor2d"
            )
        received_s = time.monotonic()
        if self._waiting(received_s):  # the first feedback, or the first after a wait: centre on it
            width, height = self.size_px
            self._origin_px = (feedback.position[0] - width / 2, feedback.position[1] - height / 2)
        self._feedback = feedback
        self._feedback_at_s = received_s
        self._rtt_s = rtt_s

    def sample(self, now_s: float) -> DeviceSample | None:
        if self.closed:
            return None
        abort, self._abort_trial = self._abort_trial, None
        x, y = self.pointer_px
        return DeviceSample(
            position=(float(x), float(y), 0.0), clutch=self.clutch, clicks=self.clicks, abort_trial=abort
        )

    def wait_for_input(self, timeout_s: float) -> bool:
        """Draw a frame when one is due, then block on the SDL queue until input, the next frame or ``timeout_s``."""
        now_s = time.monotonic()
        self._post_due_events(now_s)
        if now_s >= self._next_frame_s:
            self.draw(now_s)
            self._next_frame_s = max(self._next_frame_s + 1.0 / self.config.fps, now_s)
        wait_s = min(timeout_s, self._next_frame_s - now_s)
        if self._replayed < len(self._replay):
            wait_s = min(wait_s, self._replay_start_s + self._replay[self._replayed][0] - now_s)
        # wait(0) would wait for ever: poll instead when the time is up
        event = pygame.event.wait(math.ceil(wait_s * 1e3)) if wait_s > 0 else pygame.event.poll()
        return self.handle(event)

    def handle(self, event: pygame.event.Event) -> bool:
        """Apply one SDL event; True if it is input to send (a motion, click, clutch, abort or close)."""
        if event.type == pygame.MOUSEMOTION:
            self.pointer_px = self._in_window(event.pos)
        elif event.type == pygame.MOUSEBUTTONDOWN and event.button == 1:
            self.pointer_px = self._in_window(event.pos)
            self.clicks += 1
        elif event.type == pygame.KEYDOWN and event.key == pygame.K_SPACE:
            self.clutch = not self.clutch
        elif event.type == pygame.KEYDOWN and event.key == pygame.K_ESCAPE:
            trial = self.shown_trial()
            if trial is None:
                self._show("no trial to abort", 3.0)
                return False
            self._abort_trial = trial
            self._show(f"trial {trial} aborted (a study runs it again)", 5.0)
        elif event.type in (pygame.QUIT, pygame.WINDOWCLOSE):
            if self.closed:  # closing a window sends both
                return True
            self.closed = True
            trial = self.shown_trial()
            during = "" if trial is None else f" during trial {trial}"
            log.warning(
                "%s: the operator closed the window%s; the leader stops (the follower keeps the trials it finished)",
                self,
                during,
            )
        else:
            return False
        return True

    def shown_trial(self) -> int | None:
        """The trial the window shows now, if any."""
        task = None if self._waiting(time.monotonic()) or self._feedback is None else self._feedback.task
        return None if task is None or task.done else task.trial

    def scene(self, now_s: float) -> Scene:
        notice = self._notice[0] if self._notice is not None and now_s < self._notice[1] else None
        waiting = self._waiting(now_s)
        if waiting and self._feedback is not None:
            why = f"waiting for the follower (no feedback for {now_s - self._feedback_at_s:.1f} s)"
        else:
            why = "waiting for the follower"
        return Scene(
            feedback=None if waiting else self._feedback,
            origin_px=self._origin_px,
            pointer_px=self.pointer_px,
            clutch=self.clutch,
            rtt_s=self._rtt_s,
            edge_warning_px=self.config.edge_warning_px,
            waiting=why,
            notice=notice,
        )

    def draw(self, now_s: float) -> None:
        self.last_scene = self.scene(now_s)
        self.view.draw(self.last_scene)

    def close(self) -> None:
        pygame.display.quit()

    def _waiting(self, now_s: float) -> bool:
        return now_s - self._feedback_at_s > self.config.feedback_timeout_s

    def _in_window(self, pos: Any) -> tuple[int, int]:
        """The pointer stops at the window's edges (a synthetic or replayed event may lie beyond)."""
        width, height = self.size_px
        return min(max(int(pos[0]), 0), width - 1), min(max(int(pos[1]), 0), height - 1)

    def _show(self, text: str, for_s: float) -> None:
        self._notice = (text, time.monotonic() + for_s)

    def _post_due_events(self, now_s: float) -> None:
        while (
            self._replayed < len(self._replay)
            and self._replay_start_s + self._replay[self._replayed][0] <= now_s
        ):
            pygame.event.post(to_pygame(self._replay[self._replayed][1], self.pointer_px))
            self._replayed += 1
