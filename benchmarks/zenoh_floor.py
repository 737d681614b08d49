"""The floor under the loop benchmark: one Zenoh hop between two Python processes, nothing else.

    .venv/bin/python benchmarks/zenoh_floor.py [--duration-s 20] [--rate-hz 1000] [--out PATH]

A publisher process sends ``LeaderSample`` messages at ``--rate-hz`` on a ``control`` stream (the
same delivery settings as the loop's samples and commands), sleeping to absolute deadlines; a
subscriber process decodes each in the bus callback and notes its arrival. Both are on this
machine, so CLOCK_MONOTONIC is one clock (valid for a benchmark only). It prints one-way latency
(p50, p99, max), messages lost, and the CPU of each process from ``/proc/<pid>/stat``, and writes
JSON to ``benchmarks/results/zenoh_floor.json``. The loop crosses two such hops (leader → gateway
→ follower) and carries two such 1 kHz streams, so twice these numbers is what any design built on
Python Zenoh sessions pays before doing any work of its own.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

# run as a script, this folder comes first on sys.path, and its modeling.py would shadow the
# modeling package: put the repository first
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from common import cpu_s, write_results

from teleop_core.bus import BusConfig, open_bus
from teleop_core.clock import Deadlines
from teleop_core.demo import free_tcp_port
from teleop_core.messages import LeaderSample, decode

RESULTS = Path(__file__).resolve().parent / "results" / "zenoh_floor.json"
KEY = "telescale/floor/leader/bench/sample"
WARMUP_S = 1.0


def subscriber(endpoint: str, duration_s: float) -> None:
    arrivals: list[tuple[int, float, float]] = []

    def on_sample(key: str, payload: bytes) -> None:
        now_s = time.monotonic()
        sample = decode(payload, LeaderSample)
        arrivals.append((sample.seq, sample.t_s, now_s))

    with open_bus(BusConfig(session="floor", connect=(endpoint,), multicast_scouting=False)) as bus:
        bus.subscribe(KEY, on_sample)
        print("ready", flush=True)
        time.sleep(duration_s + 3 * WARMUP_S)
    json.dump(arrivals, sys.stdout)


def publisher(endpoint: str, duration_s: float, rate_hz: float) -> dict:
    child = subprocess.Popen(
        [sys.executable, __file__, "--child", endpoint, "--duration-s", str(duration_s)],
        stdout=subprocess.PIPE,
        text=True,
    )
    with open_bus(BusConfig(session="floor", listen=(endpoint,), multicast_scouting=False)) as bus:
        assert child.stdout is not None
        child.stdout.readline()  # "ready"
        publisher = bus.publisher(KEY, "control")
        time.sleep(WARMUP_S)
        start_s = time.monotonic()
        deadlines = Deadlines(rate_hz, start_s)
        stop = threading.Event()
        seq = 0
        cpu0 = {"publisher": cpu_s(os.getpid()), "subscriber": cpu_s(child.pid)}
        while time.monotonic() < start_s + duration_s:
            seq += 1
            publisher.put(
                LeaderSample(sender="bench", seq=seq, t_s=time.monotonic(), position=(1.0, 2.0, 0.0))
            )
            deadlines.sleep_until_next(time.monotonic, stop)
        window_s = time.monotonic() - start_s
        cpu = {
            "publisher": (cpu_s(os.getpid()) - cpu0["publisher"]) / window_s,
            "subscriber": (cpu_s(child.pid) - cpu0["subscriber"]) / window_s,
        }
        out, _ = child.communicate(timeout=duration_s + 30)
    arrivals = np.array(json.loads(out), dtype=float)
    latency_ms = (arrivals[:, 2] - arrivals[:, 1]) * 1e3
    return {
        "rate_hz": rate_hz,
        "duration_s": duration_s,
        "sent": seq,
        "received": len(arrivals),
        "lost": seq - len(arrivals),
        "one_way_ms": {
            "p50": float(np.percentile(latency_ms, 50)),
            "p99": float(np.percentile(latency_ms, 99)),
            "max": float(latency_ms.max()),
        },
        "cpu_cores": cpu,
        "loadavg": Path("/proc/loadavg").read_text().split()[:3],
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration-s", type=float, default=20.0)
    parser.add_argument("--rate-hz", type=float, default=1000.0)
    parser.add_argument("--out", type=Path, default=RESULTS)
    parser.add_argument("--child", metavar="ENDPOINT", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        subscriber(args.child, args.duration_s)
        return 0
    result = publisher(f"tcp/127.0.0.1:{free_tcp_port()}", args.duration_s, args.rate_hz)
    latency = result["one_way_ms"]
    print(f"one Zenoh hop, Python → Python, {args.rate_hz:g} Hz for {args.duration_s:g} s")
    print(
        f"  one-way latency, ms   p50 {latency['p50']:.3f}   p99 {latency['p99']:.3f}   max {latency['max']:.3f}"
    )
    print(f"  lost                  {result['lost']} of {result['sent']}")
    print(
        f"  cpu, cores            publisher {result['cpu_cores']['publisher']:.3f}   subscriber {result['cpu_cores']['subscriber']:.3f}"
    )
    write_results(args.out, result)
    return 0


if __name__ == "__main__":
    sys.exit(main())
