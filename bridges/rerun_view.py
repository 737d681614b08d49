"""Rerun viewing: decoded bus messages → Rerun columns, the blueprint, and where the stream goes.

``SessionView`` is fed ``(key, log_time_ns, message)`` by both the live viewer (``bridges.live_view``,
receive time) and the offline converter (``convert_recording``, the MCAP log time) and turns them
into rows that ``flush()`` sends with ``send_columns``: one call per entity, whatever the number of
rows, so converting a long recording stays fast and the live viewer logs a few calls per display tick.

Entity paths mirror the keys without their ``telescale/<session>/`` prefix; every row carries the
sender's clock as its own timeline (``leader_time``, ``gateway_time``, ``follower_time``: clocks are
never merged) and the receive time ``log_time``, the one timeline every entity has, which the
blueprint opens on:

* ``leader/<id>/undelayed`` (+ ``/path``): the leader's samples as they left the operator, shown in
  follower coordinates by a ``MotionScaler`` run here on the undelayed samples (scale from the latest
  command or status, started at the first command's position from the sample that command was made
  of): the path the follower would take with no delay. The leader's raw samples are in the device's
  own frame (screen px, leader metres) and are not drawn.
* ``follower/<id>/command`` (+ ``/path``): ``FollowerCommand.position``, on the gateway's clock.
  Commands (and so the undelayed path) are in the gateway's coordinates, which the follower may
  have re-based on when it started or resumed from a hold; both are drawn in the follower's
  coordinates, plus the ``rebase_offset`` its states report (zero unless it re-based), and a point
  waits for the state that tells the offset while the follower holds.
* ``follower/<id>/ee`` (+ ``/path``): ``FollowerState.position``; ``follower/<id>/camera`` (the
  endoscope image), ``follower/<id>/contact_force_n``.
* ``gateway/rtt_ms``, ``gateway/forward_delay_ms``, ``gateway/return_delay_ms``, ``gateway/scale``.
* ``task/targets``, ``task/target`` (the current one), ``task/events`` (trial start, clicks, trial
  end with its metrics), and static scenery: ``task/canvas`` (2D) or ``task/box``, ``task/board`` (3D).

A path is drawn as one two-point segment per point, kept at most ``path_hz`` on the sender's clock
(the display rate live, ``OFFLINE_PATH_HZ`` from a recording); the blueprint shows the last
``TRAIL_S`` of segments (a visible time range on the path entities only), so each point is sent
once and the trail still follows the time cursor. 2D (the Fitts task, px, y down) or 3D (the PSM
scene, m) is taken from the follower's configuration when known, else from the data: a follower
state with joints or z ≠ 0, a camera, or any position with z ≠ 0 means 3D; messages wait (bounded)
until that is settled, the gateway's time series excepted.
"""

from __future__ import annotations

import json
import logging
import os
import socket
import sys
from collections import deque
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from functools import partial
from pathlib import Path
from typing import Any, Literal
from urllib.parse import urlparse

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from teleop_core import keys
from teleop_core.messages import (
    CameraImage,
    FollowerCommand,
    FollowerState,
    GatewayStatus,
    LeaderSample,
    Message,
    MessageError,
    TaskEvent,
    decode,
)
from teleop_core.rotations import quat_to_matrix
from teleop_core.scaling import MotionScaler

log = logging.getLogger(__name__)

APPLICATION_ID = "telescale"
LOG_TIME = "log_time"
Kind = Literal["2d", "3d"]
KINDS: tuple[Kind, ...] = ("2d", "3d")
CANVAS_PX = (2560.0, 1080.0)  # cursor2d's default screen
TRAIL_S = 4.0  # how much path the spatial view shows behind the time cursor
OFFLINE_PATH_HZ = 100.0  # path points kept per second from a recording (the follower's state rate)
IMAGE_HZ = 30.0
PENDING_LIMIT = 20_000  # messages held while 2D/3D is unsettled (~10 s of a 1 kHz leader + commands)
HISTORY_LIMIT = 12_000  # leader samples kept until the first command (> the largest 10 s delay at 1 kHz)
DEFAULT_VIEWER_URL = "rerun+http://127.0.0.1:9876/proxy"

_TIMELINE = {  # the clock each message carries, by the process that sends it
    LeaderSample: "leader_time",
    FollowerCommand: "gateway_time",
    GatewayStatus: "gateway_time",
    FollowerState: "follower_time",
    TaskEvent: "follower_time",
    CameraImage: "follower_time",
}
TIMELINES = ("leader_time", "gateway_time", "follower_time", LOG_TIME)

Rgba = tuple[int, int, int, int]


@dataclass(frozen=True)
class Style:
    label: str
    rgba: Rgba


LEADER = Style("leader (undelayed)", (31, 119, 180, 255))
COMMANDED = Style("commanded", (255, 127, 14, 255))
FOLLOWER = Style("follower", (44, 160, 44, 255))
TARGETS = Style("targets", (150, 150, 150, 110))
CURRENT_TARGET = Style("current target", (255, 215, 0, 170))
CONTACT_FORCE = Style("contact force (N)", (127, 127, 127, 255))
SCENERY_RGBA: Rgba = (120, 120, 120, 255)
BOARD_RGBA: Rgba = (140, 110, 80, 255)
_GATEWAY_SERIES = {  # status field → (entity, style); the delays in ms
    "rtt_s": ("gateway/rtt_ms", Style("RTT, filtered (ms)", (214, 39, 40, 255))),
    "forward_delay_s": (
        "gateway/forward_delay_ms",
        Style("forward delay applied (ms)", (148, 103, 189, 255)),
    ),
    "return_delay_s": ("gateway/return_delay_ms", Style("return delay applied (ms)", (140, 86, 75, 255))),
}
SCALE = Style("motion scale", (23, 190, 207, 255))


# ---------------------------------------------------------------------------------------------- scene


@dataclass(frozen=True)
class SceneHint:
    """What the processes' configurations say about the scene (None: not said, look at the data)."""

    kind: Kind | None = None
    canvas_px: tuple[float, float] = CANVAS_PX
    frame_rotation: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0)  # the gateway's, w x y z

    def __post_init__(self) -> None:
        if self.kind is not None and self.kind not in KINDS:
            raise ValueError(f"SceneHint.kind must be one of {KINDS} or None, got {self.kind!r}")
        if not all(np.isfinite(self.canvas_px)) or min(self.canvas_px) <= 0:
            raise ValueError(f"SceneHint.canvas_px must be two positive sizes in px, got {self.canvas_px}")


def scene_from_configs(configs: Mapping[str, Mapping[str, str]]) -> SceneHint:
    """The hint in configurations flattened as the recorder stores them (``config/follower/<id>``:
    ``{"plugin.name": "cursor2d", "plugin.config.canvas_width_px": "2560.0", ...}``)."""
    rotation = _gateway_frame_rotation(configs)
    hint = _scene_kind(configs)
    return replace(hint, frame_rotation=rotation)


def _gateway_frame_rotation(configs: Mapping[str, Mapping[str, str]]) -> tuple[float, float, float, float]:
    for name, values in configs.items():
        if name.startswith("config/gateway/") and "config.frame_rotation" in values:
            try:
                w, x, y, z = (float(c) for c in json.loads(values["config.frame_rotation"]))
            except (TypeError, ValueError):
                break
            return (w, x, y, z)
    return (1.0, 0.0, 0.0, 0.0)


def _scene_kind(configs: Mapping[str, Mapping[str, str]]) -> SceneHint:
    for name, values in configs.items():
        if not name.startswith("config/follower/"):
            continue
        backend = values.get("plugin.name", "")
        if backend == "cursor2d":
            try:
                canvas = (
                    float(values.get("plugin.config.canvas_width_px", CANVAS_PX[0])),
                    float(values.get("plugin.config.canvas_height_px", CANVAS_PX[1])),
                )
                return SceneHint("2d", canvas)
            except ValueError:
                return SceneHint("2d")
        if "psm" in backend:
            return SceneHint("3d")
    return SceneHint()


def kind_of(message: Message) -> Kind | None:
    """2D or 3D as far as one message tells (None: it does not)."""
    if isinstance(message, CameraImage):
        return "3d"
    if isinstance(message, FollowerState):
        return "3d" if message.joint_positions or message.position[2] != 0.0 else "2d"
    if isinstance(message, LeaderSample | FollowerCommand) and message.position[2] != 0.0:
        return "3d"
    if isinstance(message, TaskEvent) and any(target[2] != 0.0 for target in message.targets):
        return "3d"
    return None


# ---------------------------------------------------------------------------------------------- blueprint


def _trail_paths(leader_ids: Iterable[str], follower_ids: Iterable[str]) -> list[str]:
    return [f"leader/{i}/undelayed/path" for i in leader_ids] + [
        f"follower/{i}/{what}/path" for i in follower_ids for what in ("command", "ee")
    ]


def make_blueprint(
    kind: Kind,
    *,
    leader_ids: Sequence[str] = ("leader",),
    follower_ids: Sequence[str] = ("follower",),
    canvas_px: tuple[float, float] = CANVAS_PX,
) -> rrb.Blueprint:
    """The layout a view opens on: the task (2D, px) or the PSM scene (3D, m) with the three paths,
    the endoscope (3D), RTT and applied delays, scale, and the trial events, on ``log_time``.

    The trail's visible time range can only be set on named entities, hence the ids.
    """
    if kind not in KINDS:
        raise ValueError(f"kind must be one of {KINDS}, got {kind!r}")
    trail = rrb.VisibleTimeRanges(
        [
            rrb.VisibleTimeRange(
                timeline,
                start=rrb.TimeRangeBoundary.cursor_relative(seconds=-TRAIL_S),
                end=rrb.TimeRangeBoundary.cursor_relative(),
            )
            for timeline in TIMELINES
        ]
    )
    overrides = {path: trail for path in _trail_paths(leader_ids, follower_ids)}
    not_spatial = [f"- /follower/{i}/{what}" for i in follower_ids for what in ("camera", "contact_force_n")]
    contents = ["+ /task/**", "- /task/events", "+ /leader/**", "+ /follower/**", *not_spatial]
    series = [
        rrb.TimeSeriesView(
            name="delay (ms)",
            origin="/gateway",
            contents=["+ /gateway/rtt_ms", "+ /gateway/forward_delay_ms", "+ /gateway/return_delay_ms"],
        ),
        rrb.TimeSeriesView(name="scale", origin="/gateway", contents=["+ /gateway/scale"]),
    ]
    events = rrb.TextLogView(name="trial events", origin="/task/events")
    if kind == "2d":
        scene: rrb.View = rrb.Spatial2DView(
            name="task (px)",
            origin="/",
            contents=contents,
            overrides=overrides,
            visual_bounds=rrb.VisualBounds2D(x_range=[0.0, canvas_px[0]], y_range=[0.0, canvas_px[1]]),
        )
        side = rrb.Vertical(*series, events)
    else:
        scene = rrb.Spatial3DView(name="PSM scene (m)", origin="/", contents=contents, overrides=overrides)
        cameras = [
            rrb.Spatial2DView(name=f"endoscope ({i})", origin=f"/follower/{i}/camera") for i in follower_ids
        ]
        force = rrb.TimeSeriesView(
            name="contact force (N)",
            origin="/follower",
            contents=[f"+ /follower/{i}/contact_force_n" for i in follower_ids],
        )
        side = rrb.Vertical(*cameras, *series, force, events)
    return rrb.Blueprint(
        rrb.Horizontal(scene, side, column_shares=[3, 2]),
        rrb.TimePanel(timeline=LOG_TIME),
        collapse_panels=False,
    )


# ---------------------------------------------------------------------------------------------- rows


ColumnMaker = Callable[[list[Any]], Iterable[Any]]
_TargetsRow = tuple[tuple[Sequence[float], ...], float]  # centres, radius


@dataclass
class _Rows:
    """Rows of one entity on one sender timeline, waiting for ``send_columns``."""

    timeline: str
    make_columns: ColumnMaker
    sender_s: list[float] = field(default_factory=list)
    log_ns: list[int] = field(default_factory=list)
    values: list[Any] = field(default_factory=list)

    def add(self, sender_s: float, log_ns: int, value: Any) -> None:
        self.sender_s.append(sender_s)
        self.log_ns.append(log_ns)
        self.values.append(value)

    def send(self, recording: rr.RecordingStream, entity: str) -> int:
        count = len(self.values)
        if count:
            recording.send_columns(
                entity,
                indexes=[
                    rr.TimeColumn(self.timeline, duration=np.asarray(self.sender_s)),
                    rr.TimeColumn(LOG_TIME, timestamp=np.asarray(self.log_ns, dtype="datetime64[ns]")),
                ],
                columns=self.make_columns(self.values),
            )
            self.sender_s, self.log_ns, self.values = [], [], []
        return count


class _Path:
    """A decimated path: each kept point is a marker row and a segment row from the previous point."""

    def __init__(self, period_s: float) -> None:
        self.period_s = period_s
        self._last_s = -np.inf
        self._last: tuple[float, ...] | None = None

    def keep(self, sender_s: float, position: tuple[float, ...]) -> tuple[float, ...] | None:
        """The previous kept point if ``position`` is kept (itself for the first), else None."""
        if sender_s - self._last_s < self.period_s or position == self._last:
            return None
        previous = self._last or position
        self._last_s, self._last = sender_s, position
        return previous


class _Undelayed:
    """One leader's undelayed samples through a ``MotionScaler`` of the viewer's own (module docstring)."""

    def __init__(self, frame_rotation: tuple[float, float, float, float]) -> None:
        self.frame_rotation = quat_to_matrix(frame_rotation)  # as the gateway maps leader motion
        self.scaler: MotionScaler | None = None
        self._history: deque[tuple[int, LeaderSample]] = deque(maxlen=HISTORY_LIMIT)
        self._last_seq = -1

    def on_sample(self, sample: LeaderSample, log_ns: int) -> list[tuple[LeaderSample, int, np.ndarray]]:
        if sample.seq < self._last_seq:  # a new leader process: start again at its first command
            self.scaler = None
            self._history.clear()
        self._last_seq = sample.seq
        if self.scaler is None:
            self._history.append((log_ns, sample))
            return []
        return [(sample, log_ns, self.scaler.update(sample.position, clutch=sample.clutch))]

    def on_command(self, command: FollowerCommand) -> list[tuple[LeaderSample, int, np.ndarray]]:
        if self.scaler is not None:
            self.scaler.set_scale(command.scale)
            return []
        # start where the follower was sent, from the very sample this command was made of
        self.scaler = MotionScaler(
            command.scale, start_position=command.position, frame_rotation=self.frame_rotation
        )
        replay = [(ns, s) for ns, s in self._history if s.seq >= command.leader_seq]
        self._history.clear()
        return [(s, ns, self.scaler.update(s.position, clutch=s.clutch)) for ns, s in replay]

    def on_scale(self, scale: float) -> None:
        if self.scaler is not None:
            self.scaler.set_scale(scale)


def _event_text(event: TaskEvent) -> str:
    if event.kind == "trial_start":
        return f"trial {event.trial} start: {len(event.targets)} targets"
    if event.kind == "click":
        where = (
            "" if event.position is None else " at (" + ", ".join(f"{c:.4g}" for c in event.position) + ")"
        )
        return f"trial {event.trial} click{where}"
    if event.kind == "trial_end":
        metrics = ", ".join(
            f"{name} {'n/a' if value is None else format(value, '.4g')}"
            for name, value in event.metrics.items()
        )
        return f"trial {event.trial} end: {metrics}"
    return f"task done after trial {event.trial}"


# ---------------------------------------------------------------------------------------------- the view


class SessionView:
    """Turns one session's messages into Rerun rows; ``flush()`` sends them. Not thread-safe: one
    thread feeds and flushes (the live viewer's display thread, or the offline converter)."""

    def __init__(
        self,
        recording: rr.RecordingStream,
        *,
        hint: SceneHint | None = None,
        path_hz: float = OFFLINE_PATH_HZ,
    ) -> None:
        if not 0.0 < path_hz <= 1000.0:
            raise ValueError(f"path_hz must be in (0, 1000] Hz, got {path_hz}")
        self.recording = recording
        self.hint = hint or SceneHint()
        self.path_period_s = 1.0 / path_hz
        self.kind: Kind | None = None
        self.rows_sent = 0
        self.dropped_pending = 0  # messages dropped while 2D/3D was unsettled (the bound was reached)
        self._pending: deque[tuple[str, int, Message]] = deque()
        self._rows: dict[str, _Rows] = {}
        self._paths: dict[str, _Path] = {}
        self._image_s: dict[str, float] = {}  # follower time of the last image kept, by entity
        self._undelayed: dict[str, _Undelayed] = {}
        self._commanded: dict[str, str] = {}  # leader id → the follower its commands go to
        # follower id → its re-base offset (command → follower coordinates), None while it holds
        self._offsets: dict[str, tuple[float, float, float] | None] = {}
        self._unframed: dict[str | None, deque[tuple[str, Message, int, Sequence[float], Style]]] = {}
        self._leader_ids: dict[str, None] = {}  # ordered sets
        self._follower_ids: dict[str, None] = {}
        self._targets: tuple[tuple[float, float, float], ...] = ()
        self._radius: float | None = None
        self._target_shown: tuple[object, ...] | None = None
        if self.hint.kind is not None:
            self._settle(self.hint.kind)

    # --- input ----------------------------------------------------------------------------------
    def feed(self, key: str, log_time_ns: int, message: Message) -> None:
        """One message as received on ``key`` (``telescale/<session>/...``) at ``log_time_ns`` (epoch ns)."""
        if isinstance(message, GatewayStatus):  # time series only: no need to know 2D or 3D
            self._on_status(message, log_time_ns)
            return
        self._note_ids(key, message)
        if self.kind is None:
            kind = kind_of(message)
            if kind is None:
                if len(self._pending) == PENDING_LIMIT:
                    self._pending.popleft()
                    self.dropped_pending += 1
                self._pending.append((key, log_time_ns, message))
                return
            self._settle(kind)
        self._apply(key, log_time_ns, message)

    def flush(self) -> int:
        """Send every row waiting; returns how many."""
        sent = sum(rows.send(self.recording, entity) for entity, rows in self._rows.items())
        self.rows_sent += sent
        return sent

    def finish(self) -> int:
        """The end of the data: settle 2D/3D if nothing did (2D: nothing said 3D) and send everything."""
        if self.kind is None and self._pending:
            self._settle("2d")
        return self.flush()

    # --- settling 2D/3D -------------------------------------------------------------------------
    def _settle(self, kind: Kind) -> None:
        self.kind = kind
        self._log_scenery()
        self.recording.send_blueprint(
            make_blueprint(
                kind,
                leader_ids=list(self._leader_ids) or ["leader"],
                follower_ids=list(self._follower_ids) or ["follower"],
                canvas_px=self.hint.canvas_px,
            )
        )
        log.info("viewing a %s scene", kind.upper())
        pending, self._pending = self._pending, deque()
        for key, log_ns, message in pending:
            self._apply(key, log_ns, message)

    def _note_ids(self, key: str, message: Message) -> None:
        role, process_id = _role_and_id(key)
        if role == "leader":
            self._leader_ids.setdefault(process_id)
        elif role == "follower":
            self._follower_ids.setdefault(process_id)
        if isinstance(message, FollowerCommand):
            self._leader_ids.setdefault(message.leader)

    def _log_scenery(self) -> None:
        if self.kind == "2d":
            width_px, height_px = self.hint.canvas_px
            canvas = rr.Boxes2D(
                mins=[0.0, 0.0], sizes=[width_px, height_px], colors=[SCENERY_RGBA], draw_order=-10.0
            )
            self.recording.log("task/canvas", canvas, static=True)
            return
        from robots.psm.scene import TaskScene  # the PSM's own scene: the one place its geometry lives

        scene = TaskScene()
        board_half_z = scene.board_thickness_m / 2
        self.recording.log("/", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        self.recording.log(
            "task/box",
            rr.Boxes3D(centers=[scene.box_center_m], half_sizes=[scene.box_half_m], colors=[SCENERY_RGBA]),
            static=True,
        )
        board = rr.Boxes3D(
            centers=[(0.0, 0.0, scene.board_top_z_m - board_half_z)],
            half_sizes=[(*scene.board_half_m, board_half_z)],
            colors=[BOARD_RGBA],
            fill_mode="solid",
        )
        self.recording.log("task/board", board, static=True)

    # --- mapping --------------------------------------------------------------------------------
    def _apply(self, key: str, log_ns: int, message: Message) -> None:
        role, process_id = _role_and_id(key)
        if role == "leader" and isinstance(message, FollowerState):
            return  # the leader's feedback: the follower's state again, later; its path is drawn once
        if isinstance(message, LeaderSample):
            undelayed = self._undelayed.setdefault(process_id, _Undelayed(self.hint.frame_rotation))
            self._log_undelayed(process_id, undelayed.on_sample(message, log_ns))
        elif isinstance(message, FollowerCommand):
            self._commanded[message.leader] = process_id
            undelayed = self._undelayed.setdefault(message.leader, _Undelayed(self.hint.frame_rotation))
            self._log_undelayed(message.leader, undelayed.on_command(message))
            entity = f"follower/{process_id}/command"
            self._add_commanded(process_id, entity, message, log_ns, message.position, COMMANDED)
        elif isinstance(message, FollowerState):
            self._offsets[process_id] = None if message.holding else message.rebase_offset
            waiting = self._unframed.pop(process_id, ()) if not message.holding else ()
            for point in waiting:
                self._add_commanded(process_id, *point)
            self._add_path(f"follower/{process_id}/ee", message, log_ns, message.position, FOLLOWER)
            self._on_state(process_id, message, log_ns)
        elif isinstance(message, TaskEvent):
            self._on_event(message, log_ns)
        elif isinstance(message, CameraImage):
            self._on_image(process_id, message, log_ns)

    def _log_undelayed(self, leader_id: str, points: list[tuple[LeaderSample, int, np.ndarray]]) -> None:
        follower_id = self._commanded.get(leader_id)
        for sample, log_ns, position in points:
            entity = f"leader/{leader_id}/undelayed"
            self._add_commanded(follower_id, entity, sample, log_ns, position, LEADER)

    def _add_commanded(
        self,
        follower_id: str | None,
        entity: str,
        message: Message,
        log_ns: int,
        position: Sequence[float],
        style: Style,
    ) -> None:
        """A point in command coordinates, drawn in the follower's: plus its re-base offset, which its
        next state after a hold tells (zero unless it resumed from one): until then the point waits."""
        offset = self._offsets.get(follower_id) if follower_id is not None else None
        if offset is None:
            waiting = self._unframed.setdefault(follower_id, deque(maxlen=PENDING_LIMIT))
            waiting.append((entity, message, log_ns, position, style))
            return
        self._add_path(entity, message, log_ns, np.add(position, offset).tolist(), style)

    def _add_path(
        self, entity: str, message: Message, log_ns: int, position: Sequence[float], style: Style
    ) -> None:
        path = self._paths.setdefault(entity, _Path(self.path_period_s))
        point = tuple(position[: self._dims])
        previous = path.keep(message.t_s, point)
        if previous is None:
            return
        timeline = _TIMELINE[type(message)]
        marker = self._series(entity, timeline, self._points_columns, partial(self._marker_style, style))
        marker.add(message.t_s, log_ns, point)
        line = self._series(
            f"{entity}/path", timeline, self._strips_columns, partial(self._line_style, style)
        )
        line.add(message.t_s, log_ns, (previous, point))

    def _on_status(self, status: GatewayStatus, log_ns: int) -> None:
        for undelayed in self._undelayed.values():
            undelayed.on_scale(status.scale)
        for field_name, (entity, style) in _GATEWAY_SERIES.items():
            value_s = getattr(status, field_name)
            if value_s is not None:  # no RTT until the first echo
                self._scalar(entity, status, log_ns, value_s * 1e3, style)
        self._scalar("gateway/scale", status, log_ns, status.scale, SCALE)

    def _on_state(self, follower_id: str, state: FollowerState, log_ns: int) -> None:
        if state.contact_force_n is not None:
            force_n = float(np.linalg.norm(state.contact_force_n))
            self._scalar(f"follower/{follower_id}/contact_force_n", state, log_ns, force_n, CONTACT_FORCE)
        task = state.task
        if task is None:
            return
        radius_changed = task.target_radius != self._radius
        self._radius = task.target_radius
        if radius_changed and self._targets:
            self._log_targets(state, log_ns)
        shown = (task.trial, task.target_index, task.target, task.target_radius)
        if shown != self._target_shown and not task.done:
            self._target_shown = shown
            style = partial(self._targets_style, CURRENT_TARGET, draw_order=10.0)
            self._series("task/target", "follower_time", self._targets_columns, style).add(
                state.t_s, log_ns, ((task.target,), task.target_radius)
            )

    def _on_event(self, event: TaskEvent, log_ns: int) -> None:
        self._series("task/events", "follower_time", _text_columns).add(event.t_s, log_ns, _event_text(event))
        if event.kind == "trial_start" and event.targets:
            self._targets = event.targets
            if self._radius is not None:
                self._log_targets(event, log_ns)

    def _log_targets(self, message: Message, log_ns: int) -> None:
        style = partial(self._targets_style, TARGETS, draw_order=0.0)
        self._series("task/targets", "follower_time", self._targets_columns, style).add(
            message.t_s, log_ns, (self._targets, self._radius)
        )

    def _on_image(self, follower_id: str, image: CameraImage, log_ns: int) -> None:
        entity = f"follower/{follower_id}/camera"
        if image.t_s - self._image_s.get(entity, -np.inf) >= 1.0 / IMAGE_HZ:
            self._image_s[entity] = image.t_s
            self._series(entity, "follower_time", _image_columns).add(image.t_s, log_ns, image)

    def _scalar(self, entity: str, message: Message, log_ns: int, value: float, style: Style) -> None:
        lines = partial(rr.SeriesLines, names=style.label, colors=[style.rgba])
        self._series(entity, _TIMELINE[type(message)], _scalar_columns, lines).add(message.t_s, log_ns, value)

    def _series(
        self,
        entity: str,
        timeline: str,
        make_columns: ColumnMaker,
        style: Callable[[], rr.AsComponents] | None = None,
    ) -> _Rows:
        """The rows of ``entity``; on first use its ``style()`` (colours, names, sizes) is logged static."""
        rows = self._rows.get(entity)
        if rows is None:
            rows = self._rows[entity] = _Rows(timeline, make_columns)
            if style is not None:
                self.recording.log(entity, style(), static=True)
        return rows

    # --- 2D/3D archetypes -----------------------------------------------------------------------
    @property
    def _dims(self) -> int:
        return 2 if self.kind == "2d" else 3

    def _marker_style(self, style: Style) -> rr.AsComponents:
        radius, colors, label = rr.Radius.ui_points(6.0), [style.rgba], style.label
        if self.kind == "2d":
            return rr.Points2D.from_fields(
                colors=colors, radii=radius, labels=label, show_labels=True, draw_order=30.0
            )
        return rr.Points3D.from_fields(colors=colors, radii=radius, labels=label, show_labels=True)

    def _line_style(self, style: Style) -> rr.AsComponents:
        radius = rr.Radius.ui_points(1.5)
        if self.kind == "2d":
            return rr.LineStrips2D.from_fields(colors=[style.rgba], radii=radius, draw_order=20.0)
        return rr.LineStrips3D.from_fields(colors=[style.rgba], radii=radius)

    def _targets_style(self, style: Style, *, draw_order: float) -> rr.AsComponents:
        if self.kind == "2d":
            return rr.Points2D.from_fields(colors=[style.rgba], draw_order=draw_order)
        return rr.Ellipsoids3D.from_fields(colors=[style.rgba], fill_mode="solid")

    def _points_columns(self, points: list[tuple[float, ...]]) -> Iterable[Any]:
        archetype = rr.Points2D if self.kind == "2d" else rr.Points3D
        return archetype.columns(positions=np.asarray(points))

    def _strips_columns(self, segments: list[tuple[tuple[float, ...], ...]]) -> Iterable[Any]:
        archetype = rr.LineStrips2D if self.kind == "2d" else rr.LineStrips3D
        return archetype.columns(strips=np.asarray(segments))  # one array: rerun's fast path

    def _targets_columns(self, rows: list[_TargetsRow]) -> Iterable[Any]:
        """Each row: the targets' centres and their radius (circles in 2D, spheres in 3D)."""
        centres = np.concatenate([np.asarray(targets, dtype=float)[:, : self._dims] for targets, _ in rows])
        radii = np.concatenate([np.full(len(targets), radius) for targets, radius in rows])
        if self.kind == "2d":
            columns = rr.Points2D.columns(positions=centres, radii=radii)
        else:
            columns = rr.Ellipsoids3D.columns(
                centers=centres, half_sizes=np.repeat(radii[:, None], 3, axis=1)
            )
        return columns.partition([len(targets) for targets, _ in rows])


def _role_and_id(key: str) -> tuple[str, str]:
    """``telescale/<session>/<role>/<id>/<topic>`` → (role, id); ("gateway"/"task", "") otherwise."""
    parts = keys.parse(key)
    return ("", "") if parts is None else (parts.role, parts.process_id)


def _scalar_columns(values: list[float]) -> Iterable[Any]:
    return rr.Scalars.columns(scalars=np.asarray(values, dtype=float))


def _text_columns(texts: list[str]) -> Iterable[Any]:
    return rr.TextLog.columns(text=texts, level=["INFO"] * len(texts))


def _image_columns(images: list[CameraImage]) -> Iterable[Any]:
    return rr.EncodedImage.columns(
        blob=[image.data for image in images], media_type=[f"image/{image.format}" for image in images]
    )


# ---------------------------------------------------------------------------------------------- sinks

SinkKind = Literal["spawn", "save", "connect"]
SINK_KINDS: tuple[SinkKind, ...] = ("spawn", "save", "connect")
_VIEWER_SCHEMES = ("rerun", "rerun+http", "rerun+https")


@dataclass(frozen=True)
class Sink:
    """Where a view goes: a viewer spawned here, an ``.rrd`` file, or a running viewer's URL."""

    kind: SinkKind = "spawn"
    target: str = ""  # the .rrd path (save) or the viewer's URL (connect)

    def __post_init__(self) -> None:
        if self.kind not in SINK_KINDS:
            raise ValueError(f"Sink.kind must be one of {SINK_KINDS}, got {self.kind!r}")
        if self.kind == "save" and not self.target.endswith(".rrd"):
            raise ValueError(f"--save takes a FILE.rrd, got {self.target!r}")
        if self.kind == "connect":
            url = urlparse(self.target)
            if url.scheme not in _VIEWER_SCHEMES or not url.hostname or url.port is None:
                raise ValueError(
                    f"a viewer URL looks like {DEFAULT_VIEWER_URL}, got {self.target!r} "
                    f"(scheme one of {', '.join(_VIEWER_SCHEMES)}, with host and port)"
                )


def open_recording(recording_id: str, sink: Sink) -> rr.RecordingStream:
    """A recording stream (application ``telescale``, recording id = the session) sent to ``sink``.

    Raises ``ValueError`` saying what to do instead when the sink cannot work: no display to spawn a
    viewer on, nothing listening at the URL, a folder that does not exist.
    """
    recording = rr.RecordingStream(APPLICATION_ID, recording_id=recording_id)
    # every temporal row carries its own log_time (receive or MCAP time): no SDK clock beside it
    recording.set_log_time_enabled(False)
    recording.set_log_tick_enabled(False)
    if sink.kind == "save":
        path = Path(sink.target)
        if not path.parent.is_dir():
            raise ValueError(f"--save {path}: folder {path.parent} does not exist")
        recording.save(path)
    elif sink.kind == "connect":
        url = urlparse(sink.target)
        try:
            socket.create_connection((url.hostname, url.port), timeout=2.0).close()
        except OSError as exc:
            raise ValueError(
                f"no Rerun viewer at {sink.target} ({exc.strerror or exc}): start one with 'rerun' there, "
                "or use --save FILE.rrd"
            ) from None
        recording.connect_grpc(sink.target)
    else:
        _spawn(recording)
    return recording


def _spawn(recording: rr.RecordingStream) -> None:
    if sys.platform.startswith("linux") and not (
        os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")
    ):
        raise ValueError(
            "cannot spawn a Rerun viewer: no display (neither DISPLAY nor WAYLAND_DISPLAY is set); "
            f"use --save FILE.rrd, or --connect {DEFAULT_VIEWER_URL} to a viewer running elsewhere"
        )
    beside = Path(sys.executable).with_name("rerun")  # the viewer of this venv's rerun-sdk
    try:
        rr.spawn(recording=recording, executable_path=str(beside) if beside.exists() else None)
    except RuntimeError as exc:
        raise ValueError(f"cannot spawn a Rerun viewer: {str(exc).splitlines()[0]}") from None


def close_recording(recording: rr.RecordingStream) -> None:
    """Send what is buffered and close the sink (an .rrd gets its footer, so it verifies)."""
    recording.flush()
    recording.disconnect()


# ---------------------------------------------------------------------------------------------- offline


@dataclass(frozen=True)
class ConvertReport:
    messages: int  # viewed
    skipped: int  # no schema (unknown key, or not a valid message when recorded) or not decodable
    rows: int
    kind: Kind | None


def recording_session(path: Path) -> tuple[str, SceneHint]:
    """The session a recording holds (its ``session`` metadata, else its first key) and its scene hint.

    Reads the metadata first, so a damaged or truncated file fails here, before anything is written.
    """
    from bridges.recording import read_metadata, recorded_session

    metadata = read_metadata(path)
    session = recorded_session(path, metadata) or path.stem
    return keys.check_segment(session, "session"), scene_from_configs(metadata)


def convert_recording(
    path: Path, recording: rr.RecordingStream, *, hint: SceneHint | None = None, flush_every: int = 20_000
) -> ConvertReport:
    """View a recording: every message in log-time order through a ``SessionView``, MCAP log time as
    ``log_time``; raises ``bridges.recording.RecordingError`` on a damaged file."""
    from bridges.recording import read_messages

    view = SessionView(recording, hint=hint)
    viewed = skipped = 0
    for recorded in read_messages(path):
        message_type = recorded.message_type
        if message_type is None:
            skipped += 1
            continue
        try:
            message = decode(recorded.payload, message_type)
        except MessageError:
            skipped += 1
            continue
        view.feed(recorded.topic, recorded.log_time_ns, message)
        viewed += 1
        if viewed % flush_every == 0:
            view.flush()
    view.finish()
    return ConvertReport(messages=viewed, skipped=skipped, rows=view.rows_sent, kind=view.kind)
