"""``telescale demo`` as a user runs it: a whole delayed trial, and Ctrl-C stopping everything it started."""

from __future__ import annotations

import contextlib
import csv
import io
import os
import signal
import subprocess
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from modeling.trials import TRIAL_COLUMNS, read_trials
from teleop_core.demo import telescale_command

pytestmark = pytest.mark.timeout(150)

DEMO = ("demo", "--delay", "0.25", "--scale", "0.4", "--seed", "1", "--trials", "1")
STARTUP_LINES = ("leader leader: device", "gateway gateway:", "follower follower: backend")


@pytest.fixture
def demo_process() -> Iterator[list[subprocess.Popen[bytes]]]:
    """Demos started by a test, each in its own process group, killed with all children at teardown."""
    started: list[subprocess.Popen[bytes]] = []
    yield started
    for process in started:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(process.pid, signal.SIGKILL)  # the demo, if still running, and all it left behind
        process.wait()


def test_demo_prints_and_writes_one_plausible_trial(tmp_path: Path, demo_process):
    out = tmp_path / "trials.csv"
    with (tmp_path / "demo.log").open("wb") as stderr:
        process = subprocess.Popen(
            telescale_command(*DEMO, "--out", str(out)),
            stdin=subprocess.DEVNULL,
            stdout=subprocess.PIPE,
            stderr=stderr,
            start_new_session=True,
        )
    demo_process.append(process)
    stdout, _ = process.communicate(timeout=120)
    log_text = (tmp_path / "demo.log").read_text(errors="replace")
    assert process.returncode == 0, log_text[-3000:]

    rows = list(csv.reader(io.StringIO(stdout.decode())))
    assert tuple(rows[0][: len(TRIAL_COLUMNS)]) == TRIAL_COLUMNS, stdout
    assert len(rows) == 2, f"expected a header and one row, got {stdout!r}"
    row = dict(zip(rows[0], rows[1], strict=True))
    assert row["user"] == "sim1" and int(row["trial"]) == 0
    assert float(row["latency_s"]) == 0.25 and float(row["scale"]) == 0.4
    assert int(row["clutches"]) == 0
    assert float(row["throughput"]) > 0 and float(row["movement_time_s"]) > 0
    assert float(row["total_error"]) >= float(row["target_error"]) >= 0
    assert float(row["rtt_measured_s"]) >= 0.25  # the echo RTT includes the emulated 0.25 s

    frame = read_trials(out)
    assert len(frame) == 1
    assert frame.loc[0, "user"] == "sim1" and frame.loc[0, "throughput"] == pytest.approx(
        float(row["throughput"])
    )


def test_demo_runs_a_3d_trial_on_the_mujoco_psm(tmp_path: Path, demo_process):
    out = tmp_path / "trials.csv"
    with (tmp_path / "demo.log").open("wb") as stderr:
        process = subprocess.Popen(
            telescale_command(*DEMO, "--follower", "psm-mujoco", "--out", str(out)),
            stdin=subprocess.DEVNULL,
            stdout=subprocess.PIPE,
            stderr=stderr,
            start_new_session=True,
        )
    demo_process.append(process)
    stdout, _ = process.communicate(timeout=140)
    log_text = (tmp_path / "demo.log").read_text(errors="replace")
    assert process.returncode == 0, log_text[-3000:]
    assert "device sim-operator" in log_text and "backend psm-mujoco" in log_text
    frame = read_trials(out)
    assert len(frame) == 1 and stdout.decode().count("\n") == 2  # the header and the row, printed
    row = frame.loc[0]
    assert row["user"] == "sim1" and row["latency_s"] == 0.25 and row["scale"] == 0.4
    # lengths in mm: the targets are 10 mm wide and 57-78 mm apart
    assert 40.0 < row["effective_distance"] < 100.0
    assert 0.0 <= row["target_error"] < 10.0
    assert row["force_penalty"] >= 0.0 and row["throughput"] > 0


def _children(pid: int) -> dict[int, str]:
    """Direct children of ``pid``, with their start time (to tell a reused pid apart)."""
    children = {}
    for task in Path(f"/proc/{pid}/task").iterdir():
        for child in (task / "children").read_text().split():
            children[int(child)] = _start_time(int(child))
    return children


def _start_time(pid: int) -> str:
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except FileNotFoundError:
        return ""
    fields = stat.rsplit(")", 1)[1].split()
    return "" if fields[0] == "Z" else fields[19]  # state, ..., starttime (field 22 of stat)


def _running_with(text: str) -> list[int]:
    """Pids of live processes whose command line contains ``text``."""
    pids = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                cmdline = (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
            except OSError:
                continue
            if text in cmdline and _start_time(int(entry.name)):
                pids.append(int(entry.name))
    return pids


def test_sigint_stops_every_process_the_demo_started(tmp_path: Path, demo_process):
    log_path = tmp_path / "demo.log"
    with log_path.open("wb") as output:
        process = subprocess.Popen(
            telescale_command(*DEMO),
            stdin=subprocess.DEVNULL,
            stdout=output,
            stderr=subprocess.STDOUT,
            start_new_session=True,  # SIGINT goes to the demo alone, not to its children too
        )
    demo_process.append(process)
    deadline = time.monotonic() + 30
    while not all(line in log_path.read_text(errors="replace") for line in STARTUP_LINES):
        assert process.poll() is None, log_path.read_text(errors="replace")
        assert time.monotonic() < deadline, "the demo's three roles did not all start within 30 s"
        time.sleep(0.1)
    children = _children(process.pid)
    assert len(children) == 3, f"expected leader, gateway and follower, got {children}"
    session = f" --session demo-{process.pid} "  # every role's command line names the demo's session
    assert sorted(_running_with(session)) == sorted(children)

    process.send_signal(signal.SIGINT)
    assert process.wait(timeout=30) == 130, log_path.read_text(errors="replace")[-3000:]
    left = {pid: t for pid, t in children.items() if _start_time(pid) == t}
    assert not left, f"the demo left children running: {left}"
    assert not _running_with(session), "a process of the demo's session is still running"
    assert "demo interrupted" in log_path.read_text(errors="replace")
