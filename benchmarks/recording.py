"""The recorder's cost and throughput: three 1 kHz streams through ``telescale record``, then a flood.

    .venv/bin/python benchmarks/recording.py [--duration-s 60] [--flood 200000] [--out PATH]

Both runs start a real ``telescale record`` process (its normal command line, nothing changed or
instrumented) connected to the benchmark's own Zenoh session on loopback, wait for its liveliness
token (declared once it is subscribed), publish, then stop it with SIGTERM and read the file back.

* **Streams**: the benchmark publishes a leader sample, a follower command and a follower state
  (real messages of the sizes the loop sends) on their three keys at ``--rate-hz`` (1 kHz), one
  tick sleeping to absolute deadlines, for ``--duration-s``; all three with the ``control``
  delivery (BLOCK), so a message missing from the file was lost by the recorder, not dropped by
  the sender. **Lost** = messages sent minus distinct (key, seq) found in the recording (duplicates
  and per-key reordering are counted too). **Recorder CPU** = utime + stime from
  ``/proc/<pid>/stat`` (all threads) over the publishing window after a 1 s warm-up, in cores.
* **Flood**: ``--flood`` pre-encoded leader samples as fast as the sender can put them, with BLOCK
  delivery and batching (the ``event`` stream), so a recorder that cannot keep up slows the sender
  down instead of losing messages. **Throughput** = messages recorded over the span of their
  receive times (the recorder's log times); it also reports the sender's rate and the recorder's
  CPU per message.

Writes a table to stdout and JSON to ``benchmarks/results/recording.json``; exits 1 if a target
fails. Targets: nothing lost in either run, recorder ≤ 0.2 core for the three 1 kHz streams.
"""

from __future__ import annotations

import argparse
import itertools
import json
import logging
import os
import signal
import sys
import tempfile
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

# run as a script, this folder comes first on sys.path, and its modeling.py would shadow the
# modeling package: put the repository first
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from common import cpu_s, loadavg, write_results

from bridges.recording import read_messages
from teleop_core import keys
from teleop_core.bus import Bus, BusConfig, open_bus
from teleop_core.clock import Deadlines
from teleop_core.demo import ProcessGroup, free_tcp_port, loopback_role_args, telescale_command
from teleop_core.messages import FollowerCommand, FollowerState, LeaderSample, Message, TaskView, encode

log = logging.getLogger("recording")

RESULTS = Path(__file__).resolve().parent / "results" / "recording.json"
WARMUP_S = 1.0
IDLE_S, IDLE_CORES = 0.2, 0.1  # idle: under 0.1 core over 0.2 s (its wake-ups alone cost ~0.01)
SETTLE_S = 1.0  # after the last message, before the SIGTERM: let everything in flight arrive
TARGETS = {  # name: (limit, unit)
    "streams_lost": (0, "messages"),
    "streams_recorder_cpu": (0.2, "core"),
    "flood_lost": (0, "messages"),
}


def stream_messages(session: str, seq: int, now_s: float) -> list[tuple[str, Message]]:
    """One tick of the three streams, as the loop sends them."""
    position = (1280.0 + seq % 100, 540.0, 0.0)
    view = TaskView(
        trial=0, target_index=3, target=(1300.0, 600.0, 0.0), next_target=(1200.0, 500.0, 0.0),
        target_radius=20.0, clicks=3,
    )  # fmt: skip
    return [
        (keys.leader_sample(session, "leader"), LeaderSample(sender="leader", seq=seq, t_s=now_s, position=position)),
        (keys.follower_command(session, "follower"),
         FollowerCommand(sender="gateway", seq=seq, t_s=now_s, position=position, engaged=True, scale=0.4,
                         leader="leader", leader_seq=seq, leader_t_s=now_s, gateway_t_s=now_s)),
        (keys.follower_state(session, "follower"),
         FollowerState(sender="follower", seq=seq, t_s=now_s, position=position, holding=False, engaged=True,
                       scale=0.4, commands_applied=seq, rejected=0, command_seq=seq, leader_seq=seq,
                       leader_t_s=now_s, gateway_t_s=now_s, applied_t_s=now_s, task=view)),
    ]  # fmt: skip


class RecorderRun:
    """A ``telescale record`` process on the benchmark's loopback session."""

    def __init__(self, bus: Bus, group: ProcessGroup, out: Path, interrupted: threading.Event) -> None:
        self.bus, self.out, self.interrupted = bus, out, interrupted
        self.group = group
        self.process = group.processes["recorder"]

    def check(self) -> None:
        if self.interrupted.is_set():
            raise KeyboardInterrupt
        if self.group.dead():
            raise RuntimeError(f"the recorder exited early (exit codes {self.group.dead()})")

    def wait_idle(self, timeout_s: float = 120.0) -> float:
        """When (monotonic s) the recorder had written all it got: its CPU time stood still for IDLE_S."""
        deadline_s = time.monotonic() + timeout_s
        last_cpu_s, last_s = cpu_s(self.process.pid), time.monotonic()
        while time.monotonic() < deadline_s:
            time.sleep(IDLE_S)
            self.check()
            now_cpu_s, now_s = cpu_s(self.process.pid), time.monotonic()
            if now_cpu_s - last_cpu_s <= IDLE_CORES * (now_s - last_s):
                return last_s
            last_cpu_s, last_s = now_cpu_s, now_s
        raise RuntimeError(f"the recorder was still busy after {timeout_s:g} s")

    def stop(self) -> None:
        """SIGTERM once everything in flight has arrived, and wait for the file to be complete."""
        time.sleep(SETTLE_S)
        self.check()
        self.process.send_signal(signal.SIGTERM)
        if self.process.wait(60) != 0:
            raise RuntimeError(f"the recorder exited with {self.process.returncode}")


@contextmanager
def recorder(session: str, out: Path, interrupted: threading.Event) -> Iterator[RecorderRun]:
    """Start the recorder and wait until it records; every process is stopped on the way out."""
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    hub = BusConfig(session=session, listen=(endpoint,), multicast_scouting=False)
    with open_bus(hub) as bus, ProcessGroup() as group:
        args = loopback_role_args(session, endpoint)
        group.start(
            "recorder", telescale_command("record", "--out", str(out), "--log-level", "WARNING", *args)
        )
        if bus.wait_alive({"recorder/recorder"}, timeout_s=30.0, stop=interrupted):
            raise RuntimeError(f"the recorder did not start recording (exit codes {group.dead()})")
        yield RecorderRun(bus, group, out, interrupted)


def recorded_seqs(path: Path) -> tuple[dict[str, list[int]], list[int], int]:
    """Per topic, the seqs in log-time order; all log times; the payload bytes."""
    seqs: dict[str, list[int]] = {}
    log_times_ns, payload_bytes = [], 0
    for message in read_messages(path):
        seqs.setdefault(message.topic, []).append(json.loads(message.payload)["seq"])
        log_times_ns.append(message.log_time_ns)
        payload_bytes += len(message.payload)
    return seqs, log_times_ns, payload_bytes


def losses(sent: dict[str, int], seqs: dict[str, list[int]]) -> dict[str, int]:
    """Lost, duplicated and reordered messages over all topics (each topic sent seq 1..n)."""
    lost = sum(n - len(set(seqs.get(topic, [])) & set(range(1, n + 1))) for topic, n in sent.items())
    duplicated = sum(len(s) - len(set(s)) for s in seqs.values())
    reordered = sum(sum(b < a for a, b in itertools.pairwise(s)) for s in seqs.values())
    return {"lost": lost, "duplicated": duplicated, "reordered": reordered}


def run_streams(duration_s: float, rate_hz: float, folder: Path, interrupted: threading.Event) -> dict:
    session = f"bench-rec-{os.getpid()}"
    out = folder / "streams.mcap"
    # encoded beforehand, so that the sender's own work does not compete with the recorder's
    ticks = [
        [encode(message) for _, message in stream_messages(session, seq, seq / rate_hz)]
        for seq in range(1, int(rate_hz * (WARMUP_S + duration_s)) + 1)
    ]
    topics = [topic for topic, _ in stream_messages(session, 1, 0.0)]
    with recorder(session, out, interrupted) as run:
        publishers = [run.bus.publisher(topic, "control") for topic in topics]
        start_s = time.monotonic()
        deadlines = Deadlines(rate_hz, start_s)
        window: dict[str, float] = {}
        for seq, payloads in enumerate(ticks, 1):
            if seq == int(rate_hz * WARMUP_S):
                window.update(t0=time.monotonic(), cpu0=cpu_s(run.process.pid), bench0=cpu_s(os.getpid()))
            for publisher, payload in zip(publishers, payloads, strict=True):
                publisher.put_bytes(payload)
            if seq % 1000 == 0:
                run.check()
            deadlines.sleep_until_next()
        end_s = time.monotonic()
        window_s = end_s - window["t0"]
        cpu = (cpu_s(run.process.pid) - window["cpu0"]) / window_s
        bench_cpu = (cpu_s(os.getpid()) - window["bench0"]) / window_s
        load = loadavg()
        run.stop()
    seqs, _, payload_bytes = recorded_seqs(out)
    return {
        "duration_s": duration_s,
        "rate_hz": rate_hz,
        "achieved_rate_hz": len(ticks) / (end_s - start_s),
        "sender_overruns": deadlines.overruns,
        "sent": len(ticks) * len(topics),
        "recorded": sum(len(s) for s in seqs.values()),
        **losses(dict.fromkeys(topics, len(ticks)), seqs),
        "recorder_cpu_cores": cpu,
        "benchmark_cpu_cores": bench_cpu,
        "file_bytes": out.stat().st_size,
        "payload_bytes": payload_bytes,
        "loadavg": load,
    }


def run_flood(count: int, folder: Path, interrupted: threading.Event) -> dict:
    session = f"bench-flood-{os.getpid()}"
    out = folder / "flood.mcap"
    topic = keys.leader_sample(session, "leader")
    payloads = [
        encode(
            LeaderSample(sender="leader", seq=seq, t_s=seq * 1e-3, position=(1280.0 + seq % 100, 540.0, 0.0))
        )
        for seq in range(1, count + 1)
    ]
    with recorder(session, out, interrupted) as run:
        publisher = run.bus.publisher(topic, "event")
        cpu0 = cpu_s(run.process.pid)
        t0 = time.monotonic()
        for payload in payloads:
            publisher.put_bytes(payload)
        send_s = time.monotonic() - t0
        written_s = run.wait_idle() - t0
        recorder_cpu_s = cpu_s(run.process.pid) - cpu0
        run.stop()
    seqs, log_times_ns, _ = recorded_seqs(out)
    arrival_s = (max(log_times_ns) - min(log_times_ns)) / 1e9
    return {
        "count": count,
        "recorded": len(log_times_ns),
        **losses({topic: count}, seqs),
        "recorder_msgs_per_s": count / written_s,
        "arrival_msgs_per_s": len(log_times_ns) / arrival_s if arrival_s else None,
        "sender_msgs_per_s": count / send_s,
        "recorder_cpu_us_per_msg": recorder_cpu_s / count * 1e6,
    }


def judge(streams: dict, flood: dict) -> dict[str, dict]:
    values = {
        "streams_lost": streams["lost"],
        "streams_recorder_cpu": streams["recorder_cpu_cores"],
        "flood_lost": flood["lost"],
    }
    return {
        name: {"value": values[name], "limit": limit, "unit": unit, "pass": values[name] <= limit}
        for name, (limit, unit) in TARGETS.items()
    }


def format_table(streams: dict, flood: dict, targets: dict[str, dict]) -> str:
    rows = [
        (f"three {streams['rate_hz']:g} Hz streams, {streams['duration_s']:g} s", ""),
        ("  achieved rate per stream, Hz", f"{streams['achieved_rate_hz']:.1f}"),
        ("  sent / recorded", f"{streams['sent']} / {streams['recorded']}"),
        (
            "  lost / duplicated / reordered",
            f"{streams['lost']} / {streams['duplicated']} / {streams['reordered']}",
        ),
        ("  recorder CPU, cores", f"{streams['recorder_cpu_cores']:.3f}"),
        ("  benchmark (sender) CPU, cores", f"{streams['benchmark_cpu_cores']:.3f}"),
        ("  file / payload bytes", f"{streams['file_bytes']} / {streams['payload_bytes']}"),
        ("  loadavg (1 min)", f"{streams['loadavg'][0]:.2f}"),
        (f"flood of {flood['count']} samples (BLOCK)", ""),
        ("  recorder: first put to all written, msg/s", f"{flood['recorder_msgs_per_s']:.0f}"),
        ("  arrivals at the recorder, msg/s", f"{flood['arrival_msgs_per_s']:.0f}"),
        ("  sender, msg/s", f"{flood['sender_msgs_per_s']:.0f}"),
        ("  recorder CPU per message, µs", f"{flood['recorder_cpu_us_per_msg']:.1f}"),
        (
            "  lost / duplicated / reordered",
            f"{flood['lost']} / {flood['duplicated']} / {flood['reordered']}",
        ),
        ("", ""),
    ]
    for name, verdict in targets.items():
        value = verdict["value"]
        shown = f"{value:.3f}" if isinstance(value, float) else str(value)
        rows.append(
            (
                f"{name} ≤ {verdict['limit']:g} {verdict['unit']}",
                f"{shown} {'PASS' if verdict['pass'] else 'FAIL'}",
            )
        )
    return "\n".join(f"{label:40s}{value:>24s}" for label, value in rows) + "\n"


def main(*, duration_s: float, rate_hz: float, flood: int, out: Path) -> int:
    interrupted = threading.Event()
    previous = signal.signal(signal.SIGTERM, lambda *_: interrupted.set())
    try:
        with tempfile.TemporaryDirectory() as tmp:
            log.info("three %g Hz streams for %g s", rate_hz, duration_s)
            streams = run_streams(duration_s, rate_hz, Path(tmp), interrupted)
            log.info("flood of %d samples", flood)
            flooded = run_flood(flood, Path(tmp), interrupted)
    except KeyboardInterrupt:
        log.warning("interrupted; stopped every process the benchmark started")
        return 130
    finally:
        signal.signal(signal.SIGTERM, previous)
    targets = judge(streams, flooded)
    sys.stdout.write(format_table(streams, flooded, targets))
    passed = all(v["pass"] for v in targets.values())
    print("ALL TARGETS PASS" if passed else "SOME TARGETS FAIL")
    write_results(out, {"streams": streams, "flood": flooded, "targets": targets, "pass": passed})
    return 0 if passed else 1


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration-s", type=float, default=60.0, help="streams window, s (default 60)")
    parser.add_argument("--rate-hz", type=float, default=1000.0, help="rate of each stream (default 1000)")
    parser.add_argument("--flood", type=int, default=200_000, help="messages in the flood (default 200000)")
    parser.add_argument("--out", type=Path, default=RESULTS, help=f"JSON output (default {RESULTS})")
    args = parser.parse_args()
    if not args.duration_s > 0 or not 1 <= args.rate_hz <= 5000 or not 1000 <= args.flood <= 10_000_000:
        parser.error("need --duration-s > 0, --rate-hz in [1, 5000] and --flood in [1000, 10000000]")
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    sys.exit(main(duration_s=args.duration_s, rate_hz=args.rate_hz, flood=args.flood, out=args.out))
