"""A recorded ``telescale demo``: its trials table from the recording, and its operator replayed.

One demo (about 25 s) is recorded for the module. ``telescale trials`` on the recording must give
the table the live demo printed. Then ``telescale replay --only leader`` drives a fresh gateway at
another delay and a fresh follower in a new session, and that follower must finish the trial.
"""

from __future__ import annotations

import contextlib
import csv
import os
import signal
import subprocess
from collections.abc import Iterator
from pathlib import Path

import pytest

from bridges.recording import read_messages, read_metadata
from teleop_core import keys
from teleop_core.demo import free_tcp_port, loopback_role_args, telescale_command
from teleop_core.messages import FollowerState, LeaderSample, TaskEvent

pytestmark = pytest.mark.timeout(200)

SEED = "1"


@pytest.fixture(scope="module")
def demo_recording(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[Path, Path]]:
    """(recording, live trials CSV) of one recorded demo trial at 250 ms, scale 0.4."""
    folder = tmp_path_factory.mktemp("demo")
    recording, live = folder / "demo.mcap", folder / "live.csv"
    argv = ["demo", "--delay", "0.25", "--scale", "0.4", "--seed", SEED, "--record", str(recording)]
    with (folder / "demo.log").open("wb") as log:
        process = subprocess.Popen(
            telescale_command(*argv, "--out", str(live)),
            stdin=subprocess.DEVNULL,
            stdout=subprocess.DEVNULL,
            stderr=log,
            start_new_session=True,
        )
    try:
        returncode = process.wait(timeout=150)
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(process.pid, signal.SIGKILL)  # whatever it left behind, if it failed
        process.wait()
    assert returncode == 0, (folder / "demo.log").read_text(errors="replace")[-3000:]
    yield recording, live


def _rows(path: Path) -> list[dict[str, str]]:
    with path.open(newline="") as handle:
        return list(csv.DictReader(handle))


def test_the_recording_holds_the_session_and_its_configuration(demo_recording: tuple[Path, Path]) -> None:
    recording, _ = demo_recording
    meta = read_metadata(recording)
    assert {k: meta["session"][k] for k in ("user", "trials", "delay_s", "scale", "seed")} == {
        "user": f"sim{SEED}",
        "trials": "1",
        "delay_s": "0.25",
        "scale": "0.4",
        "seed": SEED,
    }
    assert meta["config/gateway/gateway"]["config.forward.delay_s"] == "0.125"
    assert meta["config/gateway/gateway"]["config.policy.name"] == "fixed"
    assert meta["config/follower/follower"]["plugin.name"] == "cursor2d"
    assert meta["config/leader/leader"]["plugin.name"] == "sim-operator"
    types = {m.message_type for m in read_messages(recording)}
    assert {LeaderSample, FollowerState, TaskEvent} <= types and None not in types


def test_trials_from_the_recording_equal_the_live_table(
    demo_recording: tuple[Path, Path], tmp_path: Path
) -> None:
    recording, live = demo_recording
    out = tmp_path / "recorded.csv"
    result = subprocess.run(
        telescale_command("trials", str(recording), "--out", str(out)),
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


def test_a_recorded_operator_replayed_drives_a_fresh_gateway_and_follower(
    demo_recording: tuple[Path, Path], roles, open_probe, session_name: str
) -> None:
    recording, _ = demo_recording
    recorded_samples = sum(1 for m in read_messages(recording) if m.message_type is LeaderSample)
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    probe = open_probe(session=session_name, listen=(endpoint,))
    events = probe.watch(keys.task_events(session_name), TaskEvent)
    states = probe.watch(keys.follower_state(session_name, "follower"), FollowerState)
    common = loopback_role_args(session_name, endpoint)
    roles.start(
        "follower",
        telescale_command(
            "follower", "--backend", "cursor2d", "-o", "trials=1", "-o", f"seed={SEED}", *common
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
