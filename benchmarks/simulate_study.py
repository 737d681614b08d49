"""``telescale simulate-study`` end to end against the issue's budget (10 users in under a minute).

    .venv/bin/python benchmarks/simulate_study.py [--users 10] [--seed 0] [--rates 100,250] [--jobs N]

Runs the command once per operator rate (CLI start to exit, as a user would), and prints the wall
time, the CPU time of the command and its workers, and the split between simulating and analysing
(from its log). With more than one rate it also compares the trials tables, which hold the same
participants and cells: the mean of each metric and its mean paired difference from the first
rate, so the effect of a lower operator rate on the metrics is measured, not assumed. Writes
``benchmarks/results/simulate_study.json`` (one rate) or ``simulate_study_rates.json`` (several).
Measure on a quiet machine: the load average before and after each run is recorded.
"""

from __future__ import annotations

import argparse
import re
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from common import loadavg, write_results

from modeling.trials import read_trials
from teleop_core.demo import telescale_command

RESULTS = Path(__file__).resolve().parent / "results"
# the timing against the budget, and the comparison of operator rates, kept apart
TIMING_FILE, RATES_FILE = "simulate_study.json", "simulate_study_rates.json"
BUDGET_S = 60.0
METRICS = ("movement_time_s", "throughput", "total_error", "target_error", "osd", "clutches")


def run_once(
    users: int, seed: int, rate_hz: float, jobs: int | None, repeats: int | None, out: Path
) -> dict[str, Any]:
    command = ["simulate-study", "--users", str(users), "--seed", str(seed), "--out", str(out)]
    command += ["--operator-rate-hz", f"{rate_hz:g}"]
    command += [] if jobs is None else ["--jobs", str(jobs)]
    command += [] if repeats is None else ["--repeats", str(repeats)]
    load_before = loadavg()
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    start_s = time.monotonic()
    done = subprocess.run(
        telescale_command(*command), stdin=subprocess.DEVNULL, capture_output=True, text=True
    )
    wall_s = time.monotonic() - start_s
    after = resource.getrusage(resource.RUSAGE_CHILDREN)  # the command and its workers, all waited for
    if done.returncode != 0:
        raise SystemExit(f"simulate-study failed ({done.returncode}):\n{done.stderr[-3000:]}")
    simulated = re.search(r"simulated (\d+) trials .* in ([\d.]+) s", done.stderr)
    assert simulated is not None, done.stderr[-2000:]
    return {
        "rate_hz": rate_hz,
        "wall_s": wall_s,
        "cpu_s": (after.ru_utime + after.ru_stime) - (before.ru_utime + before.ru_stime),
        "simulate_s": float(simulated.group(2)),
        "trials": int(simulated.group(1)),
        "load_before": load_before,
        "load_after": loadavg(),
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--users", type=int, default=10)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--rates", default="100", help="operator rates in Hz, comma-separated (default 100, the command's)"
    )
    parser.add_argument("--jobs", type=int, help="worker processes (default: the command's, the CPU count)")
    parser.add_argument("--repeats", type=int, help="LOUO subsets (default: the command's)")
    args = parser.parse_args()
    rates = [float(r) for r in args.rates.split(",")]

    runs, tables = [], []
    with tempfile.TemporaryDirectory() as tmp:
        for rate_hz in rates:
            out = Path(tmp) / f"rate{rate_hz:g}"
            runs.append(run_once(args.users, args.seed, rate_hz, args.jobs, args.repeats, out))
            tables.append(read_trials(out / "trials.csv").set_index(["user", "trial"]).sort_index())

    print(f"simulate-study, {args.users} users, seed {args.seed}; budget {BUDGET_S:g} s wall")
    print(
        f"{'rate Hz':>8s} {'wall s':>7s} {'CPU s':>7s} {'sim s':>7s} {'analysis s':>10s} {'load before/after':>18s}  ok"
    )
    for r in runs:
        load = f"{r['load_before'][0]:.1f} / {r['load_after'][0]:.1f}"
        ok = "yes" if r["wall_s"] <= BUDGET_S else "NO"
        print(
            f"{r['rate_hz']:8g} {r['wall_s']:7.1f} {r['cpu_s']:7.1f} {r['simulate_s']:7.1f} "
            f"{r['wall_s'] - r['simulate_s']:10.1f} {load:>18s}  {ok}"
        )
    effects: list[dict[str, Any]] = []
    if len(tables) > 1:
        print(f"\nmean over {len(tables[0])} trials; paired difference from {rates[0]:g} Hz (mean ± SD)")
        print(f"{'metric':16s}" + "".join(f"{f'{rate:g} Hz':>14s}" for rate in rates))
        for metric in METRICS:
            cells = [f"{table[metric].mean():14.3f}" for table in tables]
            print(f"{metric:16s}" + "".join(cells))
            for rate, table in zip(rates[1:], tables[1:], strict=True):
                diff = table[metric] - tables[0][metric]
                effects.append(
                    {
                        "metric": metric,
                        "rate_hz": rate,
                        "reference_rate_hz": rates[0],
                        "mean": float(table[metric].mean()),
                        "reference_mean": float(tables[0][metric].mean()),
                        "paired_diff_mean": float(diff.mean()),
                        "paired_diff_sd": float(diff.std()),
                    }
                )
                print(f"{'  Δ ' + f'{rate:g} Hz':16s}{diff.mean():+14.3f} ± {diff.std():.3f}")
    write_results(
        RESULTS / (RATES_FILE if len(rates) > 1 else TIMING_FILE),
        {"users": args.users, "seed": args.seed, "budget_s": BUDGET_S, "runs": runs, "rate_effects": effects},
    )
    return 0 if all(r["wall_s"] <= BUDGET_S for r in runs) else 1


if __name__ == "__main__":
    sys.exit(main())
