"""``telescale study run`` as a lab runs it: real processes, real recordings, a break, a signal, a closed window.

The grid is kept small (2 latencies × 2 scales, one practice trial, rings of 4 targets) so that a
whole study takes about a minute on the project's machine.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from PIL import Image

from bridges.recording import read_metadata, recorded_trials
from modeling.model_file import ScaleModel
from modeling.trials import read_trials
from teleop_core.demo import telescale_command

pytestmark = pytest.mark.timeout(420)

SMALL = ("--latencies", "0,0.1", "--scales", "0.7,1.0", "--practice", "1", "--follower-option", "n_targets=4")


class Studies:
    """``telescale study run`` processes of one test, each in its own process group, logging to a file."""

    def __init__(self, tmp_path: Path) -> None:
        self.tmp_path = tmp_path
        self.out = tmp_path / "study"
        self.started: list[subprocess.Popen[bytes]] = []

    def start(
        self, name: str, *args: str, env: dict[str, str] | None = None
    ) -> tuple[subprocess.Popen[bytes], Path]:
        log_path = self.tmp_path / f"{name}.log"
        with log_path.open("wb") as output:
            process = subprocess.Popen(
                telescale_command("study", "run", "--out", str(self.out), *args),
                stdin=subprocess.DEVNULL,
                stdout=output,
                stderr=subprocess.STDOUT,
                start_new_session=True,  # a signal goes to the runner alone, not to the roles it started
                env=None if env is None else {**os.environ, **env},
            )
        self.started.append(process)
        return process, log_path

    def run(
        self, name: str, *args: str, timeout_s: float = 200.0, env: dict[str, str] | None = None
    ) -> tuple[int, str]:
        process, log_path = self.start(name, *args, env=env)
        process.wait(timeout_s)
        return process.returncode, log_path.read_text(errors="replace")

    def kill_all(self) -> None:
        for process in self.started:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(process.pid, signal.SIGKILL)  # the runner, if still running, and all it left behind
            process.wait()


@pytest.fixture
def studies(tmp_path: Path) -> Iterator[Studies]:
    started = Studies(tmp_path)
    yield started
    started.kill_all()


def wait_for(
    condition, what: str, process: subprocess.Popen[bytes], log_path: Path, timeout_s: float = 120.0
):
    deadline = time.monotonic() + timeout_s
    while not condition():
        assert process.poll() is None, (
            f"the study exited ({process.returncode}) before {what}: " + log_path.read_text()
        )
        assert time.monotonic() < deadline, f"no {what} within {timeout_s} s: " + log_path.read_text()
        time.sleep(0.1)


def running_with(text: str) -> list[int]:
    """Pids of live (not zombie) processes whose command line contains ``text``."""
    pids = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            cmdline = (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
            state = (entry / "stat").read_text().rsplit(")", 1)[1].split()[0]
        except OSError:
            continue
        if text in cmdline and state != "Z":
            pids.append(int(entry.name))
    return pids


def test_a_study_in_two_sittings_keeps_its_first_trials_and_ends_with_the_model(studies: Studies) -> None:
    args = ("--participant", "p1", "--operator", "sim:2", *SMALL)
    code, log_text = studies.run("first", *args, "--max-trials", "2")
    assert code == 0, log_text[-3000:]
    assert "session break after 2 trials" in log_text
    folder = studies.out / "p1"
    recordings = folder / "recordings"
    first_files = {p.name: p.read_bytes() for p in recordings.iterdir()}
    assert len(first_files) == 2, sorted(first_files)
    practice_bytes, trials_bytes = (
        (folder / "practice.csv").read_bytes(),
        (folder / "trials.csv").read_bytes(),
    )

    code, log_text = studies.run("again", *args)
    assert code == 2
    assert "already holds 2 finished trials of p1: pass --resume to continue that study" in log_text
    # a model file of the same id from elsewhere is kept, not overwritten
    (studies.out / "p1.model.json").write_text("another study's model")
    code, log_text = studies.run("resumed", *args, "--resume")
    assert code == 0, log_text[-3000:]
    assert "study of p1 complete: 4 trials" in log_text
    kept = studies.out / "p1.model.previous.json"
    assert f"kept the model file that was already there as {kept}" in log_text
    assert kept.read_text() == "another study's model"

    # the first sitting's trials are untouched, to the byte
    assert (folder / "practice.csv").read_bytes() == practice_bytes
    assert (folder / "trials.csv").read_bytes().startswith(trials_bytes)
    assert all((recordings / name).read_bytes() == data for name, data in first_files.items())

    settings = json.loads((folder / "study.json").read_text())
    cells = [tuple(cell) for cell in settings["plan"]["cells"]]
    assert sorted(cells) == [(0.0, 0.7), (0.0, 1.0), (0.1, 0.7), (0.1, 1.0)]
    practice, trials = read_trials(folder / "practice.csv"), read_trials(folder / "trials.csv")
    # one numbering, Trial.index: the practice trial is 0, the plan's trials 1-4, in names and metadata too
    assert list(practice["trial"]) == [0] and list(trials["trial"]) == [1, 2, 3, 4]
    assert list(zip(trials["cell_latency_s"], trials["cell_scale"], strict=True)) == cells
    assert sorted(p.name for p in recordings.iterdir()) == sorted(
        [*practice["recording"], *trials["recording"]]
    )
    for row in [*practice.to_dict("records"), *trials.to_dict("records")]:
        path = recordings / row["recording"]
        (recorded,) = recorded_trials(path)  # one recording per trial, holding that trial
        assert path.name.startswith(f"{row['trial']:03d}_")
        assert recorded["user"] == "p1" and recorded["trial"] == row["trial"]  # the follower's own number
        assert recorded["scale"] == pytest.approx(row["cell_scale"])
        assert recorded["latency_s"] == pytest.approx(row["cell_latency_s"])
        assert row["latency_s"] == pytest.approx(row["cell_latency_s"]) and row["scale"] == pytest.approx(
            row["cell_scale"]
        )
        assert recorded["throughput"] == pytest.approx(row["throughput"], rel=0.2)
        assert read_metadata(path)["session"]["trial"] == str(row["trial"])

    model = ScaleModel.load(studies.out / "p1.model.json")
    assert model.user == "p1" and model.task == "cursor2d" and model.metric == "wp" and model.n_points == 4
    with Image.open(studies.out / "p1.report.png") as report:
        assert report.format == "PNG" and report.width > 600 and report.height > 400

    status = subprocess.run(
        telescale_command("study", "status", str(studies.out), "--participant", "p1"),
        capture_output=True,
        text=True,
        timeout=60,
        check=True,
    ).stdout
    assert "trials: 4 of 4 done" in status and "complete: model" in status


def test_sigterm_mid_trial_keeps_the_finished_trials_and_resume_sets_the_cut_trial_aside(
    studies: Studies,
) -> None:
    args = ("--participant", "p2", "--operator", "sim:3", *SMALL)
    process, log_path = studies.start("first", *args)
    folder = studies.out / "p2"
    recordings = folder / "recordings"
    wait_for(lambda: (folder / "practice.csv").exists(), "the practice trial's row", process, log_path)
    # trial 1 under way: its recorder records and its roles, the leader last, are started
    wait_for(
        lambda: log_path.read_text().count("starting leader") == 2, "trial 1's leader", process, log_path
    )
    process.send_signal(signal.SIGTERM)
    assert process.wait(60) == 130, log_path.read_text()[-3000:]
    log_text = log_path.read_text()
    assert "study interrupted during trial 1 (" in log_text
    assert "1 finished trial is saved in" in log_text and "run the same command with --resume" in log_text
    assert not running_with(f"study-{process.pid}"), "a process of the study is still running"
    assert len(read_trials(folder / "practice.csv")) == 1 and not (folder / "trials.csv").exists()
    (cut,) = recordings.glob("001_trial_*.mcap")

    code, log_text = studies.run("resumed", *args, "--resume", "--max-trials", "1")
    assert code == 0, log_text[-3000:]
    aside = cut.with_name(cut.name.replace(".mcap", ".interrupted.mcap"))
    assert f"kept the recording of an interrupted trial as {aside}" in log_text
    assert aside.stat().st_size > 0 and cut.exists()
    trials = read_trials(folder / "trials.csv")
    assert list(trials["recording"]) == [cut.name]
    (recorded,) = recorded_trials(cut)
    assert recorded["throughput"] == pytest.approx(trials.loc[0, "throughput"], rel=0.2)


def test_closing_the_mouse_window_mid_trial_stops_with_one_clear_line(
    studies: Studies, tmp_path: Path
) -> None:
    pytest.importorskip("robots.mouse.device", reason="the mouse leader is not installed")
    events = tmp_path / "events.jsonl"
    # Esc twice (the first trial is on the window by then, or by the second), then the window closes
    lines = [
        {"t_s": 1.0, "type": "motion", "pos": [640, 360]},
        {"t_s": 12.0, "type": "key_down", "key": "escape"},
        {"t_s": 12.1, "type": "key_up", "key": "escape"},
        {"t_s": 22.0, "type": "key_down", "key": "escape"},
        {"t_s": 22.1, "type": "key_up", "key": "escape"},
        {"t_s": 34.0, "type": "quit"},
    ]
    events.write_text("".join(json.dumps(line) + "\n" for line in lines))
    code, log_text = studies.run(
        "mouse",
        *("--participant", "p3", "--operator", "mouse", "--leader-option", f"events={events}", *SMALL),
        timeout_s=120,
    )
    assert code == 1, log_text[-3000:]
    assert (
        "the operator's window was closed during practice trial 0 (l0s1); 0 finished trials are saved in "
        f"{studies.out / 'p3'}; run the same command with --resume to continue"
    ) in log_text
    recordings = studies.out / "p3" / "recordings"
    aborted = sorted(recordings.glob("000_practice_l0s1.aborted*.mcap"))
    assert aborted, sorted(p.name for p in recordings.iterdir())
    assert "aborted by the operator" in log_text


def test_a_mouse_window_that_cannot_open_is_not_reported_as_closed(studies: Studies) -> None:
    pytest.importorskip("robots.mouse.device", reason="the mouse leader is not installed")
    code, log_text = studies.run(
        "no-display",
        *("--participant", "p4", "--operator", "mouse", *SMALL),
        env={"SDL_VIDEODRIVER": "no-such-driver"},  # SDL cannot open a window: the leader exits with 2
        timeout_s=120,
    )
    assert code == 1, log_text[-3000:]
    assert "cannot open a window" in log_text
    assert (
        "the mouse leader exited with code 2 (see its error above) during practice trial 0 (l0s1)" in log_text
    )
    assert "window was closed" not in log_text
