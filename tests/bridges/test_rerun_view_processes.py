"""``telescale view`` for real: a recorded demo viewed offline, a live view beside the running loop,
and bad input (damaged recordings, impossible sinks) as one line and exit code 2."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import rerun.chunk
from mcap.reader import make_reader
from test_rerun_view import Rrd

from bridges.recording import read_metadata
from teleop_core import keys
from teleop_core.cli import main
from teleop_core.demo import free_tcp_port, loopback_role_args, telescale_command
from teleop_core.messages import TaskEvent

pytestmark = pytest.mark.timeout(240)

RERUN = Path(sys.executable).with_name("rerun")
SCHED_IDLE = os.SCHED_IDLE
PATHS = ("leader/leader/undelayed", "follower/follower/command", "follower/follower/ee")


def thread_policy(pid: int, tid: str) -> int:
    """The scheduling policy of one thread (field 41 of proc(5)'s stat)."""
    stat = Path(f"/proc/{pid}/task/{tid}/stat").read_text()
    return int(stat.rsplit(")", 1)[1].split()[38])


def verify(rrd: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [str(RERUN), "rrd", "verify", str(rrd)],
        capture_output=True,
        text=True,
        timeout=120,
        env={**os.environ, "CI": "true"},  # the CLI writes no analytics configuration
    )


@pytest.fixture
def demo_file(recorded_demo: tuple[Path, Path, str]) -> Path:
    """The recording of the shared delayed demo trial (250 ms round trip, scale 0.4)."""
    return recorded_demo[0]


def test_a_recorded_demo_viewed_offline_verifies_and_shows_the_delay(demo_file: Path, tmp_path: Path) -> None:
    rrd_path = tmp_path / "demo.rrd"
    result = subprocess.run(
        telescale_command("view", str(demo_file), "--save", str(rrd_path)),
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert result.returncode == 0, result.stderr
    assert "as a 2D scene" in result.stderr
    checked = verify(rrd_path)
    assert checked.returncode == 0, checked.stderr

    rrd = Rrd(rrd_path)
    session = read_metadata(demo_file)["session"]["session"]
    assert [(r.application_id, r.recording_id) for r in rrd.recordings] == [("telescale", session)]
    assert len(rrd.blueprints) == 1
    for entity in PATHS:
        assert len(rrd.temporal[entity]) > 50 and len(rrd.temporal[f"{entity}/path"]) > 50, entity
    rtt_ms = np.array([row[0] for row in rrd.column("gateway/rtt_ms", "Scalars:scalars")])
    assert 245.0 < np.median(rtt_ms) < 275.0  # the emulated 250 ms plus the loop's own
    assert len(rrd.column("task/targets", "Points2D:positions")[0]) == 10
    texts = [row[0] for row in rrd.column("task/events", "TextLog:text")]
    assert texts[0] == "trial 0 start: 10 targets" and texts[-2].startswith("trial 0 end: ")

    # the undelayed leader path is the commanded path 125 ms (the forward delay) earlier
    undelayed, command = rrd.points(PATHS[0]), rrd.points(PATHS[1])
    undelayed_s, command_s = rrd.seconds(PATHS[0], "log_time"), rrd.seconds(PATHS[1], "log_time")

    def gap_px(shift_s: float) -> float:
        ahead = np.column_stack(
            [np.interp(command_s - shift_s, undelayed_s, undelayed[:, i]) for i in (0, 1)]
        )
        inside = command_s - shift_s > undelayed_s[0]
        return float(np.median(np.hypot(*(ahead - command)[inside].T)))

    assert gap_px(0.125) < 1.0 < 5.0 < gap_px(0.0)


def test_a_recorded_psm_demo_is_viewed_as_the_3d_scene_with_the_endoscope(tmp_path: Path) -> None:
    recording, rrd_path = tmp_path / "psm.mcap", tmp_path / "psm.rrd"
    demo = ("demo", "--follower", "psm-mujoco", "--delay", "0", "--scale", "1.0", "--record", str(recording))
    result = subprocess.run(telescale_command(*demo), capture_output=True, text=True, timeout=180)
    assert result.returncode == 0, result.stderr[-3000:]
    result = subprocess.run(
        telescale_command("view", str(recording), "--save", str(rrd_path)),
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert result.returncode == 0 and "as a 3D scene" in result.stderr, result.stderr
    checked = verify(rrd_path)
    assert checked.returncode == 0, checked.stderr

    rrd = Rrd(rrd_path)
    for entity in PATHS:
        assert rrd.points(entity, "Points3D").shape[1] == 3, entity
    media = {row[0] for row in rrd.column("follower/follower/camera", "EncodedImage:media_type")}
    assert media == {"image/jpeg"} and len(rrd.temporal["follower/follower/camera"]) > 10
    assert len(rrd.column("task/targets", "Ellipsoids3D:centers")[0]) == 10
    assert "Boxes3D:half_sizes" in rrd.static["task/board"]
    assert "follower/follower/contact_force_n" in rrd.temporal
    # no delay: the undelayed leader path and the commanded path coincide (in m)
    undelayed, command = rrd.points(PATHS[0], "Points3D"), rrd.points(PATHS[1], "Points3D")
    undelayed_s, command_s = rrd.seconds(PATHS[0], "log_time"), rrd.seconds(PATHS[1], "log_time")
    ahead = np.column_stack([np.interp(command_s, undelayed_s, undelayed[:, i]) for i in range(3)])
    assert np.median(np.linalg.norm(ahead - command, axis=1)) < 0.5e-3


@pytest.mark.filterwarnings("ignore:RRD file has no footer")
def test_connect_sends_the_view_to_a_running_viewer(
    demo_file: Path, roles, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # a headless stand-in for a viewer: rerun's own gRPC server, saving what it receives
    monkeypatch.setenv("CI", "true")  # the rerun CLI writes no analytics configuration
    port, received = free_tcp_port(), tmp_path / "received.rrd"
    roles.start("rerun", [str(RERUN), "--port", str(port), "--save", str(received)])
    roles.wait_log("rerun", "Listening for gRPC connections", timeout_s=60.0)
    url = f"rerun+http://127.0.0.1:{port}/proxy"
    result = subprocess.run(
        telescale_command("view", str(demo_file), "--connect", url),
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert result.returncode == 0, result.stderr
    roles.processes["rerun"].send_signal(signal.SIGINT)  # it writes what it holds and exits
    roles.processes["rerun"].wait(30)
    reader = rerun.chunk.RrdReader(received)  # written by a server stopped by a signal: no footer
    assert [r.recording_id for r in reader.recordings()] == [read_metadata(demo_file)["session"]["session"]]
    assert len(reader.blueprints()) == 1
    entities = {chunk.entity_path for chunk in reader.stream().collect().stream()}
    assert {"/gateway/rtt_ms", "/task/targets", *(f"/{p}/path" for p in PATHS)} <= entities


def test_a_live_view_beside_the_loop_closes_a_verifying_rrd_on_sigterm(
    roles, open_probe, session_name: str, tmp_path: Path
) -> None:
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    probe = open_probe(session=session_name, listen=(endpoint,))
    events = probe.watch(keys.task_events(session_name), TaskEvent)
    common = [*loopback_role_args(session_name, endpoint), "--log-level", "INFO"]
    rrd_path = tmp_path / "live.rrd"
    roles.start("viewer", telescale_command("view", "--save", str(rrd_path), *common))
    assert not probe.bus.wait_alive({"viewer/viewer"}, timeout_s=60.0), roles.log("viewer")
    roles.start("follower", telescale_command("follower", "--backend", "cursor2d", "-o", "trials=1", *common))
    roles.start("gateway", telescale_command("gateway", "--delay", "0", "--scale", "1.0", *common))
    roles.start("leader", telescale_command("leader", "--device", "sim-operator", "--seed", "1", *common))
    events.wait(lambda e: e.kind == "trial_end", timeout_s=120.0, what="the trial's end")
    roles.assert_alive()
    # every thread of the viewer runs under SCHED_IDLE: the loop's processes always come first
    viewer_pid = roles.processes["viewer"].pid
    policies = {thread_policy(viewer_pid, tid) for tid in os.listdir(f"/proc/{viewer_pid}/task")}
    assert policies == {SCHED_IDLE}, policies
    roles.processes["viewer"].send_signal(signal.SIGTERM)
    assert roles.processes["viewer"].wait(30) == 0, roles.log("viewer")
    assert "Traceback" not in roles.log("viewer")

    checked = verify(rrd_path)
    assert checked.returncode == 0, checked.stderr
    rrd = Rrd(rrd_path)
    assert [r.recording_id for r in rrd.recordings] == [session_name]
    assert len(rrd.blueprints) == 1
    for entity in PATHS:
        assert len(rrd.temporal[entity]) > 20, entity
    assert {"leader_time", "log_time"} <= set(rrd.temporal[PATHS[0]].column_names)
    assert len(rrd.column("gateway/scale", "Scalars:scalars")) > 10
    assert "task/targets" in rrd.temporal
    assert any("end:" in row[0] for row in rrd.column("task/events", "TextLog:text"))


def _one_line_error(argv: list[str], capsys: pytest.CaptureFixture[str]) -> str:
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "Traceback" not in err, err
    return err


def test_damaged_recordings_are_one_line_saying_what_can_be_rescued(
    demo_file: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "out.rrd"
    data = demo_file.read_bytes()
    truncated = tmp_path / "truncated.mcap"
    truncated.write_bytes(data[: len(data) // 2])
    err = _one_line_error(["view", str(truncated), "--save", str(out)], capsys)
    assert "truncated" in err and f"telescale recover {truncated}" in err and "can rescue" in err
    assert not out.exists()

    # a chunk damaged in the middle, found only while converting: the partial view is not left behind
    with demo_file.open("rb") as stream:
        chunks = make_reader(stream).get_summary().chunk_indexes
    chunk = chunks[len(chunks) // 2]
    middle = chunk.chunk_start_offset + chunk.chunk_length // 2
    damaged = tmp_path / "damaged.mcap"
    damaged.write_bytes(
        data[:middle] + bytes(b ^ 0xFF for b in data[middle : middle + 64]) + data[middle + 64 :]
    )
    err = _one_line_error(["view", str(damaged), "--save", str(out)], capsys)
    assert "damaged chunk" in err and "(no view written)" in err
    assert not out.exists()

    garbage = tmp_path / "notes.mcap"
    garbage.write_text("not a recording")
    assert "not an MCAP file" in _one_line_error(["view", str(garbage), "--save", str(out)], capsys)
    assert "cannot open" in _one_line_error(
        ["view", str(tmp_path / "missing.mcap"), "--save", str(out)], capsys
    )


def test_impossible_sinks_are_one_line(
    demo_file: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    copy = shutil.copy(demo_file, tmp_path / "copy.mcap")
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    err = _one_line_error(["view", str(copy)], capsys)  # --spawn is the default
    assert "no display" in err and "--save FILE.rrd" in err and "--connect rerun+http://" in err
    err = _one_line_error(
        ["view", str(copy), "--save", "a.rrd", "--connect", "rerun+http://h:9876/proxy"], capsys
    )
    assert "choose one of --save, --connect rerun+http://h:9876/proxy" in err
    assert "--save takes a FILE.rrd" in _one_line_error(["view", str(copy), "--save", "a.txt"], capsys)
    # a Zenoh endpoint is not a viewer URL: no clash with --save
    err = _one_line_error(["view", "--connect", "tcp/127.0.0.1:7447", "--save", "a.txt"], capsys)
    assert "--save takes a FILE.rrd" in err
    err = _one_line_error(["view", str(copy), "--save", str(tmp_path / "no" / "a.rrd")], capsys)
    assert "does not exist" in err
    err = _one_line_error(["view", "--session", "BAD NAME", "--save", str(tmp_path / "a.rrd")], capsys)
    assert "session must be 1-64 characters" in err
    err = _one_line_error(["view", "--display-hz", "0", "--save", str(tmp_path / "a.rrd")], capsys)
    assert "--display-hz must be in [1, 120] Hz, got 0" in err
