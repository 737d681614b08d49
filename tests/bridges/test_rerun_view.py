"""The Rerun mapping: what a session's messages become in a real .rrd, read back with rerun's own reader."""

from __future__ import annotations

import json
import math
import socket
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest
import rerun as rr
import rerun.chunk

from bridges.live_view import LiveViewConfig, viewer_bus
from bridges.rerun_view import (
    PENDING_LIMIT,
    SceneHint,
    SessionView,
    Sink,
    close_recording,
    make_blueprint,
    open_recording,
    scene_from_configs,
)
from teleop_core.bus import BusConfig
from teleop_core.cli import build_parser
from teleop_core.messages import (
    CameraImage,
    FollowerCommand,
    FollowerState,
    GatewayStatus,
    LeaderSample,
    Message,
    TaskEvent,
    TaskView,
)

SESSION = "s1"
SAMPLE = f"telescale/{SESSION}/leader/leader/sample"
FEEDBACK = f"telescale/{SESSION}/leader/leader/feedback"
COMMAND = f"telescale/{SESSION}/follower/follower/command"
STATE = f"telescale/{SESSION}/follower/follower/state"
CAMERA = f"telescale/{SESSION}/follower/follower/camera"
STATUS = f"telescale/{SESSION}/gateway/status"
EVENTS = f"telescale/{SESSION}/task/events"
EPOCH_NS = 1_800_000_000_000_000_000
LEADER_T0_S, GATEWAY_T0_S, FOLLOWER_T0_S = 100.0, 5000.0, 70.0  # three unrelated clocks


class Rrd:
    """An .rrd read back: the recording's rows by entity (sorted by log_time), its static rows, its stores."""

    def __init__(self, path: Path) -> None:
        reader = rerun.chunk.RrdReader(path)
        self.recordings = reader.recordings()
        self.blueprints = reader.blueprints()
        self.temporal: dict[str, pa.Table] = {}
        self.static: dict[str, list[str]] = {}
        batches: dict[str, list[pa.RecordBatch]] = {}
        for chunk in reader.stream().collect().stream():
            entity = chunk.entity_path.removeprefix("/")
            if chunk.is_static:
                self.static.setdefault(entity, []).extend(chunk.to_record_batch().schema.names)
            else:
                batches.setdefault(entity, []).append(chunk.to_record_batch())
        for entity, parts in batches.items():
            table = pa.Table.from_batches(parts) if len({p.schema for p in parts}) == 1 else _concat(parts)
            self.temporal[entity] = table.sort_by("log_time")
        blueprint = reader.store(store=self.blueprints[0]) if self.blueprints else None
        self.blueprint_summary = blueprint.summary() if blueprint is not None else ""

    def column(self, entity: str, name: str) -> list:
        return self.temporal[entity].column(name).to_pylist()

    def seconds(self, entity: str, timeline: str) -> np.ndarray:
        """A timeline's values in s (durations) or epoch s (log_time)."""
        return self.temporal[entity].column(timeline).cast(pa.int64()).to_numpy() / 1e9

    def points(self, entity: str, archetype: str = "Points2D") -> np.ndarray:
        return np.array([row[0] for row in self.column(entity, f"{archetype}:positions")])


def _concat(parts: list[pa.RecordBatch]) -> pa.Table:
    return pa.concat_tables([pa.Table.from_batches([p]) for p in parts], promote_options="default")


def sample(
    seq: int, t_s: float, position: tuple[float, float, float], *, clutch: bool = False
) -> LeaderSample:
    return LeaderSample(sender="leader", seq=seq, t_s=LEADER_T0_S + t_s, position=position, clutch=clutch)


def command(
    seq: int, of: LeaderSample, at_s: float, position: tuple[float, ...], scale: float
) -> FollowerCommand:
    return FollowerCommand(
        sender="gateway", seq=seq, t_s=GATEWAY_T0_S + at_s, position=position, engaged=not of.clutch,
        scale=scale, leader="leader", leader_seq=of.seq, leader_t_s=of.t_s, gateway_t_s=GATEWAY_T0_S + at_s,
    )  # fmt: skip


def state(
    seq: int,
    at_s: float,
    position: tuple[float, ...],
    *,
    holding: bool = False,
    offset: tuple[float, float, float] = (0.0, 0.0, 0.0),
    task: TaskView | None = None,
    joints: tuple[float, ...] = (),
    force_n: tuple[float, float, float] | None = None,
) -> FollowerState:
    return FollowerState(
        sender="follower", seq=seq, t_s=FOLLOWER_T0_S + at_s, position=position, holding=holding,
        engaged=True, scale=0.5, commands_applied=seq, rejected=0, task=task, rebase_offset=offset,
        joint_positions=joints, contact_force_n=force_n,
    )  # fmt: skip


def status(seq: int, at_s: float, *, rtt_s: float | None, forward_s: float, scale: float) -> GatewayStatus:
    return GatewayStatus(
        sender="gateway", seq=seq, t_s=GATEWAY_T0_S + at_s, rtt_s=rtt_s, rtt_last_s=rtt_s, nominal_rtt_s=0.2,
        forward_delay_s=forward_s, return_delay_s=forward_s, scale=scale, policy="fixed", engaged=True,
        following=True, forwarded=seq, returned=seq, dropped_forward=0, dropped_return=0, rejected={},
    )  # fmt: skip


def event(seq: int, at_s: float, kind: str, **fields: object) -> TaskEvent:
    return TaskEvent(sender="follower", seq=seq, t_s=FOLLOWER_T0_S + at_s, kind=kind, trial=0, **fields)  # type: ignore[arg-type]


def task_view(target: tuple[float, float, float], index: int, radius: float) -> TaskView:
    return TaskView(
        trial=0, target_index=index, target=target, next_target=None, target_radius=radius, clicks=index
    )


def leader_x(t_s: float) -> float:
    return 100.0 + 300.0 * t_s  # px: the operator's hand, on the leader's screen


def loop_session(
    *,
    duration_s: float = 1.0,
    forward_s: float = 0.1,
    scale: float = 0.5,
    start: tuple[float, float, float] = (1280.0, 540.0, 0.0),
    offset: tuple[float, float, float] = (0.0, 0.0, 0.0),
    z_m: float = 0.0,
) -> list[tuple[str, int, Message]]:
    """A 1 kHz leader moving right, the gateway's commands ``forward_s`` later (scaled from ``start``),
    the follower's state at 100 Hz and its task, status at 10 Hz, three task events; in arrival order."""
    arrivals: list[tuple[float, str, Message]] = []
    targets = tuple((1280.0 + 111.0 * np.cos(a), 540.0 + 111.0 * np.sin(a), z_m) for a in np.arange(10) * 0.6)
    arrivals.append((0.0, EVENTS, event(1, 0.0, "trial_start", targets=targets)))
    first = None
    position = start
    for k in range(int(duration_s * 1000)):
        t_s = k / 1000
        leader = sample(k + 1, t_s, (leader_x(t_s), 300.0, z_m))
        arrivals.append((t_s, SAMPLE, leader))
        first = first or leader
        position = (start[0] + scale * (leader.position[0] - first.position[0]), start[1], start[2])
        arrivals.append((t_s + forward_s, COMMAND, command(k + 1, leader, t_s + forward_s, position, scale)))
    for k in range(int((duration_s + forward_s) * 100)):
        t_s = k / 100
        applied = [m for at, key, m in arrivals if key == COMMAND and at <= t_s]
        where = applied[-1].position if applied else start
        follower_at = tuple(np.add(where, offset))  # the re-base offset: where it was minus the first command
        view = task_view(targets[min(k // 40, 9)], min(k // 40, 9), 20.0)
        arrivals.append(
            (t_s, STATE, state(k + 1, t_s, follower_at, holding=not applied, offset=offset, task=view))
        )
    for k in range(int((duration_s + forward_s) * 10)):
        arrivals.append(
            (
                k / 10,
                STATUS,
                status(k + 1, k / 10, rtt_s=2 * forward_s if k else None, forward_s=forward_s, scale=scale),
            )
        )
    arrivals.append((0.5, EVENTS, event(2, 0.5, "click", position=(1300.0, 540.0, z_m))))
    arrivals.append(
        (duration_s, EVENTS, event(3, duration_s, "trial_end", metrics={"throughput": 2.5, "osd": None}))
    )
    arrivals.sort(key=lambda item: item[0])
    return [(key, EPOCH_NS + int(at_s * 1e9), message) for at_s, key, message in arrivals]


def view_to_rrd(
    path: Path,
    messages: list[tuple[str, int, Message]],
    *,
    hint: SceneHint | None = None,
    path_hz: float = 60.0,
) -> tuple[SessionView, Rrd]:
    recording = open_recording(SESSION, Sink("save", str(path)))
    view = SessionView(recording, hint=hint, path_hz=path_hz)
    for index, (key, log_ns, message) in enumerate(messages):
        view.feed(key, log_ns, message)
        if index % 97 == 0:  # flushed now and then, as the live viewer does
            view.flush()
    view.finish()
    close_recording(recording)
    return view, Rrd(path)


@pytest.fixture
def session_2d(tmp_path: Path) -> Iterator[tuple[SessionView, Rrd]]:
    yield view_to_rrd(tmp_path / "s1.rrd", loop_session())


def test_a_2d_session_has_the_three_paths_each_on_its_senders_clock(session_2d) -> None:
    view, rrd = session_2d
    assert view.kind == "2d"
    assert [(r.application_id, r.recording_id) for r in rrd.recordings] == [("telescale", SESSION)]
    clocks = {
        "leader/leader/undelayed": "leader_time",
        "follower/follower/command": "gateway_time",
        "follower/follower/ee": "follower_time",
    }
    for entity, timeline in clocks.items():
        for part in (entity, f"{entity}/path"):
            names = rrd.temporal[part].column_names
            assert timeline in names and "log_time" in names, part
            assert not {"leader_time", "gateway_time", "follower_time"} - {timeline} & set(names), part
        # the newest segment ends at the newest marker
        assert (
            rrd.column(f"{entity}/path", "LineStrips2D:strips")[-1][0][-1] == rrd.points(entity)[-1].tolist()
        )
    # decimated to 60 Hz on the sender's clock; the leader's clock values are the samples' own stamps
    leader_s = rrd.seconds("leader/leader/undelayed", "leader_time")
    assert 50 <= len(leader_s) <= 61 and np.all(np.diff(leader_s) >= 1 / 60 - 1e-9)
    assert leader_s[0] == pytest.approx(LEADER_T0_S) and leader_s[-1] < LEADER_T0_S + 1.0
    assert rrd.seconds("follower/follower/command", "gateway_time")[0] == pytest.approx(GATEWAY_T0_S + 0.1)


def test_the_undelayed_path_is_the_commanded_one_without_the_delay(session_2d) -> None:
    _, rrd = session_2d
    undelayed = rrd.points("leader/leader/undelayed")
    leader_s = rrd.seconds("leader/leader/undelayed", "leader_time") - LEADER_T0_S
    # the viewer's scaler, started at the first command's position from that command's sample
    expected_x = 1280.0 + 0.5 * (leader_x(leader_s) - leader_x(0.0))
    np.testing.assert_allclose(undelayed[:, 0], expected_x, atol=1e-4)
    np.testing.assert_allclose(undelayed[:, 1], 540.0)
    # the commanded path is the same path, the forward delay (0.1 s) later on the receive clock
    command = rrd.points("follower/follower/command")
    command_log_s = rrd.seconds("follower/follower/command", "log_time")
    undelayed_log_s = rrd.seconds("leader/leader/undelayed", "log_time")
    ahead_x = np.interp(command_log_s - 0.1, undelayed_log_s, undelayed[:, 0])
    np.testing.assert_allclose(command[:, 0], ahead_x, atol=1e-3)


def test_series_targets_and_events(session_2d) -> None:
    _, rrd = session_2d
    # ms; the first status had no RTT yet
    assert rrd.column("gateway/rtt_ms", "Scalars:scalars") == [[pytest.approx(200.0)]] * 10
    assert rrd.column("gateway/forward_delay_ms", "Scalars:scalars")[0] == [pytest.approx(100.0)]
    assert rrd.column("gateway/scale", "Scalars:scalars")[0] == [0.5]
    assert "gateway_time" in rrd.temporal["gateway/scale"].column_names
    assert "SeriesLines:names" in rrd.static["gateway/rtt_ms"]
    targets = rrd.column("task/targets", "Points2D:positions")
    assert len(targets) == 1 and len(targets[0]) == 10
    assert rrd.column("task/targets", "Points2D:radii")[0] == [20.0] * 10
    current = rrd.column("task/target", "Points2D:positions")
    assert len(current) == 3  # the follower's task moved on twice in 1.1 s
    texts = [row[0] for row in rrd.column("task/events", "TextLog:text")]
    assert texts == [
        "trial 0 start: 10 targets",
        "trial 0 click at (1300, 540, 0)",
        "trial 0 end: throughput 2.5, osd n/a",
    ]
    assert "Boxes2D:half_sizes" in rrd.static["task/canvas"]
    # the blueprint: one, with the trails' visible time range set on the three path entities only
    assert len(rrd.blueprints) == 1
    for entity in ("leader/leader/undelayed", "follower/follower/command", "follower/follower/ee"):
        assert f"overrides/{entity}/path/visualizers" in rrd.blueprint_summary
    assert "TimePanelBlueprint:timeline" in rrd.blueprint_summary


def test_the_follower_rebase_offset_moves_the_command_paths_into_follower_coordinates(
    tmp_path: Path,
) -> None:
    # the gateway started before it heard the follower: its commands start at 0, the follower re-based
    offset = (1280.0, 540.0, 0.0)
    _, rrd = view_to_rrd(tmp_path / "o.rrd", loop_session(start=(0.0, 0.0, 0.0), offset=offset))
    ee = rrd.points("follower/follower/ee")
    command = rrd.points("follower/follower/command")
    undelayed = rrd.points("leader/leader/undelayed")
    assert ee[0].tolist() == [1280.0, 540.0]
    assert np.all(command[:, 0] >= 1280.0) and np.all(command[:, 1] == 540.0)
    assert np.all(undelayed[:, 0] >= 1280.0) and np.all(undelayed[:, 1] == 540.0)
    # the first command arrived while the last state still said holding: it waited for the next state
    # to tell the offset, and is drawn at its own time, from where the follower was
    assert command[0].tolist() == [1280.0, 540.0] and undelayed[0].tolist() == [1280.0, 540.0]
    assert rrd.seconds("follower/follower/command", "log_time")[0] - EPOCH_NS / 1e9 == pytest.approx(0.1)


def test_the_undelayed_scaler_holds_while_clutched_and_follows_scale_changes(tmp_path: Path) -> None:
    first = sample(1, 0.0, (10.0, 0.0, 0.0))
    messages: list[tuple[str, int, Message]] = [
        (STATE, EPOCH_NS, state(1, 0.0, (500.0, 500.0, 0.0))),
        (SAMPLE, EPOCH_NS + 1, first),
        (COMMAND, EPOCH_NS + 2, command(1, first, 0.0, (500.0, 500.0, 0.0), 1.0)),
    ]
    plan = [  # (x, clutch): moves 10, moves 30 while clutched, moves 10 more
        (20.0, False), (35.0, True), (50.0, True), (60.0, False), (70.0, False),
    ]  # fmt: skip
    for seq, (x, clutch) in enumerate(plan, start=2):
        messages.append((SAMPLE, EPOCH_NS + seq * 10, sample(seq, seq / 10, (x, 0.0, 0.0), clutch=clutch)))
    messages.append((STATUS, EPOCH_NS + 70, status(1, 0.7, rtt_s=0.0, forward_s=0.0, scale=0.5)))
    messages.append((SAMPLE, EPOCH_NS + 80, sample(7, 0.8, (80.0, 0.0, 0.0))))
    _, rrd = view_to_rrd(tmp_path / "c.rrd", messages, path_hz=1000.0)
    x = rrd.points("leader/leader/undelayed")[:, 0].tolist()
    # 500 at the command's own sample; +10; held while clutched (repeats are not drawn); re-anchored on
    # release at 60 (no jump) and +10; then at scale 0.5: +5
    assert x == [500.0, 510.0, 520.0, 525.0]


def test_a_3d_session_has_spheres_boxes_the_endoscope_and_the_contact_force(tmp_path: Path) -> None:
    messages = loop_session(start=(0.0, 0.0, -0.15), z_m=-0.17, duration_s=0.3)
    jpeg = b"\xff\xd8\xff\xe0 not really a jpeg \xff\xd9"
    for k in range(3):
        image = CameraImage(
            sender="follower", seq=k + 1, t_s=FOLLOWER_T0_S + k / 10, camera="endoscope", format="jpeg",
            width=64, height=48, data=jpeg,
        )  # fmt: skip
        messages.append((CAMERA, EPOCH_NS + k * 100_000_000 + 5, image))
    messages.append(
        (
            STATE,
            EPOCH_NS + 400_000_000,
            state(99, 0.4, (0.0, 0.0, -0.17), joints=(0.1,) * 6, force_n=(0.0, 3.0, 4.0)),
        )
    )
    messages.sort(key=lambda item: item[1])
    view, rrd = view_to_rrd(tmp_path / "3d.rrd", messages)
    assert view.kind == "3d"
    assert rrd.points("follower/follower/ee", "Points3D").shape[1] == 3
    assert "LineStrips3D:strips" in rrd.temporal["leader/leader/undelayed/path"].column_names
    centers = rrd.column("task/targets", "Ellipsoids3D:centers")
    assert len(centers[0]) == 10 and centers[0][0][2] == pytest.approx(-0.17)
    assert rrd.column("follower/follower/camera", "EncodedImage:media_type") == [["image/jpeg"]] * 3
    assert rrd.column("follower/follower/camera", "EncodedImage:blob")[0][0] == list(jpeg)
    assert rrd.column("follower/follower/contact_force_n", "Scalars:scalars")[-1] == [pytest.approx(5.0)]
    assert "Boxes3D:half_sizes" in rrd.static["task/board"] and "Boxes3D:half_sizes" in rrd.static["task/box"]
    assert len(rrd.blueprints) == 1


def test_2d_or_3d_waits_for_the_data_unless_the_configuration_says(tmp_path: Path) -> None:
    recording = open_recording(SESSION, Sink("save", str(tmp_path / "p.rrd")))
    view = SessionView(recording)
    first = sample(1, 0.0, (10.0, 0.0, 0.0))
    view.feed(SAMPLE, EPOCH_NS, first)
    view.feed(COMMAND, EPOCH_NS + 1, command(1, first, 0.0, (1.0, 2.0, 0.0), 1.0))
    view.feed(STATUS, EPOCH_NS + 2, status(1, 0.0, rtt_s=0.1, forward_s=0.05, scale=1.0))
    assert view.kind is None and view.flush() == 4  # only the gateway's time series went out
    view.feed(STATE, EPOCH_NS + 3, state(1, 0.0, (1.0, 2.0, 0.0)))
    assert view.kind == "2d" and view.flush() > 0  # the held messages went out with it
    unsettled = SessionView(recording)  # a leader alone: held, the oldest dropped beyond the bound
    for seq in range(1, PENDING_LIMIT + 6):
        unsettled.feed(SAMPLE, EPOCH_NS + seq, sample(seq, seq / 1000, (10.0, 0.0, 0.0)))
    assert unsettled.kind is None and unsettled.dropped_pending == 5
    assert SessionView(recording, hint=SceneHint("3d")).kind == "3d"
    close_recording(recording)


def test_scene_hint_from_the_recorded_configurations() -> None:
    cursor = {"plugin.name": "cursor2d", "plugin.config.canvas_width_px": "1920.0"}
    assert scene_from_configs({"config/follower/f1": cursor}) == SceneHint("2d", (1920.0, 1080.0))
    assert scene_from_configs({"config/follower/arm": {"plugin.name": "psm-mujoco"}}) == SceneHint("3d")
    assert scene_from_configs({"config/gateway/gateway": {"config.loss": "0.0"}}) == SceneHint()
    with pytest.raises(ValueError, match=r"SceneHint.kind must be one of .*'4d'"):
        SceneHint("4d")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match=r"SceneHint.canvas_px must be two positive sizes in px, got \(0"):
        SceneHint("2d", (0.0, 10.0))


def test_blueprints_of_both_kinds_name_the_trails_of_the_given_ids(tmp_path: Path) -> None:
    for kind in ("2d", "3d"):
        path = tmp_path / f"{kind}.rrd"
        recording = open_recording(SESSION, Sink("save", str(path)))
        recording.send_blueprint(make_blueprint(kind, leader_ids=["lefty"], follower_ids=["arm1", "arm2"]))
        close_recording(recording)
        summary = Rrd(path).blueprint_summary
        for entity in ("leader/lefty/undelayed", "follower/arm1/command", "follower/arm2/ee"):
            assert f"overrides/{entity}/path/visualizers" in summary, (kind, entity)
    with pytest.raises(ValueError, match=r"kind must be one of \('2d', '3d'\), got 'flat'"):
        make_blueprint("flat")  # type: ignore[arg-type]


def test_bad_sinks_and_settings_say_what_to_do(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    with pytest.raises(ValueError, match=r"--save takes a FILE.rrd, got 'view.txt'"):
        Sink("save", "view.txt")
    with pytest.raises(ValueError, match=r"a viewer URL looks like rerun\+http://127.0.0.1:9876/proxy"):
        Sink("connect", "http://somewhere")
    with pytest.raises(ValueError, match=r"folder .*nowhere does not exist"):
        open_recording(SESSION, Sink("save", str(tmp_path / "nowhere" / "v.rrd")))
    with socket.socket() as probe:  # a port nobody listens on
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    with pytest.raises(ValueError, match=r"no Rerun viewer at rerun\+http://127.0.0.1:\d+/proxy .*--save"):
        open_recording(SESSION, Sink("connect", f"rerun+http://127.0.0.1:{port}/proxy"))
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    with pytest.raises(ValueError, match=r"cannot spawn a Rerun viewer: no display .* use --save FILE.rrd"):
        open_recording(SESSION, Sink("spawn"))
    with pytest.raises(ValueError, match=r"path_hz must be in \(0, 1000\] Hz, got 0"):
        SessionView(rr.RecordingStream("telescale", recording_id="x"), path_hz=0)
    with pytest.raises(ValueError, match=r"--display-hz must be in \[1, 120\] Hz, got 500"):
        LiveViewConfig(bus=BusConfig(session=SESSION), display_hz=500)


def test_the_live_viewers_bus_downsamples_the_fast_streams_and_stamps_arrivals() -> None:
    config = viewer_bus(LiveViewConfig(BusConfig(session=SESSION, overrides=("a/b:1",)), display_hz=30.0))
    downsampling, timestamping, *rest = config.overrides
    assert downsampling.startswith("downsampling:") and timestamping == "timestamping/enabled:true"
    assert rest == ["a/b:1"]  # the user's settings come last
    for pattern, hz in (("leader/*/sample", 250.0), ("follower/*/command", 60.0), ("leader/*/feedback", 1.0)):
        assert f'"key_expr": "telescale/{SESSION}/{pattern}", "freq": {hz}' in downsampling


def test_view_is_a_telescale_subcommand() -> None:
    _, registry = build_parser()
    text = registry["view"].format_help()
    for option in ("FILE.mcap", "--save", "--spawn", "--connect", "--display-hz", "--session", "--config"):
        assert option in text, option


def test_the_undelayed_path_turns_leader_motion_as_the_gateway_does(tmp_path: Path) -> None:
    # the gateway maps the leader's +x to the follower's +y (a quarter turn about z)
    quarter_turn_z = [math.cos(math.pi / 4), 0.0, 0.0, math.sin(math.pi / 4)]
    hint = scene_from_configs(
        {"config/gateway/gateway": {"config.frame_rotation": json.dumps(quarter_turn_z)}}
    )
    assert hint.frame_rotation == pytest.approx(tuple(quarter_turn_z))
    first = sample(1, 0.0, (0.0, 0.0, 0.0))
    messages: list[tuple[str, int, Message]] = [
        (STATE, EPOCH_NS, state(1, 0.0, (500.0, 500.0, 0.0))),
        (SAMPLE, EPOCH_NS + 1, first),
        (COMMAND, EPOCH_NS + 2, command(1, first, 0.0, (500.0, 500.0, 0.0), 1.0)),
        (SAMPLE, EPOCH_NS + 10, sample(2, 0.1, (10.0, 0.0, 0.0))),
    ]
    _, rrd = view_to_rrd(tmp_path / "r.rrd", messages, hint=hint, path_hz=1000.0)
    np.testing.assert_allclose(
        rrd.points("leader/leader/undelayed"), [[500.0, 500.0], [500.0, 510.0]], atol=1e-9
    )
