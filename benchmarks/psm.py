"""The ``psm-mujoco`` follower: IK speed and accuracy, and the real-time loop of a real follower process.

    .venv/bin/python benchmarks/psm.py [--duration-s 20] [--ik-cycles 10000] [--cold 2000]
                                       [--camera-hz 30] [--out PATH]

What is measured, and how:

* **IK per cycle** (in this process): ``PsmIk.solve`` warm-started from the last solution along a
  smooth pose trajectory sampled at 1 kHz (``trajectory``: a 2 cm circle in the task box, 1 cm in
  depth, the tool tilting ±0.3 rad), ``--ik-cycles`` solves timed one by one with
  ``perf_counter_ns``; and **cold solves** from the home configuration to ``--cold`` random
  reachable poses. Beside it, the backend's whole cycle in-process (``apply`` + ``step``: IK,
  joint limits, physics, contact, task record) and ``state``.
* **IK accuracy**: the position and rotation error of the cold solves, whose targets are the
  forward kinematics of random joint values within the limits with the shaft end ≥ 45 mm from the
  RCM (so every target is reachable), and of the trajectory's solves.
* **The real process**: ``telescale follower --backend psm-mujoco`` (its normal command line; the
  camera off, then on at ``--camera-hz``), driven by this process publishing ``FollowerCommand``
  at 1 kHz on the loop's ``control`` stream, sleeping to absolute deadlines: the home pose from
  before the follower starts (so its loop has a command every cycle from the first, and it
  re-bases on its home pose with no offset), then, once its state says it follows, the same
  trajectory. The same machine's CLOCK_MONOTONIC stamps both processes (valid for a benchmark
  only). After a 2 s warm-up, the follower's CPU (utime + stime of all its threads, ``/proc/<pid>/stat``) over
  ``--duration-s``. At exit the follower logs its cycle statistics over its whole run: the cycle
  rate, the deadlines it missed, and how late each cycle started after its deadline (the
  "overrun" of the target; 10 µs bins, upper edges) and how long its work took. The tracking error
  is the measured jaw tip against the command its state echoes (so it includes the servo lag).

Targets: IK per cycle p99 ≤ 100 µs; cycle lateness p99 ≤ 0.5 ms at ≥ 990 Hz; follower ≤ 0.5 core;
IK position error p99 ≤ 0.1 mm on reachable targets. Writes a table to stdout and JSON to
``benchmarks/results/psm.json``; exits 1 if any target fails. The benchmark's own publisher runs
on the same 2 cores (about 0.1–0.15 core), as a gateway would.
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import math
import os
import re
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

# run as a script, this folder comes first on sys.path, and its modeling.py would shadow the
# modeling package: put the repository first
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from common import cpu_s, loadavg, write_results

from robots.base import Setpoint
from robots.psm import kinematics
from robots.psm.backend import PsmMujoco, home_joint_positions
from robots.psm.config import PsmMujocoConfig
from robots.psm.ik import PsmIk
from robots.psm.scene import TaskScene
from teleop_core import keys
from teleop_core.bus import BusConfig, open_bus
from teleop_core.clock import Deadlines
from teleop_core.demo import free_tcp_port, loopback_role_args, telescale_command
from teleop_core.messages import FollowerCommand, FollowerState, MessageError, decode
from teleop_core.rotations import matrix_to_quat

log = logging.getLogger("psm")

RESULTS = Path(__file__).resolve().parent / "results" / "psm.json"
RATE_HZ = 1000.0
WARMUP_S = 2.0
SCENE = TaskScene()
TARGETS = {  # name: (limit, unit)
    "ik_cycle_p99": (100.0, "µs"),
    "ik_position_error_p99": (0.1, "mm"),
    "late_p99_camera_off": (0.5, "ms"),
    "late_p99_camera_on": (0.5, "ms"),
    "cpu_camera_off": (0.5, "core"),
    "cpu_camera_on": (0.5, "core"),
}
MIN_RATE_HZ = 990.0
_STATS = re.compile(
    r"(?P<cycles>\d+) cycles in (?P<elapsed>[\d.]+) s \((?P<hz>[\d.]+) Hz\), (?P<missed>\d+) overran; "
    r"cycle late p50 (?P<late_p50>[\d.]+) p99 (?P<late_p99>[\d.]+) max (?P<late_max>[\d.]+) ms, "
    r"work p50 (?P<work_p50>[\d.]+) p99 (?P<work_p99>[\d.]+) max (?P<work_max>[\d.]+) ms"
)


HOME_POSE = kinematics.forward(home_joint_positions(SCENE))


def trajectory(t_s: float) -> np.ndarray:
    """A smooth tool pose (4×4) in the task box from the home pose: a 2 cm circle in 4 s, ±1 cm in
    depth, the tool tilting ±0.3 rad."""
    phase = 2 * math.pi * t_s / 4.0
    circle_m = np.array([0.02 * (math.cos(phase) - 1), 0.02 * math.sin(phase), 0.01 * math.sin(2 * phase)])
    tilt_rad = 0.3 * math.sin(2 * math.pi * t_s / 5.0)
    c, s = math.cos(tilt_rad), math.sin(tilt_rad)
    tilt = np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])  # about the tool's x
    pose = np.eye(4)
    pose[:3, :3] = HOME_POSE[:3, :3] @ tilt
    pose[:3, 3] = HOME_POSE[:3, 3] + circle_m
    return pose


def tip_trajectory(t_s: float) -> tuple[np.ndarray, np.ndarray]:
    """``trajectory`` as the backend is commanded: the jaw tip's position (the IK works on the tool point)."""
    pose = trajectory(t_s)
    return kinematics.jaw_tip(pose), pose[:3, :3]


def _stats(values: np.ndarray, unit: float) -> dict[str, float]:
    """Count, p50, p99 and max of ``values`` times ``unit`` (1e6: s to µs, 1e3: m to mm)."""
    scaled = np.asarray(values) * unit
    return {
        "n": int(scaled.size),
        "p50": float(np.percentile(scaled, 50)),
        "p99": float(np.percentile(scaled, 99)),
        "max": float(scaled.max()),
    }


def measure_ik(cycles: int, cold: int) -> dict:
    ik = PsmIk()
    q = home_joint_positions(SCENE)
    times_s, iterations, position_error_m, rotation_error_rad, failed = [], [], [], [], 0
    for k in range(cycles):
        pose = trajectory(k / RATE_HZ)
        position_m, rotation = pose[:3, 3], pose[:3, :3]
        start = time.perf_counter_ns()
        result = ik.solve(position_m, rotation, q)
        times_s.append((time.perf_counter_ns() - start) * 1e-9)
        iterations.append(result.iterations)
        position_error_m.append(result.position_error_m)
        rotation_error_rad.append(result.rotation_error_rad)
        failed += not result.converged
        q = result.q
    cold_s, cold_position_m, cold_rotation_rad, cold_failed = [], [], [], 0
    home = home_joint_positions(SCENE)
    for target_q in kinematics.random_reachable_configurations(cold, seed=1):
        position_m, rotation = ik.forward(target_q)
        start = time.perf_counter_ns()
        result = ik.solve(position_m, rotation, home)
        cold_s.append((time.perf_counter_ns() - start) * 1e-9)
        cold_position_m.append(result.position_error_m)
        cold_rotation_rad.append(result.rotation_error_rad)
        cold_failed += not result.converged
    return {
        "cycle_us": _stats(np.array(times_s), 1e6),
        "cycle_iterations_mean": float(np.mean(iterations)),
        "cycle_iterations_max": int(np.max(iterations)),
        "cycle_not_converged": failed,
        "cycle_position_error_mm": _stats(np.array(position_error_m), 1e3),
        "cycle_rotation_error_rad_max": float(np.max(rotation_error_rad)),
        "cold_us": _stats(np.array(cold_s), 1e6),
        "cold_not_converged": cold_failed,
        "cold_position_error_mm": _stats(np.array(cold_position_m), 1e3),
        "cold_rotation_error_rad_p99": float(np.percentile(cold_rotation_rad, 99)),
    }


def measure_backend_cycle(cycles: int) -> dict:
    """The backend's cycle in this process, as the runner drives it: apply, then step; state at 100 Hz."""
    backend = PsmMujoco(PsmMujocoConfig(camera_hz=0))
    cycle_s, state_s = [], []
    for k in range(cycles):
        now_s = k / RATE_HZ
        position_m, rotation = tip_trajectory(now_s)
        setpoint = Setpoint(position=tuple(position_m.tolist()), orientation=matrix_to_quat(rotation))
        start = time.perf_counter_ns()
        backend.apply(setpoint, now_s)
        backend.step(1.0 / RATE_HZ, now_s)
        cycle_s.append((time.perf_counter_ns() - start) * 1e-9)
        if k % 10 == 0:
            start = time.perf_counter_ns()
            backend.state()
            state_s.append((time.perf_counter_ns() - start) * 1e-9)
    return {"apply_step_us": _stats(np.array(cycle_s), 1e6), "state_us": _stats(np.array(state_s), 1e6)}


def publish_commands(
    bus, session: str, following: threading.Event, stop: threading.Event, sent: dict[int, tuple]
) -> None:
    """FollowerCommand at 1 kHz, to absolute deadlines, until ``stop``: the home pose until the
    follower is ``following`` (so it re-bases on its home pose with no offset), then ``trajectory``."""
    publisher = bus.publisher(keys.follower_command(session, "follower"), "control")
    deadlines = Deadlines(RATE_HZ, time.monotonic())
    start_s: float | None = None
    seq = 0
    while not stop.is_set():
        deadlines.sleep_until_next(time.monotonic, stop)
        now_s = time.monotonic()
        if start_s is None and following.is_set():
            start_s = now_s
        position_m, rotation = tip_trajectory(0.0 if start_s is None else now_s - start_s)
        seq += 1
        position = tuple(position_m.tolist())
        sent[seq] = position
        publisher.put(
            FollowerCommand(
                sender="bench",
                seq=seq,
                t_s=now_s,
                position=position,
                orientation=matrix_to_quat(rotation),
                engaged=True,
                scale=1.0,
                leader="bench",
                leader_seq=seq,
                leader_t_s=now_s,
                gateway_t_s=now_s,
            )
        )


def run_process(*, camera_hz: float, duration_s: float, work_dir: Path, interrupted: threading.Event) -> dict:
    session = f"bench-psm-{os.getpid()}-{int(camera_hz)}"
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    states: list[bytes] = []
    sent: dict[int, tuple] = {}
    stop, following = threading.Event(), threading.Event()

    def on_state(key: str, payload: bytes) -> None:
        states.append(payload)
        if not following.is_set() and not decode(payload, FollowerState).holding:
            following.set()

    log_path = work_dir / f"follower-camera-{camera_hz:g}.log"
    command = telescale_command(
        "follower",
        "--backend",
        "psm-mujoco",
        "-o",
        f"camera_hz={camera_hz:g}",
        *loopback_role_args(session, endpoint),
    )
    with open_bus(BusConfig(session=session, listen=(endpoint,), multicast_scouting=False)) as bus:
        bus.subscribe(keys.follower_state(session, "follower"), on_state)
        publisher = threading.Thread(
            target=publish_commands, args=(bus, session, following, stop, sent), daemon=True
        )
        publisher.start()
        with log_path.open("wb") as output:
            follower = subprocess.Popen(
                command, stdin=subprocess.DEVNULL, stdout=output, stderr=subprocess.STDOUT
            )
        try:
            if bus.wait_alive({"follower/follower"}, timeout_s=30.0, stop=interrupted):
                raise RuntimeError(f"the follower is not alive after 30 s; see {log_path}")
            _sleep(WARMUP_S, follower, interrupted)
            cpu0, t0 = cpu_s(follower.pid), time.monotonic()
            _sleep(duration_s, follower, interrupted)
            cpu1, t1 = cpu_s(follower.pid), time.monotonic()
        finally:
            follower.send_signal(signal.SIGTERM)
            try:
                follower.wait(timeout=15)
            except subprocess.TimeoutExpired:
                follower.kill()
                follower.wait()
            stop.set()
            publisher.join()
    text = log_path.read_text(errors="replace")
    match = _STATS.search(text)
    if match is None:
        raise RuntimeError(f"no cycle statistics in the follower's log {log_path}:\n{text[-2000:]}")
    loop = {key: float(value) for key, value in match.groupdict().items()}
    decoded = []
    for payload in states:
        with contextlib.suppress(MessageError):
            decoded.append(decode(payload, FollowerState))
    tracking_m = [
        math.dist(s.position, sent[s.command_seq])
        for s in decoded
        if s.command_seq in sent and not s.holding and t0 <= s.t_s < t1
    ]
    flags: dict[str, int] = {}
    for s in decoded:
        for flag in s.flags:
            flags[flag] = flags.get(flag, 0) + 1
    return {
        "camera_hz": camera_hz,
        "window_s": t1 - t0,
        "cpu_cores": (cpu1 - cpu0) / (t1 - t0),
        "loop": loop,
        "commands_sent": len(sent),
        "states": len(decoded),
        "tracking_error_mm": _stats(np.array(tracking_m), 1e3) if tracking_m else None,
        "state_flags": flags,
        "camera_errors": text.count("camera off"),
        "log": str(log_path),
    }


def _sleep(duration_s: float, follower: subprocess.Popen, interrupted: threading.Event) -> None:
    end_s = time.monotonic() + duration_s
    while (remaining_s := end_s - time.monotonic()) > 0:
        if interrupted.is_set():
            raise KeyboardInterrupt
        if follower.poll() is not None:
            raise RuntimeError(f"the follower exited early ({follower.returncode})")
        time.sleep(min(remaining_s, 0.2))


def judge(ik: dict, runs: dict[str, dict]) -> dict[str, dict]:
    values = {
        "ik_cycle_p99": ik["cycle_us"]["p99"],
        "ik_position_error_p99": max(
            ik["cold_position_error_mm"]["p99"], ik["cycle_position_error_mm"]["p99"]
        ),
    }
    for name, run in runs.items():
        values[f"late_p99_{name}"] = run["loop"]["late_p99"]
        values[f"cpu_{name}"] = run["cpu_cores"]
    verdicts = {}
    for name, (limit, unit) in TARGETS.items():
        value = values[name]
        passed = value <= limit
        if name.startswith("late_p99"):
            passed = passed and runs[name.removeprefix("late_p99_")]["loop"]["hz"] >= MIN_RATE_HZ
        verdicts[name] = {"value": value, "limit": limit, "unit": unit, "pass": passed}
    return verdicts


def format_table(ik: dict, cycle: dict, runs: dict[str, dict], verdicts: dict[str, dict]) -> str:
    lines = []

    def row(label: str, value: str) -> None:
        lines.append(f"{label:48s}{value}")

    def pct(stats: dict, unit: str) -> str:
        return f"p50 {stats['p50']:.3g} / p99 {stats['p99']:.3g} / max {stats['max']:.3g} {unit}"

    row("IK per cycle (warm, 1 kHz trajectory)", pct(ik["cycle_us"], "µs"))
    row(
        "  iterations mean / max, not converged",
        f"{ik['cycle_iterations_mean']:.2f} / {ik['cycle_iterations_max']}, {ik['cycle_not_converged']}",
    )
    row("  position error", pct(ik["cycle_position_error_mm"], "mm"))
    row("IK cold solve (home → random reachable)", pct(ik["cold_us"], "µs"))
    row("  position error", pct(ik["cold_position_error_mm"], "mm"))
    row(
        "  rotation error p99, not converged",
        f"{ik['cold_rotation_error_rad_p99']:.2g} rad, {ik['cold_not_converged']}",
    )
    row("backend apply + step (in-process)", pct(cycle["apply_step_us"], "µs"))
    row("backend state (in-process)", pct(cycle["state_us"], "µs"))
    for name, run in runs.items():
        loop = run["loop"]
        lines.append("")
        row(f"follower process, {name} ({run['camera_hz']:g} Hz)", f"{run['window_s']:.1f} s window")
        row(
            "  cycle rate, missed deadlines",
            f"{loop['hz']:.1f} Hz over {loop['elapsed']:.1f} s, {loop['missed']:.0f}",
        )
        row(
            "  cycle late after deadline",
            f"p50 {loop['late_p50']:.2f} / p99 {loop['late_p99']:.2f} / max {loop['late_max']:.2f} ms",
        )
        row(
            "  cycle work",
            f"p50 {loop['work_p50']:.2f} / p99 {loop['work_p99']:.2f} / max {loop['work_max']:.2f} ms",
        )
        row("  CPU", f"{run['cpu_cores']:.3f} core")
        if run["tracking_error_mm"]:
            row("  tracking error (incl. servo lag)", pct(run["tracking_error_mm"], "mm"))
        row("  states, flags seen", f"{run['states']}, {run['state_flags'] or 'none'}")
    lines.append("")
    for name, verdict in verdicts.items():
        row(
            f"{name} ≤ {verdict['limit']:g} {verdict['unit']}",
            f"{verdict['value']:.3g} {'PASS' if verdict['pass'] else 'FAIL'}",
        )
    return "\n".join(lines) + "\n"


def main(*, duration_s: float, ik_cycles: int, cold: int, camera_hz: float, out: Path) -> int:
    interrupted = threading.Event()
    previous = signal.signal(signal.SIGTERM, lambda *_: interrupted.set())
    try:
        log.info("IK: %d warm solves along the trajectory, %d cold", ik_cycles, cold)
        ik = measure_ik(ik_cycles, cold)
        cycle = measure_backend_cycle(ik_cycles)
        runs = {}
        with tempfile.TemporaryDirectory() as tmp:
            for name, hz in (("camera_off", 0.0), ("camera_on", camera_hz)):
                log.info("follower process, %s: %g s", name, duration_s)
                runs[name] = run_process(
                    camera_hz=hz, duration_s=duration_s, work_dir=Path(tmp), interrupted=interrupted
                )
                runs[name].pop("log")
    except KeyboardInterrupt:
        log.warning("interrupted; stopped the follower")
        return 130
    finally:
        signal.signal(signal.SIGTERM, previous)
    verdicts = judge(ik, runs)
    sys.stdout.write(format_table(ik, cycle, runs, verdicts))
    passed = all(v["pass"] for v in verdicts.values())
    print("ALL TARGETS PASS" if passed else "SOME TARGETS FAIL")
    write_results(
        out,
        {
            "loadavg": loadavg(),
            "config": {
                "duration_s": duration_s,
                "ik_cycles": ik_cycles,
                "cold": cold,
                "camera_hz": camera_hz,
            },
            "ik": ik,
            "backend_cycle": cycle,
            "runs": runs,
            "targets": verdicts,
            "pass": passed,
        },
    )
    return 0 if passed else 1


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--duration-s", type=float, default=20.0, help="measurement window per run (default 20)"
    )
    parser.add_argument(
        "--ik-cycles", type=int, default=10_000, help="warm IK solves along the trajectory (default 10000)"
    )
    parser.add_argument(
        "--cold", type=int, default=2000, help="cold IK solves to random reachable poses (default 2000)"
    )
    parser.add_argument(
        "--camera-hz", type=float, default=30.0, help="camera rate of the second run (default 30)"
    )
    parser.add_argument("--out", type=Path, default=RESULTS, help=f"JSON output (default {RESULTS})")
    args = parser.parse_args()
    if not (args.duration_s > 0 and args.ik_cycles >= 100 and args.cold >= 100 and 0 < args.camera_hz <= 60):
        parser.error("need --duration-s > 0, --ik-cycles ≥ 100, --cold ≥ 100 and --camera-hz in (0, 60]")
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    sys.exit(
        main(
            duration_s=args.duration_s,
            ik_cycles=args.ik_cycles,
            cold=args.cold,
            camera_hz=args.camera_hz,
            out=args.out,
        )
    )
