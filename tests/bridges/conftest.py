"""Fixtures shared by the bridge tests."""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
from collections.abc import Iterator
from pathlib import Path

import pytest

from teleop_core.demo import telescale_command

DEMO_SEED = "1"


@pytest.fixture(scope="session")
def recorded_demo(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[Path, Path, str]]:
    """(recording, live trials CSV, seed) of one demo trial at 250 ms, scale 0.4, recorded by
    ``telescale demo --record``: about 25 s, so made once for every test that reads one."""
    folder = tmp_path_factory.mktemp("demo")
    recording, live = folder / "demo.mcap", folder / "live.csv"
    argv = ["demo", "--delay", "0.25", "--scale", "0.4", "--seed", DEMO_SEED, "--record", str(recording)]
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
    yield recording, live, DEMO_SEED
