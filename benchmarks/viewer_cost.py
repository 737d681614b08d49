"""What the live viewer costs the loop: loop_latency's runs without and with ``telescale view`` beside it.

    .venv/bin/python benchmarks/viewer_cost.py [--duration-s 30] [--repeats 2] [--delays 0,0.25]
                                               [--display-hz 30] [--out PATH]

For each round-trip delay D and each repeat, ``loop_latency.run_one`` measures the loop twice with
its unchanged machinery (the three real role processes over loopback, a 1 kHz scripted leader): once
alone and once with a live viewer process, ``telescale view --save <tmp>.rrd``, subscribed to the
whole session (``telescale/<session>/**``) on the same hub and decimating to ``--display-hz``. The
window starts only once the viewer's liveliness token is up (it declares it after subscribing). The
order alternates between repeats (without/with, then with/without) so a drift of the machine's load
hits both alike. Each .rrd the viewer wrote is checked with ``rerun rrd verify`` afterwards.

Reported per delay: the loop's overhead beyond D/2 (p50, p99) and applied-delay error (p99), each
the mean over repeats without and with the viewer and the change; samples lost with the viewer; the
viewer's CPU (cores) and the loop's (leader + gateway + follower). Target: the viewer changes the
overhead p99 by at most 0.1 ms, and loses no sample. Writes a table to stdout and JSON to
``benchmarks/results/viewer_cost.json``; exits 1 if a target fails.
"""

from __future__ import annotations

import argparse
import logging
import os
import signal
import subprocess
import sys
import tempfile
import threading
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # the repository first (see loop_latency)

from common import delays_argument, loadavg, write_results
from loop_latency import ExtraProcess, RunConfig, run_one, write_trajectory

log = logging.getLogger("viewer_cost")

RESULTS = Path(__file__).resolve().parent / "results" / "viewer_cost.json"
P99_CHANGE_LIMIT_MS = 0.1
RERUN = Path(sys.executable).with_name("rerun")


def viewer(rrd: Path, display_hz: float) -> ExtraProcess:
    args = ("view", "--save", str(rrd), "--display-hz", f"{display_hz:g}")
    return ExtraProcess(name="viewer", args=args, alive="viewer/viewer")


def verify(rrd: Path) -> str:
    """``rerun rrd verify``'s verdict: "ok" or its last line."""
    result = subprocess.run(
        [str(RERUN), "rrd", "verify", str(rrd)],
        capture_output=True,
        text=True,
        timeout=120,
        env={**os.environ, "CI": "true"},  # no analytics config written by the CLI
    )
    return "ok" if result.returncode == 0 else (result.stderr.strip().splitlines() or ["failed"])[-1]


def _mean(runs: list[dict], key: str, stat: str) -> float:
    return float(np.mean([run[key][stat] for run in runs]))


def summarise(delay_s: float, alone: list[dict], beside: list[dict]) -> dict:
    summary: dict = {"rtt_delay_s": delay_s, "repeats": len(alone)}
    for key, stat in (("overhead_ms", "p50"), ("overhead_ms", "p99"), ("delay_error_ms", "p99")):
        without, with_viewer = _mean(alone, key, stat), _mean(beside, key, stat)
        summary[f"{key}_{stat}"] = {"without": without, "with": with_viewer, "change": with_viewer - without}
    summary["lost_with_viewer"] = sum(run["samples"]["lost"]["total"] for run in beside)
    summary["cpu_viewer"] = float(np.mean([run["cpu_cores"]["viewer"] for run in beside]))
    summary["cpu_loop"] = {
        "without": float(np.mean([run["cpu_cores"]["total"] for run in alone])),
        "with": float(np.mean([run["cpu_cores"]["total"] for run in beside])),
    }
    summary["rrd"] = [run["rrd"] for run in beside]
    change = summary["overhead_ms_p99"]["change"]
    summary["targets"] = {
        "overhead_p99_change": {
            "value": change,
            "limit": P99_CHANGE_LIMIT_MS,
            "pass": change <= P99_CHANGE_LIMIT_MS,
        },
        "lost_with_viewer": {
            "value": summary["lost_with_viewer"],
            "limit": 0,
            "pass": summary["lost_with_viewer"] == 0,
        },
        "rrd_verify": {
            "value": [r["verify"] for r in summary["rrd"]],
            "pass": all(r["verify"] == "ok" for r in summary["rrd"]),
        },
    }
    return summary


def format_table(summaries: list[dict]) -> str:
    lines = [
        f"{'':40s}"
        + "".join(f"{'D = ' + format(s['rtt_delay_s'] * 1e3, 'g') + ' ms RTT':>30s}" for s in summaries)
    ]

    def row(label: str, cells: list[str]) -> None:
        lines.append(f"{label:40s}" + "".join(f"{c:>30s}" for c in cells))

    row("", ["without / with / change" for _ in summaries])
    for key, label in (
        ("overhead_ms_p50", "overhead beyond D/2 p50, ms"),
        ("overhead_ms_p99", "overhead beyond D/2 p99, ms"),
        ("delay_error_ms_p99", "applied-delay error p99, ms"),
    ):
        row(
            label,
            [f"{s[key]['without']:.3f} / {s[key]['with']:.3f} / {s[key]['change']:+.3f}" for s in summaries],
        )
    row(
        "cpu loop (3 roles), cores",
        [f"{s['cpu_loop']['without']:.3f} / {s['cpu_loop']['with']:.3f}" for s in summaries],
    )
    row("cpu viewer, cores", [f"{s['cpu_viewer']:.3f}" for s in summaries])
    row("samples lost with the viewer", [str(s["lost_with_viewer"]) for s in summaries])
    row(".rrd size, MB", [", ".join(f"{r['bytes'] / 1e6:.1f}" for r in s["rrd"]) for s in summaries])
    lines.append("")
    for name, label in (
        ("overhead_p99_change", f"p99 change ≤ {P99_CHANGE_LIMIT_MS:g} ms"),
        ("lost_with_viewer", "nothing lost"),
        ("rrd_verify", "every .rrd verifies"),
    ):
        row(label, ["PASS" if s["targets"][name]["pass"] else "FAIL" for s in summaries])
    return "\n".join(lines) + "\n"


def main(*, duration_s: float, repeats: int, delays_s: list[float], display_hz: float, out: Path) -> int:
    interrupted = threading.Event()
    previous = signal.signal(signal.SIGTERM, lambda *_: interrupted.set())
    summaries = []
    load_before = loadavg()
    try:
        with tempfile.TemporaryDirectory() as tmp:
            trajectory = write_trajectory(Path(tmp) / "circle.csv")
            for delay_s in delays_s:
                config = RunConfig(delay_s, duration_s, 1000.0, 100.0)
                alone, beside = [], []
                for repeat in range(repeats):
                    order = (False, True) if repeat % 2 == 0 else (True, False)
                    for with_viewer in order:
                        log.info(
                            "D = %g s, repeat %d, %s the viewer",
                            delay_s,
                            repeat,
                            "with" if with_viewer else "without",
                        )
                        if with_viewer:
                            rrd = Path(tmp) / f"view-{delay_s:g}-{repeat}.rrd"
                            run = run_one(config, trajectory, interrupted, (viewer(rrd, display_hz),))
                            run["rrd"] = {"bytes": rrd.stat().st_size, "verify": verify(rrd)}
                            beside.append(run)
                        else:
                            alone.append(run_one(config, trajectory, interrupted))
                summaries.append(
                    summarise(delay_s, alone, beside) | {"runs": {"without": alone, "with": beside}}
                )
    except KeyboardInterrupt:
        log.warning("interrupted; stopped every process the benchmark started")
        return 130
    finally:
        signal.signal(signal.SIGTERM, previous)
    sys.stdout.write(format_table(summaries))
    passed = all(t["pass"] for s in summaries for t in s["targets"].values())
    print("ALL TARGETS PASS" if passed else "SOME TARGETS FAIL")
    document = {
        "config": {
            "duration_s": duration_s,
            "repeats": repeats,
            "delays_s": delays_s,
            "display_hz": display_hz,
        },
        "load_before": load_before,
        "load_after": loadavg(),
        "summaries": summaries,
        "pass": passed,
    }
    write_results(out, document)
    return 0 if passed else 1


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--duration-s", type=float, default=30.0, help="measurement window per run (default 30)"
    )
    parser.add_argument("--repeats", type=int, default=2, help="runs per condition and delay (default 2)")
    parser.add_argument(
        "--delays",
        type=delays_argument,
        default=[0.0, 0.25],
        help="round-trip delays, s, comma-separated (default 0,0.25)",
    )
    parser.add_argument(
        "--display-hz", type=float, default=30.0, help="the viewer's display rate (default 30)"
    )
    parser.add_argument("--out", type=Path, default=RESULTS, help=f"JSON output (default {RESULTS})")
    args = parser.parse_args()
    if not args.duration_s > 0 or not 1 <= args.repeats <= 20:
        parser.error("need --duration-s > 0 and --repeats in [1, 20]")
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    sys.exit(
        main(
            duration_s=args.duration_s,
            repeats=args.repeats,
            delays_s=args.delays,
            display_hz=args.display_hz,
            out=args.out,
        )
    )
