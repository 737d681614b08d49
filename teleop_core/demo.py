"""``telescale demo``: the whole loop on this machine, as separate processes over loopback Zenoh.

The demo process opens the loopback endpoint the three roles connect to, starts them with the same
``telescale`` command a user would type, collects the trial_end events into the trials table, and
stops every process it started, on success, on failure and on Ctrl-C.
"""

from __future__ import annotations

import logging
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Collection
from dataclasses import dataclass
from pathlib import Path

from modeling.trials import format_rows, write_trials
from teleop_core import keys, plugins
from teleop_core.bus import Bus, BusConfig, open_bus
from teleop_core.messages import GatewayStatus, MessageError, TaskEvent, decode
from teleop_core.scaling import check_scale
from teleop_core.session import TrialCollector

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class DemoConfig:
    delay_s: float = 0.25
    scale: float = 0.4
    seed: int = 0
    trials: int = 1
    user: str = "sim0"
    timeout_s: float = 120.0
    follower: str = "cursor2d"
    log_level: str = "INFO"
    record: Path | None = None  # an MCAP file: a `telescale record` process records the session

    def __post_init__(self) -> None:
        if not 0.0 <= self.delay_s <= 10.0:
            raise ValueError(f"--delay must be in [0, 10] s, got {self.delay_s}")
        check_scale(self.scale)
        if not 1 <= self.trials <= 1000:
            raise ValueError(f"--trials must be in [1, 1000], got {self.trials}")
        if not self.timeout_s > 0:
            raise ValueError(f"--timeout-s must be > 0, got {self.timeout_s}")


def free_tcp_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def loopback_role_args(session: str, endpoint: str) -> list[str]:
    return [
        "--session",
        session,
        "--connect",
        endpoint,
        "--listen",
        "tcp/127.0.0.1:0",
        "--no-multicast-scouting",
    ]


def telescale_command(*args: str) -> list[str]:
    return [sys.executable, "-m", "teleop_core", *args]


class ProcessGroup:
    """Child processes that are all stopped (SIGTERM, then SIGKILL) when the group closes.

    The processes named in ``last`` are stopped only once the others have exited and ``settle_s``
    has passed: a recorder, so that what the others sent up to their end (the last states, a
    trial_end or task_done in flight) reaches it before it closes its file.
    """

    def __init__(self, *, last: Collection[str] = (), settle_s: float = 0.5) -> None:
        self.processes: dict[str, subprocess.Popen[bytes]] = {}
        self._last = frozenset(last)
        self._settle_s = settle_s

    def start(self, name: str, command: list[str]) -> subprocess.Popen[bytes]:
        log.info("starting %s: %s", name, " ".join(command[2:]))
        self.processes[name] = subprocess.Popen(command, stdin=subprocess.DEVNULL)
        return self.processes[name]

    def dead(self) -> dict[str, int]:
        return {name: p.returncode for name, p in self.processes.items() if p.poll() is not None}

    def stop(self, names: Collection[str], timeout_s: float = 5.0) -> None:
        """SIGTERM the named processes together, wait for them, and SIGKILL any still there after ``timeout_s``."""
        chosen = {name: process for name, process in self.processes.items() if name in names}
        for process in chosen.values():
            if process.poll() is None:
                process.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + timeout_s
        for name, process in chosen.items():
            try:
                process.wait(max(deadline - time.monotonic(), 0.1))
            except subprocess.TimeoutExpired:
                log.warning("%s did not stop within %.0f s; killing it", name, timeout_s)
                process.kill()
                process.wait()

    def close(self, timeout_s: float = 5.0) -> None:
        self.stop([name for name in self.processes if name not in self._last], timeout_s)
        last = [name for name in self.processes if name in self._last]
        if any(self.processes[name].poll() is None for name in last):
            time.sleep(self._settle_s)  # what the others sent last is still on its way to these
        self.stop(last, timeout_s)

    def __enter__(self) -> ProcessGroup:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _start_recorder(
    config: DemoConfig, group: ProcessGroup, bus: Bus, common: list[str], stop: threading.Event
) -> bool:
    """Start `telescale record` and wait until it records (its token follows its subscription)."""
    meta = {
        "user": config.user,
        "trials": config.trials,
        "delay_s": config.delay_s,
        "scale": config.scale,
        "seed": config.seed,
        "follower": config.follower,
    }
    meta_args = [arg for key, value in meta.items() for arg in ("--meta", f"{key}={value}")]
    group.start("recorder", telescale_command("record", "--out", str(config.record), *meta_args, *common))
    deadline_s = time.monotonic() + 30.0
    while bus.wait_alive({"recorder/recorder"}, timeout_s=0.5, stop=stop):
        if stop.is_set():
            raise KeyboardInterrupt
        if group.dead() or time.monotonic() > deadline_s:
            log.error("demo: the recorder did not start recording (exit codes %s)", group.dead())
            return False
    return True


def run_demo(config: DemoConfig, *, out: Path | None = None) -> int:
    session = f"demo-{os.getpid()}"
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    common = [*loopback_role_args(session, endpoint), "--log-level", config.log_level]
    collector = TrialCollector(config.user)
    finished = threading.Event()
    lock = threading.Lock()

    def on_event(key: str, payload: bytes) -> None:
        try:
            event = decode(payload, TaskEvent)
        except MessageError:
            return
        with lock:
            row = collector.on_event(event)
        if row is not None:
            log.info(
                "trial %d done: throughput %.2f bit/s, total error %.1f",
                row["trial"],
                row["throughput"],
                row["total_error"],
            )
        if collector.done or len(collector.rows) >= config.trials:
            finished.set()

    def on_status(key: str, payload: bytes) -> None:
        try:
            status = decode(payload, GatewayStatus)
        except MessageError:
            return
        with lock:
            collector.on_status(status)

    hub = BusConfig(session=session, listen=(endpoint,), multicast_scouting=False)
    stop_signal = threading.Event()
    previous = signal.signal(signal.SIGTERM, lambda *_: stop_signal.set())
    try:
        # the recorder is stopped last, once the roles have exited: it records to their very end
        with open_bus(hub) as bus, ProcessGroup(last={"recorder"}) as group:
            bus.subscribe(keys.task_events(session), on_event)
            bus.subscribe(keys.gateway_status(session), on_status)
            if config.record is not None and not _start_recorder(config, group, bus, common, stop_signal):
                return 1
            group.start(
                "follower",
                telescale_command(
                    "follower",
                    "--backend",
                    config.follower,
                    "-o",
                    f"trials={config.trials}",
                    "-o",
                    f"seed={config.seed}",
                    *common,
                ),
            )
            group.start(
                "gateway",
                telescale_command(
                    "gateway",
                    "--delay",
                    str(config.delay_s),
                    "--scale",
                    str(config.scale),
                    "--seed",
                    str(config.seed),
                    *common,
                ),
            )
            group.start(
                "leader",
                telescale_command(
                    "leader",
                    "--device",
                    "sim-operator",
                    "--seed",
                    str(config.seed),
                    "-o",
                    f"dims={plugins.load(plugins.FOLLOWERS, config.follower).task_dims}",
                    *common,
                ),
            )
            deadline = time.monotonic() + config.timeout_s * config.trials + 10.0
            while not finished.wait(0.2):
                if stop_signal.is_set():
                    raise KeyboardInterrupt
                dead = group.dead()
                if dead:
                    log.error("demo: %s exited early (exit codes %s)", ", ".join(dead), dead)
                    return 1
                if time.monotonic() > deadline:
                    log.error(
                        "demo: %d of %d trials done before the timeout", len(collector.rows), config.trials
                    )
                    return 1
    except KeyboardInterrupt:
        log.warning("demo interrupted; stopped every process it started")
        return 130
    finally:
        signal.signal(signal.SIGTERM, previous)
        if collector.rows:
            sys.stdout.write(format_rows(collector.rows))
            sys.stdout.flush()
            if out is not None:
                write_trials(collector.rows, out)
                log.info("wrote %d trials to %s", len(collector.rows), out)
    return 0
