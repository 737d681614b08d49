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
from collections.abc import Collection, Mapping, Sequence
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
    trace: Path | None = None  # a round-trip delay trace (time_s,delay_s) instead of delay_s
    model: Path | None = None  # a model file: the gateway runs --policy model instead of the fixed scale
    model_args: tuple[str, ...] = ()  # the gateway's --model-* options, passed on as given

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


def option_args(options: Sequence[str]) -> list[str]:
    """``-o KEY=VALUE`` for each of ``options`` (a device's or backend's config fields)."""
    return [arg for option in options for arg in ("-o", option)]


def sim_operator_args(seed: int, task_dims: int, options: Sequence[str] = ()) -> list[str]:
    """``telescale leader`` arguments of the simulated operator ``seed`` for a task of ``task_dims``."""
    return [
        "leader",
        "--device",
        "sim-operator",
        "--seed",
        str(seed),
        "-o",
        f"dims={task_dims}",
        *option_args(options),
    ]


def follower_command(backend: str, options: Sequence[str], common: Sequence[str]) -> list[str]:
    """``telescale follower`` of ``backend`` with its config ``options`` (``KEY=VALUE``)."""
    return telescale_command("follower", "--backend", backend, *option_args(options), *common)


def gateway_command(
    common: Sequence[str],
    *,
    delay_s: float,
    scale: float,
    trace: Path | None = None,
    model: Path | None = None,
    model_args: Sequence[str] = (),
    seed: int | None = None,
) -> list[str]:
    """``telescale gateway``: a fixed round-trip delay (or ``trace``) and a fixed scale (or ``model``)."""
    delay = ["--delay", str(delay_s)] if trace is None else ["--trace", str(trace)]
    policy = (
        ["--scale", str(scale)]
        if model is None
        else ["--policy", "model", "--model", str(model), *model_args]
    )
    seeded = [] if seed is None else ["--seed", str(seed)]
    return telescale_command("gateway", *delay, *policy, *seeded, *common)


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


def start_recorder(
    group: ProcessGroup,
    bus: Bus,
    out: Path,
    meta: Mapping[str, object],
    common: list[str],
    stop: threading.Event,
    *,
    recorder_id: str = "recorder",
) -> bool:
    """Start `telescale record` (as ``recorder`` in ``group``) and wait until it records.

    Its liveliness token follows its subscription, so once the token is there nothing sent after is
    missed. Raises ``KeyboardInterrupt`` when ``stop`` is set; False if it exits or takes over 30 s.
    A recorder started after another one has stopped takes another ``recorder_id``: the stopped
    one's token may still be on the bus for a moment.
    """
    meta_args = [arg for key, value in meta.items() for arg in ("--meta", f"{key}={value}")]
    command = telescale_command("record", "--out", str(out), "--id", recorder_id, *meta_args, *common)
    group.start("recorder", command)
    deadline_s = time.monotonic() + 30.0
    while bus.wait_alive({f"recorder/{recorder_id}"}, timeout_s=0.5, stop=stop):
        if stop.is_set():
            raise KeyboardInterrupt
        if group.dead() or time.monotonic() > deadline_s:
            log.error("the recorder did not start recording (exit codes %s)", group.dead())
            return False
    return True


def _start_recorder(
    config: DemoConfig, group: ProcessGroup, bus: Bus, common: list[str], stop: threading.Event
) -> bool:
    assert config.record is not None
    meta = {
        "user": config.user,
        "trials": config.trials,
        "delay_s": config.delay_s if config.trace is None else f"trace {config.trace}",
        "scale": config.scale if config.model is None else f"model {config.model}",
        "seed": config.seed,
        "follower": config.follower,
    }
    return start_recorder(group, bus, config.record, meta, common, stop)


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
                follower_command(config.follower, [f"trials={config.trials}", f"seed={config.seed}"], common),
            )
            group.start(
                "gateway",
                gateway_command(
                    common,
                    delay_s=config.delay_s,
                    scale=config.scale,
                    trace=config.trace,
                    model=config.model,
                    model_args=config.model_args,
                    seed=config.seed,
                ),
            )
            group.start(
                "leader",
                telescale_command(
                    *sim_operator_args(
                        config.seed, plugins.load(plugins.FOLLOWERS, config.follower).task_dims
                    ),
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
