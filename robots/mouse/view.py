"""What the mouse leader's window draws: a ``Scene`` (what came back over the bus) onto a surface.

Coordinates: the follower's canvas px, shown 1:1, shifted by ``Scene.origin_px`` (the canvas point at
the window's top-left corner).
"""

from __future__ import annotations

from dataclasses import dataclass

import pygame

from teleop_core.messages import FollowerState, TaskView

BACKGROUND = (24, 24, 24)
TARGET = (0, 200, 0)  # the current target, green as in the authors' game
NEXT_TARGET = (230, 200, 0)  # the next one, yellow
INSTRUMENT = (255, 255, 255)
EDGE_WARNING = (220, 0, 0)
TEXT = (220, 220, 220)
CLUTCH_HELD = (230, 120, 0)
FOLLOWING = (0, 170, 0)
INSTRUMENT_RADIUS_PX = 5
EDGE_BAND_PX = 6


@dataclass(frozen=True)
class Scene:
    feedback: FollowerState | None  # None: waiting for the follower (``waiting`` says why)
    origin_px: tuple[float, float]
    pointer_px: tuple[float, float]  # the local pointer, in window px (only for the edge warning)
    clutch: bool  # the local clutch: held
    rtt_s: float | None
    edge_warning_px: int
    waiting: str = "waiting for the follower"
    notice: str | None = None  # e.g. "trial 2 aborted"


def progress_text(task: TaskView) -> str:
    """The task's progress as the follower numbers it: the session's trial, target k of n, clicks."""
    of_n = "" if task.n_targets is None else f" of {task.n_targets}"  # None: a follower that predates it
    return f"trial {task.trial}   target {task.target_index + 1}{of_n}   clicks {task.clicks}"


def to_window(point: tuple[float, ...], origin_px: tuple[float, float]) -> tuple[int, int]:
    return round(point[0] - origin_px[0]), round(point[1] - origin_px[1])


class View:
    def __init__(self, surface: pygame.Surface) -> None:
        self.surface = surface
        self.font = pygame.font.Font(None, 28)
        self.big_font = pygame.font.Font(None, 56)

    def draw(self, scene: Scene) -> None:
        surface = self.surface
        surface.fill(BACKGROUND)
        self._draw_edge_warning(scene)
        state = scene.feedback
        task = state.task if state is not None else None
        if state is None or task is None or task.done:
            why = scene.waiting if state is None else "the follower has no trial running"
            self._centred(self.big_font, why, 0)
            if task is not None and task.done:
                self._centred(self.font, f"all trials done, {task.clicks} clicks", 50)
        else:
            radius = max(round(task.target_radius), 1)
            if task.next_target is not None:
                pygame.draw.circle(surface, NEXT_TARGET, to_window(task.next_target, scene.origin_px), radius)
            pygame.draw.circle(surface, TARGET, to_window(task.target, scene.origin_px), radius)
            pygame.draw.circle(
                surface, INSTRUMENT, to_window(state.position, scene.origin_px), INSTRUMENT_RADIUS_PX
            )
            self._text(progress_text(task), 0)
        rtt = "–" if scene.rtt_s is None else f"{scene.rtt_s * 1e3:.0f} ms"
        self._text(f"round trip {rtt}", 1)
        self._draw_clutch(scene)
        if scene.notice:
            self._text(scene.notice, 2)
        pygame.display.flip()

    def _draw_edge_warning(self, scene: Scene) -> None:
        width, height = self.surface.get_size()
        x, y = scene.pointer_px
        near = scene.edge_warning_px
        bands = (
            (x < near, (0, 0, EDGE_BAND_PX, height)),
            (x >= width - near, (width - EDGE_BAND_PX, 0, EDGE_BAND_PX, height)),
            (y < near, (0, 0, width, EDGE_BAND_PX)),
            (y >= height - near, (0, height - EDGE_BAND_PX, width, EDGE_BAND_PX)),
        )
        for close, rect in bands:
            if close:
                self.surface.fill(EDGE_WARNING, rect)

    def _draw_clutch(self, scene: Scene) -> None:
        local = "CLUTCH HELD (space)" if scene.clutch else "following (space: clutch)"
        state = scene.feedback
        if state is None:
            remote = "follower: –"
        elif state.holding:
            remote = "follower: holding (no command)"
        else:
            remote = "follower: engaged" if state.engaged else "follower: clutched"
        colour = CLUTCH_HELD if scene.clutch else FOLLOWING
        width = self.surface.get_width()
        for row, (text, text_colour) in enumerate(((local, colour), (remote, TEXT))):
            image = self.font.render(text, True, text_colour)
            self.surface.blit(image, (width - image.get_width() - 16, 16 + 28 * row))

    def _text(self, text: str, row: int) -> None:
        self.surface.blit(self.font.render(text, True, TEXT), (16, 16 + 28 * row))

    def _centred(self, font: pygame.font.Font, text: str, dy_px: int) -> None:
        image = font.render(text, True, TEXT)
        width, height = self.surface.get_size()
        self.surface.blit(
            image, ((width - image.get_width()) // 2, (height - image.get_height()) // 2 + dy_px)
        )
