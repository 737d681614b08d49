"""Fast calibration against the paper's full grid and a random order, on simulated operators.

    nice -n 10 .venv/bin/python benchmarks/calibration.py [--users 10] [--replicates 4] [--budget 24]
        [--trials benchmarks/results/calibration_trials.csv]

1. Simulates every (user, cell, replicate) once with ``teleop_core.offline.simulate_cell``: K test
   users (operator seeds 1 … K) at the paper's 24 cells, R replicates each (replicate r of a cell
   has its own target layout), plus M prior users (seeds 1001 … 1000 + M) at the 24 cells once. The
   table is written to ``--trials`` and read back from there instead when the file exists.
2. Two priors, each used for the reference and every strategy alike: the shipped population prior
   (human data, ``PopulationPrior.default()``) and one fitted on the M simulated prior users (never
   a test user), both WP with w = 0.5.
3. Reference, the participant's full-grid optimum s*_full(d): the prior updated with all 24 cells ×
   R replicates (the full grid, repeated to average out trial noise); also, as a second reference,
   with the 24 cells of replicate 0 only (one full grid, as the paper ran it).
4. Strategies, budget N trials: ``adaptive`` (``AdaptivePlan``), ``paper`` (``FixedOrderPlan.paper_2d``,
   a random permutation of the 24 cells per participant) and ``random`` (uniform over the 24 cells
   *with replacement*). Common random numbers: the k-th visit of a strategy to a cell gets replicate
   k mod R of that cell, so every strategy sees the same trials of a cell in the same order.
5. After each trial n = 0 … N (0: the prior alone) the posterior gives s*_n(d) on the prior's scale
   grid. Trials needed at d: the first n from which |s*_n(d) − s*_full(d)| ≤ 0.05 holds up to N
   (on the grid: the same scale, or a 0.1/0.15/0.2 neighbour); "all": at every delay at once.
   Also the regret: how much WP the reference surface loses at s*_n(d) against s*_full(d).

Prints a table per prior and reference and writes ``benchmarks/results/calibration.json``.
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from common import write_results

from modeling.calibration import AdaptivePlan
from modeling.optimal import best_scales, direction
from modeling.plans import (
    PAPER_LATENCIES_S,
    BudgetPlan,
    Cell,
    FixedOrderPlan,
    Plan,
    Row,
    paper_grid,
    participant_seed,
)
from modeling.population import PopulationPrior, fit_population_prior
from teleop_core.offline import simulate_cell

RESULTS = Path(__file__).resolve().parent / "results" / "calibration.json"
TRIALS = Path(__file__).resolve().parent / "results" / "calibration_trials.csv"
TOLERANCE = 0.05 + 1e-9  # grid scales are floats: 0.15 − 0.1 must count as within 0.05
PRIOR_USER_SEED0 = 1001
STRATEGIES = ("adaptive", "paper", "random")
REGRET_AT = (0, 4, 8, 12, 16, 20, 24)


@dataclass(frozen=True)
class RandomPlan(BudgetPlan):
    """Baseline: every trial a cell drawn uniformly from the grid, with replacement."""

    grid: tuple[Cell, ...]
    budget: int
    seed: int
    practice: tuple[Cell, ...] = ()
    name: str = "random"

    def choose(self, measured: Sequence[Row]) -> Cell:
        return self.grid[int(np.random.default_rng([self.seed, len(measured)]).integers(len(self.grid)))]

    def to_json(self) -> dict[str, Any]:
        return {"name": self.name, "seed": self.seed, "budget": self.budget}


def simulate(users: int, replicates: int, prior_users: int) -> pd.DataFrame:
    """Rows of every test (user, cell, replicate) and prior (user, cell), with a ``replicate`` column."""
    jobs = [(seed, r) for seed in range(1, users + 1) for r in range(replicates)]
    jobs += [(PRIOR_USER_SEED0 + i, 0) for i in range(prior_users)]
    rows = []
    start = time.perf_counter()
    for done, (seed, replicate) in enumerate(jobs, 1):
        for index, cell in enumerate(paper_grid()):
            trial_seed = int(np.random.SeedSequence([seed, index, replicate]).generate_state(1)[0])
            rows.append(
                {
                    **simulate_cell(seed, cell, trial_seed=trial_seed, user=f"sim-{seed}"),
                    "replicate": replicate,
                }
            )
        print(f"simulated {done}/{len(jobs)} grids ({time.perf_counter() - start:.0f} s)", file=sys.stderr)
    return pd.DataFrame(rows)


def strategy_plan(name: str, prior: PopulationPrior, budget: int, seed: int) -> Plan:
    if name == "adaptive":
        return AdaptivePlan.from_population(prior, budget=budget, seed=seed, practice=())
    if name == "paper":
        return FixedOrderPlan.paper_2d(seed, practice=())
    return RandomPlan(paper_grid(), budget, seed)


def run_strategy(plan: Plan, trials: dict[Cell, list[Row]], budget: int) -> tuple[list[Row], list[float]]:
    """The rows a plan measures (k-th visit of a cell: replicate k mod R) and each decision's time in s."""
    measured: list[Row] = []
    visits: dict[Cell, int] = {}
    decision_s = []
    while len(measured) < budget:
        start = time.perf_counter()
        cell = plan.next_cell(measured)
        decision_s.append(time.perf_counter() - start)
        if cell is None:
            break
        replicates = trials[cell]
        measured.append(replicates[visits.get(cell, 0) % len(replicates)])
        visits[cell] = visits.get(cell, 0) + 1
    return measured, decision_s


def optimum_path(prior: PopulationPrior, rows: Sequence[Row], delays_s: np.ndarray) -> np.ndarray:
    """s*_n(d) for n = 0 … len(rows): shape (n + 1, D)."""
    Phi, y = prior.values(pd.DataFrame(list(rows)))
    sign = direction(prior.metric)
    means = [prior.prior.m] + [prior.prior.update(Phi[:n], y[:n]).m for n in range(1, len(y) + 1)]
    return best_scales(np.array(means), prior.scaler, sign, prior.candidates, delays_s)


def trials_needed(path: np.ndarray, reference: np.ndarray) -> tuple[list[int | None], int | None]:
    """First n from which |s*_n − s*_full| ≤ 0.05 holds to the end, per delay and at all delays at once."""
    within = np.abs(path - reference[None, :]) <= TOLERANCE  # (n + 1, D)

    def first_from_which(ok: np.ndarray) -> int | None:
        if not ok[-1]:
            return None
        failing = np.flatnonzero(~ok)
        return int(failing[-1] + 1) if len(failing) else 0

    return [first_from_which(within[:, j]) for j in range(within.shape[1])], first_from_which(
        within.all(axis=1)
    )


def summarise(needed: list[int | None]) -> dict[str, Any]:
    """Median over users (unreached counts as beyond the budget), mean over those that reached it."""
    reached = [n for n in needed if n is not None]
    ordered = sorted(needed, key=lambda n: (n is None, n or 0))
    median = ordered[(len(ordered) - 1) // 2] if len(ordered) % 2 else None
    if len(ordered) % 2 == 0:
        low, high = ordered[len(ordered) // 2 - 1], ordered[len(ordered) // 2]
        median = None if low is None or high is None else (low + high) / 2
    return {
        "median": median,
        "mean_of_reached": float(np.mean(reached)) if reached else None,
        "reached": len(reached),
        "users": len(needed),
        "per_user": needed,
    }


def evaluate(
    prior: PopulationPrior, frame: pd.DataFrame, users: Sequence[str], budget: int
) -> tuple[dict[str, Any], list[float]]:
    delays_s = np.array(PAPER_LATENCIES_S)
    sign = direction(prior.metric)
    per_reference: dict[str, dict[str, dict[str, list]]] = {}
    regrets: dict[str, list[np.ndarray]] = {s: [] for s in STRATEGIES}
    decision_s: list[float] = []
    for user in users:
        own = frame[frame["user"] == user].sort_values(["replicate", "latency_s", "scale"])
        trials = {
            cell: [
                r
                for r in own.to_dict("records")
                if (r["latency_s"], r["scale"]) == (cell.latency_s, cell.scale)
            ]
            for cell in paper_grid()
        }
        full = {"all_replicates": own, "replicate_0": own[own["replicate"] == 0]}
        reference_means = {name: prior.prior.update(*prior.values(rows)).m for name, rows in full.items()}
        references = {
            name: best_scales(m, prior.scaler, sign, prior.candidates, delays_s)[0]
            for name, m in reference_means.items()
        }
        seed = participant_seed(user)
        for strategy in STRATEGIES:
            rows, times = run_strategy(strategy_plan(strategy, prior, budget, seed), trials, budget)
            if strategy == "adaptive":
                decision_s += times
            path = optimum_path(prior, rows, delays_s)
            for name, reference in references.items():
                per_delay, at_once = trials_needed(path, reference)
                slot = per_reference.setdefault(name, {}).setdefault(strategy, {"delays": [], "all": []})
                slot["delays"].append(per_delay)
                slot["all"].append(at_once)
            # WP lost at s*_n(d) on the all-replicates reference surface, mean over delays
            surface = reference_means["all_replicates"]
            best = sign * prior.scaler.features(references["all_replicates"], delays_s) @ surface
            chosen = sign * prior.scaler.features(path, delays_s[None, :]) @ surface
            regrets[strategy].append((best[None, :] - chosen).mean(axis=1))
    summary: dict[str, Any] = {}
    for name, strategies in per_reference.items():
        summary[name] = {}
        for strategy, slot in strategies.items():
            by_delay = np.array(slot["delays"], dtype=object)  # (users, D)
            summary[name][strategy] = {
                **{f"{d:g}": summarise(list(by_delay[:, j])) for j, d in enumerate(delays_s)},
                "all": summarise(slot["all"]),
            }
    summary["regret_wp"] = {
        strategy: {str(n): float(np.mean([r[n] for r in runs])) for n in REGRET_AT if n <= budget}
        for strategy, runs in regrets.items()
    }
    return summary, decision_s


def print_table(title: str, summary: dict[str, Any], budget: int) -> None:
    columns = [f"{d:g}" for d in PAPER_LATENCIES_S] + ["all"]
    print(f"\n{title}: trials to within 0.05 of s*_full, median / mean of reached (reached of K)")
    print(f"{'strategy':9s}" + "".join(f"{'d = ' + c if c != 'all' else 'all delays':>20s}" for c in columns))
    for strategy, cells in summary.items():
        line = f"{strategy:9s}"
        for column in columns:
            s = cells[column]
            median = f">{budget}" if s["median"] is None else f"{s['median']:g}"
            mean = "-" if s["mean_of_reached"] is None else f"{s['mean_of_reached']:.1f}"
            cell = f"{median} / {mean} ({s['reached']}/{s['users']})"
            line += f"{cell:>20s}"
        print(line)


def main(users: int, replicates: int, prior_users: int, budget: int, trials_path: Path) -> int:
    if trials_path.exists():
        frame = pd.read_csv(trials_path)
        print(f"read {len(frame)} simulated trials from {trials_path}", file=sys.stderr)
    else:
        frame = simulate(users, replicates, prior_users)
        trials_path.parent.mkdir(parents=True, exist_ok=True)
        frame.to_csv(trials_path, index=False)
    test_users = [f"sim-{seed}" for seed in range(1, users + 1)]
    prior_frame = frame[frame["user"].isin([f"sim-{PRIOR_USER_SEED0 + i}" for i in range(prior_users)])]
    priors = {
        "shipped (human data)": PopulationPrior.default(),
        f"simulated ({prior_users} other sim users)": fit_population_prior(
            prior_frame, metric="wp", w=0.5, source="simulated operators"
        ),
    }
    document: dict[str, Any] = {
        "users": users,
        "replicates": replicates,
        "prior_users": prior_users,
        "budget": budget,
        "tolerance": 0.05,
        "priors": {},
    }
    all_decisions: list[float] = []
    for label, prior in priors.items():
        summary, decision_s = evaluate(prior, frame, test_users, budget)
        all_decisions += decision_s
        document["priors"][label] = summary
        for reference in ("all_replicates", "replicate_0"):
            print_table(f"prior {label}, reference {reference}", summary[reference], budget)
        print("mean WP regret at s*_n (reference surface, mean over delays):")
        for strategy, by_n in summary["regret_wp"].items():
            print(f"  {strategy:9s} " + "  ".join(f"n={n}: {v:.3f}" for n, v in by_n.items()))
    decision_ms = 1e3 * np.array(all_decisions)
    document["decision_ms"] = {
        "p50": float(np.percentile(decision_ms, 50)),
        "p99": float(np.percentile(decision_ms, 99)),
        "max": float(decision_ms.max()),
        "count": len(decision_ms),
    }
    print(
        f"\nadaptive decision time: p50 {document['decision_ms']['p50']:.2f} ms, "
        f"p99 {document['decision_ms']['p99']:.2f} ms, max {document['decision_ms']['max']:.2f} ms "
        f"({len(decision_ms)} decisions)"
    )
    write_results(RESULTS, document)
    return 0


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--users", type=int, default=10, help="simulated test users (default 10)")
    parser.add_argument(
        "--replicates", type=int, default=4, help="simulated trials per test cell (default 4)"
    )
    parser.add_argument("--prior-users", type=int, default=8, help="simulated users for the simulated prior")
    parser.add_argument("--budget", type=int, default=24, help="trials per strategy (default 24)")
    parser.add_argument(
        "--trials", type=Path, default=TRIALS, help="simulated trials table (read if it exists)"
    )
    args = parser.parse_args()
    sys.exit(main(args.users, args.replicates, args.prior_users, args.budget, args.trials))
