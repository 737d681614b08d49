"""Adaptive motion scaling (the gateway's model policy) against fixed scales over a variable delay.

    .venv/bin/python benchmarks/adaptive_scaling.py [--users 0,1,2,3] [--prior-users 4,5,6,7] [--no-live]
        [--scale-feature linear,log] [--trace-kind ramp|paper] [--out results.json]

Prints a table per stage and writes ``benchmarks/results/adaptive_scaling.json`` (or ``--out``).

1. Study (offline, simulated clock, ``teleop_core.offline.simulate_cell``): every simulated user
   (a sim-operator seed) of ``--users`` and ``--prior-users`` runs the paper's 24 cells once.
2. Fit: each evaluated user's own weighted-performance model (w = 0.5) from that table, with the
   informative prior learnt from every other simulated user (``modeling.fitting.fit_user_model``),
   once per ``--scale-feature`` (the surface a quadratic in s, the paper, or in log s).
3. Offline comparison (``teleop_core.offline.run_offline``): each evaluated user runs the 2D task
   for the whole delay trace (``--trace-kind``: round trip 100 → 300 → 500 → 700 ms, or the paper's
   0 → 250 → 500 → 750 ms, ``--step-s`` apart), once per policy: fixed 1.0, fixed 0.2 (the dVRK
   default), the user's model through ``ModelScale`` (one policy per scale feature: "model" is the
   linear one, "model log" the log one) and the best tested cells. The same target layouts
   (follower seed) for every policy.
4. Live (unless ``--no-live``): ``telescale demo --trace`` for the first evaluated user, each policy,
   as real processes in real time, over a shorter trace (``--live-step-s``).

Weighted performance per trial is ``modeling.optimal.weighted_performance(frame, w=0.5,
norm=model.normalisation)`` with the evaluated user's model's normalisation (the same constants
for every user: they are pooled over the study). Files (the study table, models, traces, the live
logs) go to ``--work`` (default: a temporary folder); a study table and offline sessions already
there are reused (a session is keyed by user, policy, trace and duration; the model's also by its
scale feature).
"""

from __future__ import annotations

import argparse
import json
import math
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from common import loadavg, write_results

from modeling.bpr import SCALE_FEATURES, ScaleFeature
from modeling.fitting import fit_user_model
from modeling.model_file import ScaleModel
from modeling.optimal import WPNormalisation, weighted_performance
from modeling.plans import paper_grid, target_seed
from modeling.trials import TRIAL_COLUMNS, read_trials, write_trials
from robots.cursor2d.backend import Cursor2D
from robots.cursor2d.config import Cursor2DConfig
from robots.sim_operator.config import SimOperatorConfig
from robots.sim_operator.device import SimOperatorDevice
from teleop_core.delay_line import TraceDelay
from teleop_core.demo import telescale_command
from teleop_core.offline import run_offline, simulate_cell
from teleop_core.scaling import FixedScale, ModelScale, ScalePolicy

RESULTS = Path(__file__).resolve().parent / "results" / "adaptive_scaling.json"
TRACES_S = {  # round trip, each held for one step
    "ramp": (0.1, 0.3, 0.5, 0.7),
    "paper": (0.0, 0.25, 0.5, 0.75),  # the paper's latencies
}
W = 0.5
STUDY_SEED = 2026  # the study's target layouts: target_seed(STUDY_SEED + user seed, cell index)


@dataclass(frozen=True)
class BestCell:
    """s* without a model: the user's best tested scale at the nearest studied delay (one trial a cell).

    Run through the same ``ModelScale`` as the model, it separates what following the delay is worth
    from how well the fitted quadratic surface places s*.
    """

    delays_s: tuple[float, ...]
    scales: tuple[float, ...]

    @classmethod
    def from_study(cls, study: pd.DataFrame, user: str, norm: WPNormalisation) -> BestCell:
        own = study[study["user"] == user]
        own = own.assign(wp=weighted_performance(own, W, norm))
        best = own.loc[own.groupby("latency_s")["wp"].idxmax()]
        return cls(tuple(best["latency_s"].astype(float)), tuple(best["scale"].astype(float)))

    def optimal_scale(self, delay_s: float) -> tuple[float, bool]:
        nearest = int(np.argmin([abs(d - delay_s) for d in self.delays_s]))
        return self.scales[nearest], not self.delays_s[0] <= delay_s <= self.delays_s[-1]


@dataclass(frozen=True)
class User:
    seed: int
    models: dict[ScaleFeature, ScaleModel]
    model_paths: dict[ScaleFeature, Path]
    best_cell: BestCell


@dataclass(frozen=True)
class Policy:
    name: str
    make: Callable[[User], ScalePolicy]  # a fresh policy (the adaptive ones keep state)
    demo_args: Callable[[User], list[str]] | None  # the same policy for `telescale demo` (None: offline only)


def model_policy_name(feature: ScaleFeature) -> str:
    return "model" if feature == "linear" else f"model {feature}"


def policies(features: list[ScaleFeature]) -> list[Policy]:
    models = [
        Policy(
            model_policy_name(feature),
            lambda user, feature=feature: ModelScale(user.models[feature]),
            lambda user, feature=feature: ["--policy", "model", "--model", str(user.model_paths[feature])],
        )
        for feature in features
    ]
    return [
        Policy("fixed 1.0", lambda user: FixedScale(1.0), lambda user: ["--scale", "1.0"]),
        Policy("fixed 0.2", lambda user: FixedScale(0.2), lambda user: ["--scale", "0.2"]),
        *models,
        Policy("best cell", lambda user: ModelScale(user.best_cell), None),
    ]


def user_name(seed: int) -> str:
    return f"sim{seed}"


def write_trace(path: Path, delays_s: tuple[float, ...], step_s: float) -> TraceDelay:
    rows = [(i * step_s, delay_s) for i, delay_s in enumerate(delays_s)]
    path.write_text("time_s,delay_s\n" + "".join(f"{t:g},{d:g}\n" for t, d in rows))
    return TraceDelay.from_csv(path)


# --- 1. and 2.: the study and the models ------------------------------------------------------------


def run_study(seeds: list[int], path: Path) -> pd.DataFrame:
    """The 24 cells for every seed (reusing the users already in ``path``)."""
    done = read_trials(path) if path.exists() else None
    rows: list[dict[str, Any]] = [] if done is None else done.to_dict("records")
    have = set() if done is None else set(done["user"])
    for seed in seeds:
        if user_name(seed) in have:
            continue
        start = time.perf_counter()
        for index, cell in enumerate(paper_grid()):
            row = dict(
                simulate_cell(
                    seed, cell, trial_seed=target_seed(STUDY_SEED + seed, index), user=user_name(seed)
                )
            )
            row["trial"] = index
            rows.append(row)
        print(f"  study: {user_name(seed)}, 24 cells in {time.perf_counter() - start:.0f} s", flush=True)
        write_trials(rows, path)  # after each user: an interrupted run resumes here
    frame = read_trials(path)
    return frame[frame["user"].isin([user_name(s) for s in seeds])]


def fit_users(
    study: pd.DataFrame,
    seeds: list[int],
    features: list[ScaleFeature],
    trace_delays_s: tuple[float, ...],
    folder: Path,
) -> dict[int, User]:
    users = {}
    for seed in seeds:
        models, paths = {}, {}
        for feature in features:
            model = fit_user_model(
                study[list(TRIAL_COLUMNS)], user_name(seed), metric="wp", w=W, scale_feature=feature
            )
            suffix = "" if feature == "linear" else f".{feature}"
            models[feature], paths[feature] = model, folder / f"{user_name(seed)}{suffix}.model.json"
            model.save(paths[feature])
            table = ", ".join(f"{d * 1e3:.0f} ms → {model.optimal_scale(d).scale:g}" for d in trace_delays_s)
            print(f"  {user_name(seed)}: {model_policy_name(feature)} s* {table}")
        norm = models[features[0]].normalisation
        assert norm is not None  # a wp model carries it (the same for every scale feature)
        best_cell = BestCell.from_study(study, user_name(seed), norm)
        users[seed] = User(seed, models, paths, best_cell)
        cells = ", ".join(
            f"{d:g} s → {s:g}" for d, s in zip(best_cell.delays_s, best_cell.scales, strict=True)
        )
        print(f"  {user_name(seed)}: best tested cells {cells}")
    return users


# --- 3.: the offline comparison -----------------------------------------------------------------------


def trace_step_s(trace_kind: str, row: dict[str, Any]) -> float:
    """The step a trial is counted at: the trace delay nearest its latency (the mean nominal round
    trip during it, so exactly its step unless the trial spans a change)."""
    return min(TRACES_S[trace_kind], key=lambda d: abs(d - row["latency_s"]))


def offline_session(
    user: User, policy: Policy, trace_kind: str, trace: TraceDelay, duration_s: float, folder: Path
) -> list[dict]:
    """Trials over the whole trace; each row with the range of scales applied during it (cached)."""
    slug = f"{user_name(user.seed)}_{policy.name.replace(' ', '_')}_{trace_kind}_{duration_s:g}"
    cache = folder / f"offline_{slug}.json"
    if cache.exists():
        return json.loads(cache.read_text())
    seed = user.seed
    one_way = TraceDelay(trace.times_s, tuple(d / 2 for d in trace.delays_s))
    run = run_offline(
        SimOperatorDevice(SimOperatorConfig(seed=seed)),
        Cursor2D(Cursor2DConfig(trials=0, seed=1000 + seed)),
        forward=one_way,
        back=one_way,
        policy=policy.make(user),
        seed=seed,
        user=user_name(seed),
        limit_s=duration_s,
    )
    starts = {e.trial: e.t_s for e in run.events if e.kind == "trial_start"}
    ends = {e.trial: e.t_s for e in run.events if e.kind == "trial_end"}
    rows = []
    for row in run.rows:
        trial = int(row["trial"])
        scales = [s.scale for s in run.statuses if starts[trial] <= s.t_s <= ends[trial]] or [row["scale"]]
        rows.append(
            {
                **row,
                "policy": policy.name,
                "scale_min": min(scales),
                "scale_max": max(scales),
                "delay_s": trace_step_s(trace_kind, row),
            }
        )
    cache.write_text(json.dumps(rows))
    return rows


# --- 4.: live -----------------------------------------------------------------------------------------


def live_session(
    user: User,
    policy: Policy,
    trace_kind: str,
    trace_path: Path,
    trials: int,
    folder: Path,
) -> list[dict]:
    """``telescale demo`` over the trace; a finished session's table in ``folder`` is reused."""
    assert policy.demo_args is not None
    slug = f"{policy.name.replace(' ', '_')}_{trace_kind}"
    out, log_path = folder / f"live_{slug}.csv", folder / f"live_{slug}.log"
    command = telescale_command(
        "demo", "--trace", str(trace_path), "--seed", str(user.seed), "--trials", str(trials), "--out", str(out),
        *policy.demo_args(user),
    )  # fmt: skip
    if not out.exists():
        with log_path.open("wb") as log:
            result = subprocess.run(
                command, stdout=subprocess.DEVNULL, stderr=log, stdin=subprocess.DEVNULL, timeout=900
            )
        if result.returncode != 0:
            raise RuntimeError(f"{' '.join(command[2:])} exited {result.returncode}; see {log_path}")
    text = log_path.read_text(errors="replace")
    changes = text.count("model policy: target scale")
    rows = read_trials(out).to_dict("records")
    for row in rows:
        delay_s = trace_step_s(trace_kind, row)
        row.update(policy=policy.name, scale_min=row["scale"], scale_max=row["scale"], delay_s=delay_s)
        row["target_changes"] = changes
    return rows


# --- the table ------------------------------------------------------------------------------------------


def _mean_se(values: np.ndarray) -> tuple[float, float]:
    se = float(values.std(ddof=1) / math.sqrt(len(values))) if len(values) > 1 else math.nan
    return float(values.mean()), se


def summarise(frame: pd.DataFrame, norm: WPNormalisation) -> dict[str, Any]:
    """Per policy: WP per trial and per delay step (each step weighted equally); and each adaptive
    policy's differences from each fixed scale, per trial, per step and paired by user."""
    frame = frame.assign(wp=weighted_performance(frame, W, norm))
    policies = {}
    for name, rows in frame.groupby("policy", sort=False):
        by_delay = {d: _mean_se(g["wp"].to_numpy(float)) for d, g in rows.groupby("delay_s")}
        wp_mean, wp_se = _mean_se(rows["wp"].to_numpy(float))
        policies[name] = {
            "policy": name,
            "trials": len(rows),
            "wp_mean": wp_mean,
            "wp_se": wp_se,
            "wp_step_mean": float(np.mean([m for m, _ in by_delay.values()])),
            "wp_step_se": math.sqrt(sum(se**2 for _, se in by_delay.values())) / len(by_delay),
            "throughput": float(rows["throughput"].mean()),
            "total_error": float(rows["total_error"].mean()),
            "scale_min": float(rows["scale_min"].min()),
            "scale_max": float(rows["scale_max"].max()),
            "wp_by_user": {u: float(g["wp"].mean()) for u, g in rows.groupby("user")},
            "wp_by_delay": {f"{d:g}": m for d, (m, _) in by_delay.items()},
            "trials_by_delay": {f"{d:g}": int(n) for d, n in rows.groupby("delay_s").size().items()},
        }
    comparisons = {}
    fixed = [name for name in policies if name.startswith("fixed")]
    for adaptive in (name for name in policies if name not in fixed):
        for other in fixed:
            a, b = policies[adaptive], policies[other]
            users = sorted(a["wp_by_user"])
            paired = np.array([a["wp_by_user"][u] - b["wp_by_user"][u] for u in users])
            comparisons[f"{adaptive} − {other}"] = {
                "per_trial": [a["wp_mean"] - b["wp_mean"], math.hypot(a["wp_se"], b["wp_se"])],
                "per_step": [
                    a["wp_step_mean"] - b["wp_step_mean"],
                    math.hypot(a["wp_step_se"], b["wp_step_se"]),
                ],
                "paired_by_user": list(_mean_se(paired)),
                "users_better": int((paired > 0).sum()),
                "users": len(users),
            }
    return {"policies": list(policies.values()), "differences": comparisons}


def print_table(title: str, summary: dict[str, Any]) -> None:
    print(f"\n{title}")
    print(
        f"{'policy':10s} {'trials':>6s} {'WP/trial ± SE':>15s} {'WP/step ± SE':>15s} {'throughput':>11s} "
        f"{'total err':>9s} {'scale used':>10s}"
    )
    for s in summary["policies"]:
        print(
            f"{s['policy']:10s} {s['trials']:6d} {s['wp_mean']:+7.3f} ± {s['wp_se']:.3f} "
            f"{s['wp_step_mean']:+7.3f} ± {s['wp_step_se']:.3f} {s['throughput']:7.2f} b/s "
            f"{s['total_error']:9.1f} {s['scale_min']:4.2f}–{s['scale_max']:.2f}"
        )
    for pair, c in summary["differences"].items():
        paired = c["paired_by_user"]
        print(
            f"  {pair}: per trial {c['per_trial'][0]:+.3f} ± {c['per_trial'][1]:.3f}, per step "
            f"{c['per_step'][0]:+.3f} ± {c['per_step'][1]:.3f}, paired by user {paired[0]:+.3f} ± {paired[1]:.3f} "
            f"({c['users_better']} of {c['users']} users better)"
        )


def main(args: argparse.Namespace) -> int:
    work = args.work or Path(tempfile.mkdtemp(prefix="adaptive_scaling-"))
    work.mkdir(parents=True, exist_ok=True)
    load_start = loadavg()
    print(f"work folder {work}; load average {load_start}")
    study = run_study(args.users + args.prior_users, work / "study.csv")
    features: list[ScaleFeature] = args.scale_feature
    trace_delays_s = TRACES_S[args.trace_kind]
    users = fit_users(study, args.users, features, trace_delays_s, work)
    first = users[args.users[0]]
    norm = first.models[features[0]].normalisation
    assert norm is not None  # the same for every user: pooled over the study
    all_policies = policies(features)

    trace = write_trace(work / f"trace_{args.trace_kind}.csv", trace_delays_s, args.step_s)
    duration_s = args.step_s * len(trace_delays_s)
    offline_rows = []
    for user in users.values():
        for policy in all_policies:
            start = time.perf_counter()
            rows = offline_session(user, policy, args.trace_kind, trace, duration_s, work)
            offline_rows += rows
            elapsed_s = time.perf_counter() - start
            print(
                f"  offline {user_name(user.seed)} {policy.name}: {len(rows)} trials in {elapsed_s:.0f} s",
                flush=True,
            )
    offline = pd.DataFrame(offline_rows)
    offline_summary = summarise(offline, norm)
    trace_text = " → ".join(f"{d * 1e3:.0f}" for d in trace_delays_s)
    title = (
        f"offline: {len(users)} users × the trace {trace_text} ms ({args.step_s:g} s per step), "
        "simulated clock"
    )
    print_table(title, offline_summary)
    document: dict[str, Any] = {
        "load_average_start": load_start,
        "trace_kind": args.trace_kind,
        "trace_round_trip_s": list(trace_delays_s),
        "scale_features": features,
        "users": [user_name(s) for s in args.users],
        "prior_users": [user_name(s) for s in args.prior_users],
        "w": W,
        "model_policy": repr(ModelScale(first.models[features[0]])),
        "s_star": {
            model_policy_name(feature): {
                user_name(u.seed): {
                    f"{d:g}": u.models[feature].optimal_scale(d).scale for d in trace_delays_s
                }
                for u in users.values()
            }
            for feature in features
        },
        "best_cell": {
            user_name(u.seed): dict(zip(u.best_cell.delays_s, u.best_cell.scales, strict=True))
            for u in users.values()
        },
        "offline": {"step_s": args.step_s, "summary": offline_summary, "trials": offline.to_dict("records")},
    }

    if not args.no_live:
        user = users[args.live_user if args.live_user is not None else args.users[0]]
        live_trace = work / f"live_trace_{args.trace_kind}.csv"
        write_trace(live_trace, trace_delays_s, args.live_step_s)
        live_rows = []
        for policy in (p for p in all_policies if p.demo_args is not None):
            start = time.perf_counter()
            rows = live_session(user, policy, args.trace_kind, live_trace, args.live_trials, work)
            live_rows += rows
            elapsed_s = time.perf_counter() - start
            print(
                f"  live {user_name(user.seed)} {policy.name}: {len(rows)} trials in {elapsed_s:.0f} s",
                flush=True,
            )
        live = pd.DataFrame(live_rows)
        # OSD integrates with Simpson's rule over the live log's uneven sample times, which can give a
        # negative (impossible) overshoot; such a trial's error, hence WP, is left out of the summary
        invalid = live["osd"] < 0
        print(f"  live: {int(invalid.sum())} of {len(live)} trials left out for a negative OSD")
        live_summary = summarise(live[~invalid], norm)
        live_summary["left_out_negative_osd"] = int(invalid.sum())
        title = f"live: {user_name(user.seed)}, telescale demo --trace ({args.live_step_s:g} s per step), real processes"
        print_table(title, live_summary)
        document["live"] = {
            "user": user_name(user.seed),
            "step_s": args.live_step_s,
            "summary": live_summary,
            "trials": live.to_dict("records"),
        }
    document["load_average_end"] = loadavg()
    write_results(args.out, document)
    return 0


def _seeds(text: str) -> list[int]:
    return [int(v) for v in text.split(",") if v.strip()]


def _scale_features(text: str) -> list[str]:
    features = [v.strip() for v in text.split(",") if v.strip()]
    unknown = [f for f in features if f not in SCALE_FEATURES]
    if not features or unknown or len(set(features)) != len(features):
        raise argparse.ArgumentTypeError(
            f"--scale-feature takes distinct values of {', '.join(SCALE_FEATURES)}, comma-separated, "
            f"got {text!r}"
        )
    return features


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--users", type=_seeds, default=list(range(8)), help="evaluated sim users (seeds)")
    parser.add_argument("--prior-users", type=_seeds, default=[], help="more sim users, only for the prior")
    parser.add_argument("--step-s", type=float, default=90.0, help="offline: seconds per trace step")
    parser.add_argument("--live-user", type=int, help="live: the sim user (default: the first of --users)")
    parser.add_argument("--live-step-s", type=float, default=15.0, help="live: seconds per trace step")
    parser.add_argument("--live-trials", type=int, default=5, help="live: trials per policy")
    parser.add_argument("--no-live", action="store_true", help="skip the live demos")
    parser.add_argument("--work", type=Path, help="folder for the study table, models, traces, logs")
    parser.add_argument(
        "--scale-feature",
        type=_scale_features,
        default=["linear"],
        help="the models' scale feature(s), comma-separated: linear (the paper), log; one model policy each",
    )
    parser.add_argument(
        "--trace-kind",
        choices=tuple(TRACES_S),
        default="ramp",
        help="the delay trace: ramp = round trip 100 → 700 ms, paper = 0 → 750 ms (default ramp)",
    )
    parser.add_argument("--out", type=Path, default=RESULTS, help=f"results JSON (default {RESULTS.name})")
    sys.exit(main(parser.parse_args()))
