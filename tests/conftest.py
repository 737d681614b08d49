"""Shared fixtures for tests that start real ``telescale`` role processes and real Zenoh sessions.

Every process a test starts is stopped by the fixture's finalizer, also when the test fails, and
its output (stdout and stderr) goes to a log file that the test can read and that is printed when
the test fails. Sessions are unique per test and multicast scouting is always off, so tests that
run in parallel never see each other.
"""

from __future__ import annotations

import itertools
import os
import subprocess
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import ExitStack
from pathlib import Path
from typing import Generic, TypeVar

import pytest

from teleop_core.bus import Bus, BusConfig, open_bus
from teleop_core.demo import ProcessGroup
from teleop_core.messages import Message, MessageError, decode

M = TypeVar("M", bound=Message)
_counter = itertools.count()


class Roles(ProcessGroup):
    """A ``ProcessGroup`` whose processes log to ``<tmp>/<name>.log``, readable while they run."""

    def __init__(self, log_dir: Path) -> None:
        super().__init__()
        self.log_dir = log_dir
        self.started_s: dict[str, float] = {}
        self.killed: set[str] = set()

    def start(
        self, name: str, command: list[str], *, prefix: tuple[str, ...] = ()
    ) -> subprocess.Popen[bytes]:
        """Start ``prefix + command`` (e.g. ``ip netns exec NS`` as prefix), output to a log file."""
        assert name not in self.processes, f"process name {name!r} used twice in one test"
        with self.log_path(name).open("wb") as handle:
            process = subprocess.Popen(
                [*prefix, *command], stdin=subprocess.DEVNULL, stdout=handle, stderr=subprocess.STDOUT
            )
        self.processes[name] = process
        self.started_s[name] = time.monotonic()
        return process

    def log_path(self, name: str) -> Path:
        return self.log_dir / f"{name}.log"

    def log(self, name: str) -> str:
        return self.log_path(name).read_text(errors="replace")

    def wait_log(self, name: str, text: str, *, timeout_s: float = 30.0) -> None:
        """Wait until ``text`` appears in the process's log; fails early if the process exits."""
        deadline = time.monotonic() + timeout_s
        while text not in self.log(name):
            if self.processes[name].poll() is not None:
                pytest.fail(f"{name} exited ({self.processes[name].returncode}) before logging {text!r}")
            if time.monotonic() > deadline:
                pytest.fail(f"{name} did not log {text!r} within {timeout_s} s")
            time.sleep(0.05)

    def kill(self, name: str) -> None:
        """SIGKILL: the process leaves no goodbye on the bus."""
        self.killed.add(name)
        self.processes[name].kill()
        self.processes[name].wait()

    def assert_alive(self) -> None:
        """Every process the test did not kill is still running."""
        dead = {name: code for name, code in self.dead().items() if name not in self.killed}
        assert not dead, f"processes exited early (exit codes): {dead}"


@pytest.fixture
def roles(tmp_path: Path) -> Iterator[Roles]:
    group = Roles(tmp_path)
    try:
        yield group
    finally:
        group.close()
        for name in group.processes:  # shown by pytest only when the test fails
            print(f"----- {name} log (last 40 lines) -----")
            print("\n".join(group.log(name).splitlines()[-40:]))


@pytest.fixture
def session_name(request: pytest.FixtureRequest) -> str:
    """A session name no other test (or parallel test run) uses."""
    stem = "".join(c if c.isalnum() else "-" for c in request.node.name.lower())[:30].strip("-")
    return f"t{os.getpid()}-{next(_counter)}-{stem}"


class Stream(Generic[M]):
    """Every message of one type received on a key, with its arrival time on the test's clock."""

    def __init__(self, message_type: type[M]) -> None:
        self.message_type = message_type
        self.items: list[tuple[float, M]] = []
        self.undecodable = 0
        self._changed = threading.Condition()

    def __call__(self, key: str, payload: bytes) -> None:
        try:
            message = decode(payload, self.message_type)
        except MessageError:
            self.undecodable += 1  # e.g. the bad messages a test publishes itself
            return
        with self._changed:
            self.items.append((time.monotonic(), message))
            self._changed.notify_all()

    def latest(self) -> M | None:
        return self.items[-1][1] if self.items else None

    def wait(
        self, predicate: Callable[[M], bool], *, timeout_s: float, what: str, since: int = 0
    ) -> tuple[float, M]:
        """The first (arrival time, message) from index ``since`` on that satisfies ``predicate``."""
        deadline = time.monotonic() + timeout_s
        index = since
        with self._changed:
            while True:
                for arrived_s, message in self.items[index:]:
                    if predicate(message):
                        return arrived_s, message
                index = len(self.items)
                remaining_s = deadline - time.monotonic()
                if remaining_s <= 0:
                    last = self.latest()
                    pytest.fail(f"timed out after {timeout_s} s waiting for {what}; last message: {last}")
                self._changed.wait(min(remaining_s, 0.5))


class Probe:
    """The test's own Zenoh session: watches keys and publishes raw (possibly bad) payloads."""

    def __init__(self, bus: Bus) -> None:
        self.bus = bus

    def watch(self, key: str, message_type: type[M]) -> Stream[M]:
        stream = Stream(message_type)
        self.bus.subscribe(key, stream)
        return stream

    def publish_raw(self, key: str, payloads: list[bytes]) -> None:
        publisher = self.bus.publisher(key, "event")  # BLOCK: none of them may be dropped
        for payload in payloads:
            publisher.put_bytes(payload)


@pytest.fixture
def open_probe() -> Iterator[Callable[..., Probe]]:
    """``open_probe(session=..., listen=(...,), connect=(...,), mode="peer")``: a probe, closed at teardown."""
    with ExitStack() as stack:

        def opener(*, session: str, **bus: object) -> Probe:
            config = BusConfig(session=session, multicast_scouting=False, **bus)  # type: ignore[arg-type]
            return Probe(stack.enter_context(open_bus(config)))

        yield opener
