"""A recorded ``telescale demo``: its trials table from the recording, and its operator replayed.

One demo (about 25 s, the ``recorded_demo`` fixture) is recorded for the bridge tests. ``telescale
trials --from events`` on the recording must give the table the live demo printed, and the default
table, recomputed from the recorded states and clicks, must be close to it (as must a recorded PSM
demo's), also from a salvaged file without the trial_end event. Then ``telescale replay --only
leader`` drives a fresh gateway at another delay and a fresh follower in a new session, and that
follower must finish the trial.
"""

from __future__ import annotations

import csv
import subprocess
from collections.abc import Callable
from pathlib import Path

import pytest

from bridges.recording import RecordingWriter, read_messages, read_metadata
from teleop_core import keys
from teleop_core.demo import free_tcp_port, loopback_role_args, telescale_command
from teleop_core.messages import FollowerState, LeaderSample, TaskEvent, decode

pytestmark = pytest.mark.timeout(200)


def _rows(path: Path) -> list[dict[str, str]]:
    with path.open(newline="") as handle:
        return list(csv.DictReader(handle))


def test_the_recording_holds_the_session_and_its_configuration(recorded_demo: tuple[Path, Path, str]) -> None:
    recording, _, seed = recorded_demo
    meta = read_metadata(recording)
    assert {k: meta["session"][k] for k in ("user", "trials", "delay_s", "scale", "seed")} == {
        "user": f"sim{seed}",
        "trials": "1",
        "delay_s": "0.25",
        "scale": "0.4",
        "seed": seed,
    }
    assert meta["config/gateway/gateway"]["config.forward.delay_s"] == "0.125"
    assert meta["config/gateway/gateway"]["config.policy.name"] == "fixed"
    assert meta["config/follower/follower"]["plugin.name"] == "cursor2d"
    assert meta["config/leader/leader"]["plugin.name"] == "sim-operator"
    types = {m.message_type for m in read_messages(recording)}
    assert {LeaderSample, FollowerState, TaskEvent} <= types and None not in types


def test_the_recording_runs_to_the_end_of_the_task(recorded_demo: tuple[Path, Path, str]) -> None:
    # the demo stops the recorder only after the roles: the follower's last events are in the file
    recording, _, _ = recorded_demo
    kinds = [
        decode(m.payload, TaskEvent).kind for m in read_messages(recording) if m.message_type is TaskEvent
    ]
    assert kinds[0] == "trial_start" and kinds[-1] == "task_done", kinds
    assert kinds.count("trial_end") == 1, kinds


def test_trials_from_the_recorded_events_equal_the_live_table(
    recorded_demo: tuple[Path, Path, str], tmp_path: Path
) -> None:
    recording, live, _ = recorded_demo
    out = tmp_path / "recorded.csv"
    result = subprocess.run(
        telescale_command("trials", str(recording), "--from", "events", "--out", str(out)),
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert result.returncode == 0, result.stderr
    live_rows, recorded_rows = _rows(live), _rows(out)
    assert len(live_rows) == len(recorded_rows) == 1
    # rtt_measured_s averages the status messages between trial_start and trial_end as each
    # process received them; one from the gateway can cross an event from the follower on its way
    # to the demo but not to the recorder: then the mean is over one status more or less
    for live_row, recorded_row in zip(live_rows, recorded_rows, strict=True):
        assert float(recorded_row.pop("rtt_measured_s")) == pytest.approx(
            float(live_row.pop("rtt_measured_s")), rel=0.05
        )
        assert recorded_row == live_row
    assert result.stdout.splitlines()[0].startswith("user,trial,latency_s,scale")


# How far the trials recomputed from a recording (``--from recording``, the default) may be from the
# live task's, and why. The recording has the follower's states at 100 Hz and the clicks with the
# instrument's position and the time of the cycle that took them.
# - 2D: the live task logs once per 100 Hz control cycle, and the follower publishes its state on
#   those same cycles, so the rebuilt log is the live one and every metric is exact (measured: the
#   two tables bit-identical on the demos of seeds 1–3). Before the task logged per cycle it logged
#   per command, whose arrival times (some released in bursts, microseconds apart) made the
#   gradient and Simpson's rule in the OSD unstable: recomputed OSD was 2–59 % off, and a live one
#   under a delay trace came out at −1056 px.
# - 3D, where the live task logs every 1 kHz cycle:
#   - from the click positions alone, so exact: target error, effective width/distance/difficulty,
#     target error rate (and the clutch count, the scale, the latency: equal);
#   - movement time: 1 % (measured 0 on seeds 1–4); throughput and speed follow it;
#   - translation efficiency: the path between clicks is chords of 100 Hz samples instead of 1 kHz:
#     1 % (measured ≤ 0.1 %);
#   - OSD (∫ max(ṙ, 0) dt by numpy's gradient and Simpson's rule) is a few mm, and the 100 Hz
#     states miss some of the 1 kHz back-and-forth: measured −25 to +1.2 % (seeds 1–4), so it must be
#     positive and at most the live one + 10 %; total error is OSD + target error and follows it;
#   - force penalty: the time average of the contact force at 100 Hz instead of 1 kHz: 10 % or 0.05 N
#     (measured −1.8 % for seed 4; 0 for seeds 1–3, whose operator never presses the board).
_EXACT = (
    "target_error",
    "effective_width",
    "effective_distance",
    "effective_difficulty",
    "target_error_rate",
)
_BY_TIME = ("movement_time_s", "throughput", "throughput_nominal", "movement_speed", "translation_efficiency")
RECOMPUTED_TOLERANCE: dict[str, dict[str, float]] = {
    **{column: {"rel": 1e-9, "abs": 1e-9} for column in _EXACT},
    **{column: {"rel": 0.01} for column in _BY_TIME},
    "force_penalty": {"rel": 0.1, "abs": 0.05},
    "rtt_measured_s": {"rel": 0.05},  # as with the events: a status may cross an event
}


def _assert_recomputed_close(recording: Path, live: Path, out: Path, *, exact: bool) -> None:
    result = subprocess.run(
        telescale_command("trials", str(recording), "--out", str(out)),
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert result.returncode == 0, result.stderr
    live_rows, recomputed_rows = _rows(live), _rows(out)
    assert len(live_rows) == len(recomputed_rows) == 1
    for live_row, recomputed_row in zip(live_rows, recomputed_rows, strict=True):
        assert list(recomputed_row) == list(live_row)
        for column, value in live_row.items():
            if exact and column != "rtt_measured_s":
                assert recomputed_row[column] == value, column
            elif column in ("osd", "total_error"):
                assert 0 < float(recomputed_row[column]) <= 1.1 * float(value), column
            elif column in RECOMPUTED_TOLERANCE:
                expected = pytest.approx(float(value), **RECOMPUTED_TOLERANCE[column])
                assert float(recomputed_row[column]) == expected, column
            else:  # user, trial, latency, scale, clutches
                assert recomputed_row[column] == value, column


def test_2d_trials_recomputed_from_the_recording_equal_the_live_table(
    recorded_demo: tuple[Path, Path, str], tmp_path: Path
) -> None:
    recording, live, _ = recorded_demo
    _assert_recomputed_close(recording, live, tmp_path / "recomputed.csv", exact=True)


def test_3d_trials_recomputed_from_a_recorded_psm_demo_are_close_to_the_live_table(tmp_path: Path) -> None:
    recording, live = tmp_path / "psm.mcap", tmp_path / "live.csv"
    argv = ["demo", "--follower", "psm-mujoco", "--delay", "0.25", "--scale", "0.4", "--seed", "1"]
    result = subprocess.run(
        telescale_command(*argv, "--record", str(recording), "--out", str(live)),
        stdin=subprocess.DEVNULL,
        capture_output=True,
        text=True,
        timeout=150,
    )
    assert result.returncode == 0, result.stderr[-3000:]
    assert "force_penalty" in _rows(live)[0]
    _assert_recomputed_close(recording, live, tmp_path / "recomputed.csv", exact=False)


def test_a_recorded_operator_replayed_drives_a_fresh_gateway_and_follower(
    recorded_demo: tuple[Path, Path, str], roles, open_probe, session_name: str
) -> None:
    recording, _, seed = recorded_demo
    recorded_samples = sum(1 for m in read_messages(recording) if m.message_type is LeaderSample)
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    probe = open_probe(session=session_name, listen=(endpoint,))
    events = probe.watch(keys.task_events(session_name), TaskEvent)
    states = probe.watch(keys.follower_state(session_name, "follower"), FollowerState)
    common = loopback_role_args(session_name, endpoint)
    roles.start(
        "follower",
        telescale_command(
            "follower", "--backend", "cursor2d", "-o", "trials=1", "-o", f"seed={seed}", *common
        ),
    )
    roles.start("gateway", telescale_command("gateway", "--delay", "0.5", "--scale", "0.4", *common))
    replay = roles.start(
        "replay",
        telescale_command(
            "replay", str(recording), "--only", "leader", "--speed", "2", "--wait-for", "gateway/gateway",
            "--wait-for", "follower/follower", *common,
        ),
    )  # fmt: skip
    _, end = events.wait(lambda e: e.kind == "trial_end", timeout_s=120.0, what="the replayed trial's end")
    assert end.metrics["clutches"] == 0 and end.metrics["throughput"] > 0
    assert replay.wait(60) == 0, roles.log("replay")
    # every replayed sample became a command and the follower applied it (none lost, none dropped)
    states.wait(
        lambda s: s.commands_applied == recorded_samples, timeout_s=30.0, what="every command applied"
    )
    assert f"replayed {recorded_samples} messages on 1 topics into session {session_name}" in roles.log(
        "replay"
    )


def _copy(
    recording: Path, out: Path, keep: Callable[[TaskEvent | None, int], bool], *, metadata: bool = True
) -> None:
    """A copy of ``recording`` (metadata and messages) with only the messages ``keep`` accepts, given
    the message's task event (None for other messages) and the clicks copied so far."""
    clicks = 0
    with RecordingWriter(out) as writer:
        for name, values in read_metadata(recording).items() if metadata else ():
            writer.add_metadata(name, values)
        for message in read_messages(recording):
            event = decode(message.payload, TaskEvent) if message.message_type is TaskEvent else None
            if not keep(event, clicks):
                continue
            clicks += event is not None and event.kind == "click"
            writer.add(message.topic, message.log_time_ns, message.payload)


def _trials(*argv: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(telescale_command("trials", *argv), capture_output=True, text=True, timeout=60)


def test_a_salvaged_recording_gives_its_finished_trials_and_names_the_cut_off_one(
    recorded_demo: tuple[Path, Path, str], tmp_path: Path
) -> None:
    recording, _, seed = recorded_demo
    full = _trials(str(recording))
    assert full.returncode == 0, full.stderr
    # the follower's trial_end never reached the file: the recomputed table does not need it
    no_end = tmp_path / "no_end.mcap"
    _copy(recording, no_end, lambda event, _: event is None or event.kind not in ("trial_end", "task_done"))
    salvaged = _trials(str(no_end))
    assert salvaged.returncode == 0, salvaged.stderr
    assert salvaged.stdout == full.stdout
    from_events = _trials(str(no_end), "--from", "events")
    assert from_events.returncode != 0 and "no finished trial (no trial_end task event)" in from_events.stderr
    # no metadata (the follower's configuration never reached the recorder): the task from the states
    no_meta = tmp_path / "no_meta.mcap"
    _copy(recording, no_meta, lambda event, _: True, metadata=False)
    from_data = _trials(str(no_meta), "--user", f"sim{seed}")
    assert from_data.returncode == 0, from_data.stderr
    assert from_data.stdout == full.stdout
    # cut after the 4th click: no row, and the log says which trial and how far it got
    cut = tmp_path / "cut.mcap"
    _copy(recording, cut, lambda event, clicks: clicks < 4)
    result = _trials(str(cut))
    assert result.returncode != 0 and "Traceback" not in result.stderr
    assert "trial 0 incomplete: 4 of 10 clicks" in result.stderr
    assert "no finished trial (no trial with all its clicks)" in result.stderr
