"""Modeling subcommands: fit, predict, optimal, anova, analyze, louo (all read trials tables).

telescale fit trials.csv --user U --metric wp --w 0.5 --prior informative --out U.model.json
telescale predict U.model.json --latency 0.3 --scale 0.4 --json
telescale optimal U.model.json --latency 0.3
telescale anova trials.csv --dv throughput
telescale analyze trials.csv --out results/
telescale louo trials.csv --metric wp
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import Any

from teleop_core.cli import UserError

FIT_METRICS = ("throughput", "total_error", "wp")


def register(subparsers: Any, parent: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    fit = subparsers.add_parser(
        "fit", parents=[parent], help="fit one user's model file from a trials table",
        description="Fit a per-user BPR model and write the model file the gateway loads. The "
        "informative prior is fitted on every other user in the table.",
    )  # fmt: skip
    fit.add_argument("trials", type=Path, help="trials table (CSV)")
    fit.add_argument("--user", required=True, help="user to fit")
    fit.add_argument("--metric", required=True, choices=FIT_METRICS)
    fit.add_argument("--w", type=float, default=0.5, help="weight of error in WP, in [0, 1] (default 0.5)")
    fit.add_argument("--prior", choices=("informative", "noninformative"), default="informative")
    fit.add_argument("--scales", help="candidate scales, comma-separated (default: the user's scales)")
    fit.add_argument("--interval", help="search s* on the continuous interval LO,HI instead of a grid")
    fit.add_argument("--out", type=Path, required=True, help="model file to write (JSON)")
    fit.set_defaults(handler=run_fit)

    predict = subparsers.add_parser(
        "predict", parents=[parent], help="predictive distribution of the metric at (latency, scale)"
    )
    predict.add_argument("model", type=Path, help="model file from 'telescale fit'")
    predict.add_argument("--latency", type=float, required=True, help="delay, s")
    predict.add_argument("--scale", type=float, required=True, help="motion-scaling factor")
    predict.add_argument("--json", action="store_true", help="print JSON")
    predict.set_defaults(handler=run_predict)

    optimal = subparsers.add_parser(
        "optimal", parents=[parent], help="optimal scale at a delay and the probability each scale is best"
    )
    optimal.add_argument("model", type=Path, help="model file from 'telescale fit'")
    optimal.add_argument("--latency", type=float, required=True, help="delay, s")
    optimal.add_argument(
        "--clamp",
        action="store_true",
        help="outside the trained delay range, use its nearest end (as the gateway)",
    )
    optimal.add_argument("--json", action="store_true", help="print JSON")
    optimal.set_defaults(handler=run_optimal)

    anova = subparsers.add_parser(
        "anova", parents=[parent], help="two-way ANOVA C(latency)*C(scale), type II"
    )
    anova.add_argument("trials", type=Path, help="trials table (CSV)")
    anova.add_argument("--dv", required=True, help="dependent variable: a column of the table")
    anova.add_argument("--json", action="store_true", help="print JSON")
    anova.set_defaults(handler=run_anova)

    analyze = subparsers.add_parser(
        "analyze", parents=[parent], help="all tables and figures into a folder",
        description="t-tests (raw and Holm p, d_z), two-way ANOVA, repeated-measures ANOVA, mixed "
        "model (random intercept per user), optimal scales with their posterior uncertainty, and "
        "leave-one-user-out MSE curves, as CSV files and PNG figures in one folder.",
    )  # fmt: skip
    analyze.add_argument("trials", type=Path, help="trials table (CSV)")
    analyze.add_argument("--out", type=Path, required=True, help="output folder")
    analyze.add_argument("--w", type=float, default=0.5, help="weight of error in WP (default 0.5)")
    analyze.add_argument("--repeats", type=int, default=50, help="random subsets per n in leave-one-user-out")
    analyze.set_defaults(handler=run_analyze)

    louo = subparsers.add_parser("louo", parents=[parent], help="leave-one-user-out MSE vs training points")
    louo.add_argument("trials", type=Path, help="trials table (CSV)")
    louo.add_argument("--metric", required=True, choices=FIT_METRICS)
    louo.add_argument("--w", type=float, default=0.5, help="weight of error in WP (default 0.5)")
    louo.add_argument("--repeats", type=int, default=50, help="random subsets per n (default 50)")
    louo.add_argument("--out", type=Path, help="also write the table to this CSV file")
    louo.set_defaults(handler=run_louo)
    return {
        "fit": fit,
        "predict": predict,
        "optimal": optimal,
        "anova": anova,
        "analyze": analyze,
        "louo": louo,
    }


def run_fit(args: argparse.Namespace) -> int:
    from modeling.fitting import FitError, fit_user_model

    frame = _read_trials(args.trials)
    _check_w(args.w)
    try:
        model = fit_user_model(
            frame,
            str(args.user),
            metric=args.metric,
            w=args.w,
            prior=args.prior,
            candidates=_candidates(args),
        )
    except FitError as exc:
        raise UserError(f"{args.trials}: {exc}") from None
    model.save(args.out)
    lo, hi = model.delay_range_s
    print(
        f"wrote {args.out}: user {model.user}, metric {model.metric}, {args.prior} prior, "
        f"{model.n_points} points, latency {lo:g}–{hi:g} s"
    )
    return 0


def run_predict(args: argparse.Namespace) -> int:
    model = _load_model(args.model)
    _check_in_range(model, args.model, args.latency)
    if not math.isfinite(args.scale):
        raise UserError(f"--scale must be a finite number, got {args.scale}")
    dist = model.predict(args.scale, args.latency)
    loc, scale = float(dist.loc), float(dist.scale)
    lo95, hi95 = (float(v) for v in dist.interval(0.95))
    result = {
        "user": model.user,
        "metric": model.metric,
        "latency_s": args.latency,
        "motion_scale": args.scale,
        "mean": loc if dist.dof > 1 else None,  # a Student-t with dof ≤ 1 has no mean
        "loc": loc,
        "t_scale": scale,
        "dof": dist.dof,
        "interval_95": [lo95, hi95],
    }
    if args.json:
        print(json.dumps(result))
    else:
        mean = "undefined (dof ≤ 1)" if result["mean"] is None else f"{loc:.6g}"
        print(
            f"{model.metric} at latency {args.latency:g} s, scale {args.scale:g}: mean {mean}, "
            f"scale {scale:.6g}, dof {dist.dof:g}, 95% interval [{lo95:.6g}, {hi95:.6g}]"
        )
    return 0


def run_optimal(args: argparse.Namespace) -> int:
    model = _load_model(args.model)
    if not args.clamp:
        _check_in_range(model, args.model, args.latency)
    elif not math.isfinite(args.latency):
        raise UserError(f"--latency must be a finite number of seconds, got {args.latency}")
    lo, hi = model.delay_range_s
    delay_s = min(max(args.latency, lo), hi)
    clamped = delay_s != args.latency
    if clamped:
        print(
            f"telescale optimal: warning: latency {args.latency:g} s is outside the trained range "
            f"{lo:g}–{hi:g} s; clamped to {delay_s:g} s",
            file=sys.stderr,
        )
    result = model.optimal(delay_s)
    if args.json:
        print(
            json.dumps({"user": model.user, "metric": model.metric, "clamped": clamped, **result.to_json()})
        )
        return 0
    print(f"s*({delay_s:g} s) = {result.scale:g} for {model.metric} (user {model.user})")
    if result.probabilities is not None:
        for scale, p in result.probabilities.items():
            print(f"  scale {scale:g}: P(best) = {p:.3f}, predicted {result.predicted[scale]:.6g}")
    if result.quantiles is not None:
        print(
            "  posterior quantiles of s*: "
            + ", ".join(f"{q:.0%} {v:.4g}" for q, v in result.quantiles.items())
        )
    return 0


def run_anova(args: argparse.Namespace) -> int:
    from modeling.stats import StatsError, anova_two_way

    frame = _read_trials(args.trials)
    try:
        table = anova_two_way(frame, args.dv)
    except StatsError as exc:
        raise UserError(f"{args.trials}: {exc}") from None
    if args.json:
        print(table.to_json(orient="records"))
    else:
        print(table.to_csv(index=False), end="")
    return 0


def run_louo(args: argparse.Namespace) -> int:
    from modeling.louo import louo_curve

    frame = _read_trials(args.trials)
    _check_w(args.w)
    if args.repeats < 1:
        raise UserError(f"--repeats must be ≥ 1, got {args.repeats}")
    try:
        summary, _ = louo_curve(frame, args.metric, w=args.w, n_repeats=args.repeats, progress=_progress)
    except ValueError as exc:
        raise UserError(f"{args.trials}: {exc}") from None
    text = summary.to_csv(index=False)
    if args.out is not None:
        from modeling.trials import write_text_atomic

        write_text_atomic(args.out, text)
    print(text, end="")
    return 0


def run_analyze(args: argparse.Namespace) -> int:
    from modeling.analysis import AnalysisError, analyze

    frame = _read_trials(args.trials)
    _check_w(args.w)
    try:
        written = analyze(frame, args.out, w=args.w, n_repeats=args.repeats, progress=_progress)
    except AnalysisError as exc:
        raise UserError(f"{args.trials}: {exc}") from None
    print(f"wrote {len(written)} files to {args.out}")
    return 0


def _progress(items: Any) -> Any:
    from tqdm import tqdm

    return tqdm(items, file=sys.stderr, leave=False)


def _read_trials(path: Path) -> Any:
    from modeling.trials import TrialsTableError, read_trials

    try:
        return read_trials(path)
    except TrialsTableError as exc:
        raise UserError(str(exc)) from None


def _load_model(path: Path) -> Any:
    from modeling.model_file import ModelFileError, ScaleModel

    try:
        return ScaleModel.load(path)
    except ModelFileError as exc:
        raise UserError(str(exc)) from None


def _check_in_range(model: Any, path: Path, latency_s: float) -> None:
    if not math.isfinite(latency_s):
        raise UserError(f"--latency must be a finite number of seconds, got {latency_s}")
    if not model.in_range(latency_s):
        lo, hi = model.delay_range_s
        raise UserError(
            f"{path}: latency {latency_s:g} s is outside the range user {model.user!r} was trained on "
            f"({lo:g}–{hi:g} s)"
        )


def _check_w(w: float) -> None:
    if not 0.0 <= w <= 1.0:
        raise UserError(f"--w must be in [0, 1], got {w}")


def _candidates(args: argparse.Namespace) -> Any:
    from modeling.optimal import Candidates

    if args.scales and args.interval:
        raise UserError("give either --scales or --interval, not both")
    try:
        if args.scales:
            values = [float(v) for v in args.scales.split(",")]
            if not all(math.isfinite(v) and v > 0 for v in values):
                raise ValueError("scales must be finite and > 0")
            return Candidates.grid(values)
        if args.interval:
            lo, hi = (float(v) for v in args.interval.split(","))
            if not (math.isfinite(lo) and math.isfinite(hi) and 0 < lo < hi):
                raise ValueError("need finite 0 < LO < HI")
            return Candidates(interval=(lo, hi))
    except ValueError as exc:
        raise UserError(f"bad candidate scales ({exc}): --scales 0.1,0.2,0.4 or --interval 0.1,1.0") from None
    return None
