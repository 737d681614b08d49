"""Input events from a JSON-lines file, replayed into the window's SDL queue (see ``MouseConfig``)."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import pygame

_TYPES = {
    "motion": pygame.MOUSEMOTION,
    "button_down": pygame.MOUSEBUTTONDOWN,
    "button_up": pygame.MOUSEBUTTONUP,
    "key_down": pygame.KEYDOWN,
    "key_up": pygame.KEYUP,
    "quit": pygame.QUIT,
}


def read_events(path: Path) -> list[tuple[float, dict[str, Any]]]:
    """(t_s, event) pairs in time order; an event is its JSON object, checked. ValueError naming the line."""
    try:
        lines = path.read_text().splitlines()
    except OSError as exc:
        raise ValueError(f"{path}: cannot read the input events ({exc.strerror})") from None
    events = []
    for number, line in enumerate(lines, start=1):
        if not line.strip():
            continue
        try:
            event = _check(json.loads(line))
        except ValueError as exc:  # json.JSONDecodeError is one
            raise ValueError(f"{path}:{number}: {exc}") from None
        if events and event["t_s"] < events[-1][0]:
            raise ValueError(
                f"{path}:{number}: t_s must not decrease, got {event['t_s']} after {events[-1][0]}"
            )
        events.append((event["t_s"], event))
    return events


def _check(event: Any) -> dict[str, Any]:
    if not isinstance(event, dict):
        raise ValueError(f"each line must be a JSON object, got {event!r}")
    t_s = event.get("t_s")
    if isinstance(t_s, bool) or not isinstance(t_s, int | float) or not (math.isfinite(t_s) and t_s >= 0):
        raise ValueError(f"t_s must be a number ≥ 0 (s from the start), got {t_s!r}")
    kind = event.get("type")
    if kind not in _TYPES:
        raise ValueError(f"type must be one of {', '.join(_TYPES)}, got {kind!r}")
    pos = event.get("pos")
    if (kind == "motion" or pos is not None) and not (
        isinstance(pos, list)
        and len(pos) == 2
        and all(isinstance(c, int | float) and not isinstance(c, bool) and math.isfinite(c) for c in pos)
    ):
        raise ValueError(f"pos must be [x, y] in window px, got {pos!r}")
    if kind.startswith("key_"):
        key_code(event.get("key"))
    if kind.startswith("button_") and event.get("button", 1) not in (1, 2, 3, 4, 5):
        raise ValueError(f"button must be 1 (left), 2, 3, 4 or 5, got {event.get('button')!r}")
    return event


def key_code(name: Any) -> int:
    """pygame's code for a key name as in its ``K_`` constants: "space", "escape", "a", …"""
    code = None
    if isinstance(name, str) and name:
        code = getattr(pygame, f"K_{name}", None) or getattr(pygame, f"K_{name.upper()}", None)
    if not isinstance(code, int):
        raise ValueError(f"key must be a pygame key name such as 'space' or 'escape', got {name!r}")
    return code


def to_pygame(event: dict[str, Any], pointer_px: tuple[int, int]) -> pygame.event.Event:
    """The SDL event for a checked event; a button event without ``pos`` happens at ``pointer_px``."""
    kind = _TYPES[event["type"]]
    pos = tuple(round(c) for c in event["pos"]) if "pos" in event else pointer_px
    if kind == pygame.MOUSEMOTION:
        return pygame.event.Event(kind, pos=pos, rel=(0, 0), buttons=(0, 0, 0))
    if kind in (pygame.MOUSEBUTTONDOWN, pygame.MOUSEBUTTONUP):
        return pygame.event.Event(kind, pos=pos, button=event.get("button", 1))
    if kind in (pygame.KEYDOWN, pygame.KEYUP):
        return pygame.event.Event(kind, key=key_code(event["key"]), mod=0, unicode="", scancode=0)
    return pygame.event.Event(kind)
