"""Key expressions: the only place they are built.

Form: ``telescale/<session>/<role>/<id>/<topic>`` for leaders and followers, and
``telescale/<session>/gateway/status`` and ``…/task/events`` for the one gateway and task of a
session (a second pair runs in its own session); ``…/config/<role>/<id>`` (queryables) and
``…/alive/<role>/<id>`` (liveliness tokens) for every process. Segments are lowercase ``[a-z0-9_-]``, validated
here, so a typo in a session or device id fails at start-up, not as silence on the bus.
Wildcards appear only in the subscription helpers (``*_any``, ``every_device``, ``session_all``).
"""

from __future__ import annotations

import re
from dataclasses import dataclass

ROOT = "telescale"
# the lookahead: Python's "$" also matches before a trailing newline; JSON Schema has no "\Z"
SEGMENT_PATTERN = r"^[a-z0-9_-]{1,64}(?!\n)$"
_SEGMENT = re.compile(SEGMENT_PATTERN)


def check_segment(value: str, what: str) -> str:
    if not _SEGMENT.match(value):
        raise ValueError(f"{what} must be 1-64 characters of [a-z0-9_-], got {value!r}")
    return value


def _key(session: str, *parts: str) -> str:
    return "/".join((ROOT, check_segment(session, "session"), *parts))


def leader_sample(session: str, leader_id: str) -> str:
    return _key(session, "leader", check_segment(leader_id, "leader id"), "sample")


def leader_feedback(session: str, leader_id: str) -> str:
    return _key(session, "leader", check_segment(leader_id, "leader id"), "feedback")


def follower_command(session: str, follower_id: str) -> str:
    return _key(session, "follower", check_segment(follower_id, "follower id"), "command")


def follower_state(session: str, follower_id: str) -> str:
    return _key(session, "follower", check_segment(follower_id, "follower id"), "state")


def follower_camera(session: str, follower_id: str) -> str:
    return _key(session, "follower", check_segment(follower_id, "follower id"), "camera")


def gateway_status(session: str) -> str:
    return _key(session, "gateway", "status")


def task_events(session: str) -> str:
    return _key(session, "task", "events")


def config(session: str, role: str, process_id: str) -> str:
    """Where a process answers queries for its configuration (the recorder stores it as metadata)."""
    return _key(session, "config", check_segment(role, "role"), check_segment(process_id, "process id"))


def config_any(session: str) -> str:
    return _key(session, "config", "**")


def alive(session: str, role: str, process_id: str) -> str:
    return _key(session, "alive", check_segment(role, "role"), check_segment(process_id, "process id"))


def alive_any(session: str) -> str:
    return _key(session, "alive", "**")


def every_device(session: str, role: str, topic: str) -> str:
    """``topic`` of every ``role`` process of a session, e.g. all leaders' samples (subscriptions only)."""
    return _key(session, check_segment(role, "role"), "*", check_segment(topic, "topic"))


def session_all(session: str) -> str:
    return _key(session, "**")


@dataclass(frozen=True)
class KeyParts:
    """A key read back: ``telescale/<session>/<role>/<id>/<topic>``, or ``…/<role>/<topic>`` for
    the session's gateway and task keys (``process_id`` "")."""

    session: str
    role: str
    process_id: str
    topic: str


def parse(key: str) -> KeyParts | None:
    """The parts of a key of the form built here; None for any other key."""
    parts = key.split("/")
    if parts[0] != ROOT or len(parts) not in (4, 5):
        return None
    if len(parts) == 5:
        return KeyParts(parts[1], parts[2], parts[3], parts[4])
    return KeyParts(parts[1], parts[2], "", parts[3])


def in_session(key: str, session: str) -> str:
    """``key`` moved into ``session`` (a replay into another session); a non-Telescale key is kept."""
    parts = key.split("/")
    if len(parts) < 3 or parts[0] != ROOT:
        return key
    return _key(session, *parts[2:])
