"""Loop latency of the real processes: leader → gateway → follower over loopback Zenoh.

    .venv/bin/python benchmarks/loop_latency.py [--duration-s 30] [--rate-hz 1000] [--delays 0,0.25]
                                                [--state-rate-hz 100] [--out PATH]

For each emulated round-trip delay D (``--delays``, seconds), the benchmark opens the loopback hub
endpoint (its own Zenoh session, as ``telescale demo`` does) and starts three separate ``telescale``
processes with their normal command lines: ``leader --device scripted`` playing a generated circular
trajectory at ``--rate-hz`` (loop=true), ``gateway --delay D`` (so D/2 forward, D/2 back) and
``follower --backend cursor2d``. Nothing in the roles is changed or instrumented. It waits for the
three liveliness tokens and the first applied command, warms up for 2 s, then measures a window of
``--duration-s``; every process it started is stopped at the end, on error and on Ctrl-C/SIGTERM.

What is measured, and how (all processes run on this machine, so CLOCK_MONOTONIC is one clock;
comparing stamps across processes is valid here, for a benchmark only, never in the roles):

* The window is the set of leader samples whose leader stamp ``leader_t_s`` lies in [t0, t1).
* **Overhead beyond the configured delay** (one way, leader → follower): for each applied command
  echoed in a follower state, ``applied_t_s − leader_t_s − D/2`` (follower clock at application
  minus leader clock at sampling). The follower runs with its defaults: it applies every command
  the moment it arrives and publishes its state at 100 Hz, echoing the last command applied, so
  about one command in ten is observed (``coverage``); the observed ones are a sample taken at
  the state ticks, which are not synchronised with the leader. ``--state-rate-hz 1000`` observes
  (nearly) all of them, at the CPU cost of a 1 kHz return stream.
* **Applied-delay error**: for every command (the benchmark subscribes to the command key),
  ``(t_s − gateway_t_s) − D/2``, i.e. gateway clock at release minus gateway clock at arrival,
  minus the configured forward delay. Positive = released late.
* **Hops** (diagnosis): leader → gateway arrival (``gateway_t_s − leader_t_s``), hold
  (``t_s − gateway_t_s``) and release → applied (``applied_t_s − t_s``), joined by leader seq.
* **Samples lost** (exact, from sequence numbers): the leader numbers its samples 1, 2, …, so the
  samples sent in the window are the leader-seq span of the window. ``leader→gateway`` = leader
  seqs that never became a command (a command-seq gap instead means the benchmark's own subscriber
  missed it, reported as ``bench_missed``); ``gateway→follower`` = command-seq span minus the
  follower's ``commands_applied`` delta over the same commands (lost on the wire or superseded in
  the follower's inbox before it woke). ``gateway dropped`` is the delta of the status counter
  ``dropped_forward`` (emulated loss; 0 here). The leader's achieved rate is reported too, since a
  leader overrun skips a deadline without a seq number.
* **CPU per process**: utime + stime from ``/proc/<pid>/stat`` (all threads) over the window,
  divided by its length, in cores. The benchmark's own process is reported but not counted.

Side effects to keep in mind: the benchmark's subscriptions add one fan-out per command on the
gateway and one per state on the follower (a few % of a core), and the benchmark itself runs on
the same 2 cores. Writes a table to stdout and JSON to ``benchmarks/results/loop_latency.json``;
exits 1 if any target fails. Targets: overhead p50 ≤ 0.3 ms and p99 ≤ 1 ms, applied-delay error
p99 ≤ 0.5 ms, nothing lost, leader + gateway + follower ≤ 0.5 core.
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import math
import os
import signal
import sys
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

# run as a script, this folder comes first on sys.path, and its modeling.py would shadow the
# modeling package: put the repository first
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from common import cpu_s, delays_argument, loadavg, write_results

from teleop_core import keys
from teleop_core.bus import BusConfig, open_bus
from teleop_core.demo import ProcessGroup, free_tcp_port, loopback_role_args, telescale_command
from teleop_core.messages import FollowerCommand, FollowerState, GatewayStatus, MessageError, decode

log = logging.getLogger("loop_latency")

RESULTS = Path(__file__).resolve().parent / "results" / "loop_latency.json"
ROLES = ("leader", "gateway", "follower")
WARMUP_S = 2.0
TARGETS = {  # name: (limit, unit)
    "overhead_p50": (0.3, "ms"),
    "overhead_p99": (1.0, "ms"),
    "delay_error_p99": (0.5, "ms"),
    "lost": (0, "samples"),
    "cpu_total": (0.5, "core"),
}


@dataclass(frozen=True)
class RunConfig:
    rtt_delay_s: float
    duration_s: float
    rate_hz: float
    state_rate_hz: float


@dataclass(frozen=True)
class ExtraProcess:
    """A ``telescale`` process run beside the loop (e.g. the live viewer), with the roles' bus flags.

    Started before the roles; the window starts once its liveliness token ``alive`` is up too. Its
    CPU is reported under ``name`` and not counted in the loop's total.
    """

    name: str
    args: tuple[str, ...]
    alive: str  # <role>/<id>


def write_trajectory(path: Path) -> Path:
    """A circle of radius 100 px around the cursor2d canvas centre, one lap per 2 s, 10 ms rows."""
    t = np.arange(0.0, 2.0 + 1e-9, 0.01)
    x = 1280.0 + 100.0 * np.cos(np.pi * t)
    y = 540.0 + 100.0 * np.sin(np.pi * t)
    rows = "\n".join(f"{a:.3f},{b:.4f},{c:.4f}" for a, b, c in zip(t, x, y, strict=True))
    path.write_text("t_s,x,y\n" + rows + "\n")
    return path


def _ms(values: np.ndarray) -> dict[str, float | int | None]:
    if values.size == 0:
        return {"n": 0, "p50": None, "p99": None, "max": None}
    ms = values * 1e3
    return {
        "n": int(values.size),
        "p50": float(np.percentile(ms, 50)),
        "p99": float(np.percentile(ms, 99)),
        "max": float(ms.max()),
    }


def run_one(
    config: RunConfig, trajectory: Path, interrupted: threading.Event, extra: tuple[ExtraProcess, ...] = ()
) -> dict:
    forward_s = config.rtt_delay_s / 2
    session = f"bench-{os.getpid()}-{int(config.rtt_delay_s * 1e3)}"
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    common = [*loopback_role_args(session, endpoint), "--log-level", "WARNING"]
    received: dict[str, list[bytes]] = {"command": [], "state": [], "status": []}

    def collect(kind: str):
        bucket = received[kind]
        return lambda key, payload: bucket.append(payload)  # tiny: decoding happens after the run

    hub = BusConfig(session=session, listen=(endpoint,), multicast_scouting=False)
    with open_bus(hub) as bus, ProcessGroup() as group:
        bus.subscribe(keys.follower_command(session, "follower"), collect("command"))
        bus.subscribe(keys.follower_state(session, "follower"), collect("state"))
        bus.subscribe(keys.gateway_status(session), collect("status"))
        for process in extra:
            group.start(process.name, telescale_command(*process.args, *common))
        group.start(
            "follower",
            telescale_command(
                "follower", "--backend", "cursor2d", "--state-rate-hz", f"{config.state_rate_hz:g}", *common
            ),
        )
        group.start("gateway", telescale_command("gateway", "--delay", f"{config.rtt_delay_s:g}", *common))
        group.start(
            "leader",
            telescale_command(
                "leader",
                "--device",
                "scripted",
                "-o",
                f"path={trajectory}",
                "-o",
                f"rate_hz={config.rate_hz:g}",
                "-o",
                "loop=true",
                *common,
            ),
        )
        pids = {name: group.processes[name].pid for name in (*ROLES, *(p.name for p in extra))}

        def check(deadline_s: float | None = None, what: str = "") -> None:
            if interrupted.is_set():
                raise KeyboardInterrupt
            dead = group.dead()
            if dead:
                raise RuntimeError(f"{', '.join(dead)} exited early (exit codes {dead})")
            if deadline_s is not None and time.monotonic() > deadline_s:
                raise RuntimeError(f"timed out waiting for {what}")

        wanted = {f"{r}/{r}" for r in ROLES} | {p.alive for p in extra}
        missing = bus.wait_alive(wanted, timeout_s=30.0, stop=interrupted)
        check()
        if missing:
            raise RuntimeError(f"not alive after 30 s: {sorted(missing)}")
        deadline_s = time.monotonic() + 10.0 + config.rtt_delay_s
        while not any(
            b'"leader_seq":' in p and b'"leader_seq":null' not in p for p in received["state"][-5:]
        ):
            check(deadline_s, "the first applied command")
            time.sleep(0.05)
        time.sleep(WARMUP_S)
        check()

        load_before = loadavg()
        cpu0 = {name: cpu_s(pid) for name, pid in pids.items()}
        bench0 = cpu_s(os.getpid())
        t0 = time.monotonic()
        end_s = t0 + config.duration_s
        while time.monotonic() < end_s:
            check()
            time.sleep(min(0.2, max(end_s - time.monotonic(), 0.0)))
        cpu1 = {name: cpu_s(pid) for name, pid in pids.items()}
        bench1 = cpu_s(os.getpid())
        t1 = time.monotonic()
        time.sleep(forward_s + 0.3)  # let the window's last samples through the delay line
        check()
        load_after = loadavg()
    # the processes are stopped here; decode and analyse
    window_s = t1 - t0
    cpu = {name: (cpu1[name] - cpu0[name]) / window_s for name in pids}
    cpu["total"] = sum(cpu[name] for name in ROLES)
    cpu["benchmark"] = (bench1 - bench0) / window_s
    return {
        "rtt_delay_s": config.rtt_delay_s,
        "forward_delay_s": forward_s,
        "window_s": window_s,
        "load_before": load_before,
        "load_after": load_after,
        "cpu_cores": cpu,
        **analyse(received, t0=t0, t1=t1, forward_s=forward_s),
    }


def _decode_all(payloads: list[bytes], message_type: type) -> list:
    out = []
    for payload in payloads:
        with contextlib.suppress(MessageError):  # nothing here sends malformed messages
            out.append(decode(payload, message_type))
    return out


def analyse(received: dict[str, list[bytes]], *, t0: float, t1: float, forward_s: float) -> dict:
    commands = [c for c in _decode_all(received["command"], FollowerCommand) if t0 <= c.leader_t_s < t1]
    states = _decode_all(received["state"], FollowerState)
    statuses = _decode_all(received["status"], GatewayStatus)
    if len(commands) < 2:
        raise RuntimeError(f"only {len(commands)} commands seen in the window: is the loop running?")
    by_leader_seq = {c.leader_seq: c for c in commands}
    leader_seqs = np.array(sorted(by_leader_seq))
    command_seqs = np.array(sorted(c.seq for c in commands))
    sent = int(leader_seqs[-1] - leader_seqs[0] + 1)
    command_span = int(command_seqs[-1] - command_seqs[0] + 1)
    bench_missed = command_span - len(command_seqs)
    leader_to_gateway = sent - command_span
    first_t = min(c.leader_t_s for c in commands)
    last_t = max(c.leader_t_s for c in commands)

    # the first state echoing each applied command of the window (later ones repeat it)
    applied: dict[int, FollowerState] = {}
    for state in states:
        if state.leader_seq in by_leader_seq and state.leader_seq not in applied:
            applied[state.leader_seq] = state
    seqs = sorted(applied)
    overhead = np.array([applied[s].applied_t_s - applied[s].leader_t_s - forward_s for s in seqs])
    to_follower = np.array([applied[s].applied_t_s - by_leader_seq[s].t_s for s in seqs])
    if len(seqs) >= 2:
        first, last = applied[seqs[0]], applied[seqs[-1]]
        applied_delta = last.commands_applied - first.commands_applied
        command_delta = by_leader_seq[seqs[-1]].seq - by_leader_seq[seqs[0]].seq
        gateway_to_follower = command_delta - applied_delta
        # the window's edges, outside the observed first..last applied commands, count as delivered
        coverage = (len(seqs) - 1) / applied_delta if applied_delta else math.nan
    else:
        gateway_to_follower, coverage = command_span, 0.0
    window_statuses = [s for s in statuses if t0 <= s.t_s < t1 + forward_s]
    dropped = (
        window_statuses[-1].dropped_forward - window_statuses[0].dropped_forward if window_statuses else 0
    )
    hold = np.array([c.t_s - c.gateway_t_s for c in commands])
    return {
        "leader_rate_hz": (sent - 1) / (last_t - first_t),
        "overhead_ms": _ms(overhead),
        "coverage": coverage,
        "delay_error_ms": _ms(hold - forward_s),
        "hops_ms": {
            "leader_to_gateway": _ms(np.array([c.gateway_t_s - c.leader_t_s for c in commands])),
            "gateway_hold": _ms(hold),
            "release_to_applied": _ms(to_follower),
        },
        "samples": {
            "sent": sent,
            "commands_seen": len(commands),
            "echoes_seen": len(seqs),
            "lost": {
                "total": leader_to_gateway + gateway_to_follower + dropped,
                "leader_to_gateway": leader_to_gateway,
                "gateway_dropped": dropped,
                "gateway_to_follower": gateway_to_follower,
            },
            "bench_missed_commands": bench_missed,
        },
    }


def judge(run: dict) -> dict[str, dict]:
    values = {
        "overhead_p50": run["overhead_ms"]["p50"],
        "overhead_p99": run["overhead_ms"]["p99"],
        "delay_error_p99": run["delay_error_ms"]["p99"],
        "lost": run["samples"]["lost"]["total"],
        "cpu_total": run["cpu_cores"]["total"],
    }
    return {
        name: {"value": value, "limit": limit, "unit": unit, "pass": value is not None and value <= limit}
        for name, (limit, unit) in TARGETS.items()
        for value in (values[name],)
    }


def _fmt(value: float | None, spec: str = "7.3f") -> str:
    return " " * (len(format(0.0, spec))) if value is None else format(value, spec)


def format_table(runs: list[dict]) -> str:
    lines = []
    head = f"{'':34s}" + "".join(
        f"{'D = ' + format(r['rtt_delay_s'] * 1e3, 'g') + ' ms RTT':>22s}" for r in runs
    )
    lines.append(head)

    def row(label: str, cells: list[str]) -> None:
        lines.append(f"{label:34s}" + "".join(f"{c:>22s}" for c in cells))

    for key, label in (
        ("overhead_ms", "overhead beyond D/2, ms"),
        ("delay_error_ms", "applied-delay error, ms"),
    ):
        for stat in ("p50", "p99", "max"):
            row(f"{label} {stat}", [_fmt(r[key][stat]) for r in runs])
    row("echo coverage", [f"{r['coverage']:.1%}" for r in runs])
    for hop in ("leader_to_gateway", "gateway_hold", "release_to_applied"):
        row(
            f"hop {hop} p50/p99, ms",
            [
                f"{_fmt(r['hops_ms'][hop]['p50'], '.3f')}/{_fmt(r['hops_ms'][hop]['p99'], '.3f')}"
                for r in runs
            ],
        )
    row("samples sent", [str(r["samples"]["sent"]) for r in runs])
    row("leader rate, Hz", [f"{r['leader_rate_hz']:.1f}" for r in runs])
    for what in ("total", "leader_to_gateway", "gateway_dropped", "gateway_to_follower"):
        row(f"lost {what}", [str(r["samples"]["lost"][what]) for r in runs])
    for name in (*ROLES, "total", "benchmark"):
        row(f"cpu {name}, cores", [f"{r['cpu_cores'][name]:.3f}" for r in runs])
    row("loadavg before/after", [f"{r['load_before'][0]:.2f}/{r['load_after'][0]:.2f}" for r in runs])
    lines.append("")
    lines.append(f"{'target':34s}" + "".join(f"{'':>22s}" for _ in runs))
    for name, (limit, unit) in TARGETS.items():
        cells = []
        for r in runs:
            verdict = r["targets"][name]
            value = verdict["value"]
            shown = "n/a" if value is None else (f"{value:.3f}" if isinstance(value, float) else str(value))
            cells.append(f"{shown} {'PASS' if verdict['pass'] else 'FAIL'}")
        row(f"{name} ≤ {limit:g} {unit}", cells)
    return "\n".join(lines) + "\n"


def main(*, duration_s: float, rate_hz: float, delays_s: list[float], state_rate_hz: float, out: Path) -> int:
    interrupted = threading.Event()
    previous = signal.signal(signal.SIGTERM, lambda *_: interrupted.set())
    runs = []
    try:
        with tempfile.TemporaryDirectory() as tmp:
            trajectory = write_trajectory(Path(tmp) / "circle.csv")
            for delay_s in delays_s:
                log.info("D = %g s round trip: %g s at %g Hz", delay_s, duration_s, rate_hz)
                config = RunConfig(delay_s, duration_s, rate_hz, state_rate_hz)
                run = run_one(config, trajectory, interrupted)
                run["targets"] = judge(run)
                runs.append(run)
    except KeyboardInterrupt:
        log.warning("interrupted; stopped every process the benchmark started")
        return 130
    finally:
        signal.signal(signal.SIGTERM, previous)
    sys.stdout.write(format_table(runs))
    passed = all(v["pass"] for r in runs for v in r["targets"].values())
    print("ALL TARGETS PASS" if passed else "SOME TARGETS FAIL")
    write_results(
        out,
        {
            "config": {
                "duration_s": duration_s,
                "rate_hz": rate_hz,
                "state_rate_hz": state_rate_hz,
                "warmup_s": WARMUP_S,
                "delays_s": delays_s,
            },
            "runs": runs,
            "pass": passed,
        },
    )
    return 0 if passed else 1


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--duration-s", type=float, default=30.0, help="measurement window per delay (default 30)"
    )
    parser.add_argument("--rate-hz", type=float, default=1000.0, help="leader sample rate (default 1000)")
    parser.add_argument(
        "--delays",
        type=delays_argument,
        default=[0.0, 0.25],
        help="round-trip delays, s, comma-separated (default 0,0.25)",
    )
    parser.add_argument(
        "--state-rate-hz",
        type=float,
        default=100.0,
        help="follower state rate (default 100, the follower's own)",
    )
    parser.add_argument("--out", type=Path, default=RESULTS, help=f"JSON output (default {RESULTS})")
    args = parser.parse_args()
    if not args.duration_s > 0 or not 1 <= args.rate_hz <= 5000:
        parser.error("need --duration-s > 0 and --rate-hz in [1, 5000]")
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    sys.exit(
        main(
            duration_s=args.duration_s,
            rate_hz=args.rate_hz,
            delays_s=args.delays,
            state_rate_hz=args.state_rate_hz,
            out=args.out,
        )
    )
