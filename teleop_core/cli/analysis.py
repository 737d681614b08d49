"""Modeling subcommands: fit, predict, optimal, anova, analyze, louo, prior (all read trials tables).

telescale fit trials.csv --user U --metric wp --w 0.5 --prior informative --out U.model.json
telescale fit trials.csv --user U --metric wp --scale-feature log --out U.model.json
telescale fit trials.csv --user U --metric wp --prior-file prior.json --out U.model.json
telescale prior fit trials.csv --out prior.json --metric wp --w 0.5 --task cursor2d
telescale prior show prior.json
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
import os
import sys
from pathlib import Path
from typing import Any

from teleop_core.cli import UserError

FIT_METRICS = ("throughput", "total_error", "wp")
SCALE_FEATURES = ("linear", "log")  # modeling.bpr.SCALE_FEATURES, without importing numpy at startup
SCALE_FEATURE_HELP = "the surface is a quadratic in the scale (linear, the paper) or in log(scale)"


def register(subparsers: Any, parent: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    fit = subparsers.add_parser(
        "fit", parents=[parent], help="fit one user's model file from a trials table",
        description="Fit a per-user BPR model and write the model file the gateway loads. The "
        "informative prior is fitted on every other user in the table, or read from a population "
        "prior file (--prior-file; 'telescale prior fit' makes one).",
    )  # fmt: skip
    fit.add_argument("trials", type=Path, help="trials table (CSV)")
    fit.add_argument("--user", required=True, help="user to fit")
    fit.add_argument("--metric", required=True, choices=FIT_METRICS)
    fit.add_argument(
        "--w", type=float, help="weight of error in WP, in [0, 1] (default 0.5, or the prior file's)"
    )
    fit.add_argument("--prior", choices=("informative", "noninformative"), default="informative")
    fit.add_argument(
        "--prior-file",
        type=Path,
        metavar="PRIOR.json",
        help="population prior file ('telescale prior fit'; 'default' = the one shipped) instead of a "
        "prior fitted on the table's other users",
    )
    fit.add_argument(
        "--task",
        help="follower backend the trials were run on; the gateway refuses a model of another "
        "(default: cursor2d, or the prior file's)",
    )
    fit.add_argument(
        "--scales", help="candidate scales, comma-separated (default: the user's, or the prior file's grid)"
    )
    fit.add_argument("--interval", help="search s* on the continuous interval LO,HI instead of a grid")
    fit.add_argument(
        "--scale-feature",
        choices=SCALE_FEATURES,
        help=f"{SCALE_FEATURE_HELP} (default: linear, or the prior file's)",
    )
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
    analyze.add_argument(
        "--jobs", type=int, default=os.cpu_count() or 1, help="worker processes (default: the CPU count)"
    )
    analyze.set_defaults(handler=run_analyze)

    louo = subparsers.add_parser("louo", parents=[parent], help="leave-one-user-out MSE vs training points")
    louo.add_argument("trials", type=Path, help="trials table (CSV)")
    louo.add_argument("--metric", required=True, choices=FIT_METRICS)
    louo.add_argument("--w", type=float, default=0.5, help="weight of error in WP (default 0.5)")
    louo.add_argument("--repeats", type=int, default=50, help="random subsets per n (default 50)")
    louo.add_argument("--out", type=Path, help="also write the table to this CSV file")
    louo.add_argument(
        "--scale-feature",
        choices=SCALE_FEATURES,
        default="linear",
        help=f"{SCALE_FEATURE_HELP} (default linear)",
    )
    louo.set_defaults(handler=run_louo)

    prior = subparsers.add_parser(
        "prior", help="fit or show a population prior file",
        description="A population prior is the informative prior fitted on every user of a trials "
        "table, stored with its feature scaling and WP normalisation, so that a new participant can "
        "be fitted against it ('telescale fit --prior-file', the study runner).",
    )  # fmt: skip
    prior_commands = prior.add_subparsers(dest="prior_command", required=True, metavar="ACTION")
    prior_fit = prior_commands.add_parser(
        "fit", parents=[parent], help="fit a population prior from a trials table"
    )
    prior_fit.add_argument("trials", type=Path, help="trials table (CSV) of the population's users")
    prior_fit.add_argument("--out", type=Path, required=True, help="prior file to write (JSON)")
    prior_fit.add_argument("--metric", choices=FIT_METRICS, default="wp", help="metric (default wp)")
    prior_fit.add_argument("--w", type=float, default=0.5, help="weight of error in WP (default 0.5)")
    prior_fit.add_argument(
        "--task", default="cursor2d", help="follower backend the trials were run on (default: cursor2d)"
    )
    prior_fit.add_argument("--users", nargs="+", metavar="USER", help="only these users (default: all)")
    prior_fit.add_argument("--source", help="provenance stored in the file (default: the trials file's name)")
    prior_fit.add_argument(
        "--scale-feature",
        choices=SCALE_FEATURES,
        default="linear",
        help=f"{SCALE_FEATURE_HELP}; participants fitted against the prior use it (default linear)",
    )
    prior_fit.set_defaults(handler=run_prior_fit)
    prior_show = prior_commands.add_parser(
        "show", parents=[parent], help="summary of a population prior file and its s*(d)"
    )
    prior_show.add_argument("prior", type=Path, help="prior file ('default' = the one shipped)")
    prior_show.add_argument("--json", action="store_true", help="print JSON")
    prior_show.set_defaults(handler=run_prior_show)
    return {
        "fit": fit,
        "predict": predict,
        "optimal": optimal,
        "anova": anova,
        "analyze": analyze,
        "louo": louo,
        "prior": prior,
    }


def run_fit(args: argparse.Namespace) -> int:
    from modeling.fitting import FitError, fit_user_model
    from modeling.population import fit_participant

    frame = _read_trials(args.trials)
    candidates = _candidates(args)
    try:
        if args.prior_file is None:
            w = 0.5 if args.w is None else args.w
            _check_w(w)
            model = fit_user_model(
                frame,
                str(args.user),
                metric=args.metric,
                task=args.task or "cursor2d",
                w=w,
                prior=args.prior,
                candidates=candidates,
                scale_feature=args.scale_feature or "linear",
            )
            prior_note = f"{args.prior} prior"
        else:
            population = _load_prior(args.prior_file)
            _check_prior_fits_request(population, args)
            model = fit_participant(frame, str(args.user), population, candidates=candidates)
            prior_note = f"population prior {args.prior_file}"
    except FitError as exc:
        raise UserError(f"{args.trials}: {exc}") from None
    model.save(args.out)
    lo, hi = model.delay_range_s
    print(
        f"wrote {args.out}: user {model.user}, task {model.task}, metric {model.metric}, {prior_note}, "
        f"{model.n_points} points, latency {lo:g}–{hi:g} s"
    )
    return 0


def _check_prior_fits_request(population: Any, args: argparse.Namespace) -> None:
    """The prior's m is in its own task, metric and WP units: refuse a fit that asks for others."""
    where = f"{args.prior_file} is a prior for"
    if args.prior != "informative":
        raise UserError(f"--prior {args.prior} and --prior-file exclude each other; give one")
    if args.metric != population.metric:
        raise UserError(f"{where} metric {population.metric!r}, not --metric {args.metric}")
    if args.task is not None and args.task != population.task:
        raise UserError(f"{where} task {population.task!r}, not --task {args.task}")
    if args.w is not None and population.w is not None and args.w != population.w:
        raise UserError(
            f"{where} WP with w = {population.w:g}, not --w {args.w:g} (refit the prior with "
            f"'telescale prior fit --w {args.w:g}')"
        )
    feature = population.scaler.scale_feature
    if args.scale_feature is not None and args.scale_feature != feature:
        raise UserError(
            f"{where} the {feature} scale feature, not --scale-feature {args.scale_feature} (refit the "
            f"prior with 'telescale prior fit --scale-feature {args.scale_feature}')"
        )


def run_prior_fit(args: argparse.Namespace) -> int:
    from modeling.fitting import FitError
    from modeling.population import fit_population_prior

    frame = _read_trials(args.trials)
    _check_w(args.w)
    if args.users:
        known = set(frame["user"].astype(str))
        unknown = [u for u in args.users if u not in known]
        if unknown:
            raise UserError(
                f"{args.trials}: no user(s) {', '.join(unknown)}; the table has {', '.join(sorted(known))}"
            )
        frame = frame[frame["user"].astype(str).isin(args.users)]
    try:
        prior = fit_population_prior(
            frame,
            metric=args.metric,
            w=args.w,
            task=args.task,
            source=args.source or args.trials.name,
            scale_feature=args.scale_feature,
        )
    except FitError as exc:
        raise UserError(f"{args.trials}: {exc}") from None
    prior.save(args.out)
    print(
        f"wrote {args.out}: {prior.source}, task {prior.task}, metric {prior.metric}, "
        f"regulariser {prior.regulariser:g}"
    )
    return 0


def run_prior_show(args: argparse.Namespace) -> int:
    import numpy as np

    prior = _load_prior(args.prior)
    s_star = prior.optimal_scales(np.asarray(prior.latencies_s))
    optimal = [{"latency_s": d, "scale": float(s)} for d, s in zip(prior.latencies_s, s_star, strict=True)]
    if args.json:
        summary = {key: prior.to_json()[key] for key in ("source", "task", "metric", "w", "users")}
        print(json.dumps({**summary, "regulariser": prior.regulariser, "optimal": optimal}))
        return 0
    (s_lo, s_hi), (d_lo, d_hi) = prior.scaler.scale_range, prior.scaler.delay_range_s
    w = f" (w = {prior.w:g})" if prior.w is not None else ""
    print(f"population prior: {prior.source}")
    print(f"  task {prior.task}, metric {prior.metric}{w}, regulariser {prior.regulariser:g}")
    print(f"  users: {', '.join(prior.users)}")
    print(
        f"  fitted on scales {s_lo:g}–{s_hi:g} ({prior.scaler.scale_feature} scale feature), "
        f"latencies {d_lo:g}–{d_hi:g} s"
    )
    print(f"  s*(d) of the population mean surface, searched on {_candidates_text(prior.candidates)}:")
    for row in optimal:
        print(f"    {row['latency_s']:g} s: {row['scale']:g}")
    return 0


def run_predict(args: argparse.Namespace) -> int:
    model = _load_model(args.model)
    _check_in_range(model, args.model, args.latency)
    if not math.isfinite(args.scale):
        raise UserError(f"--scale must be a finite number, got {args.scale}")
    if model.scaler.scale_feature == "log" and not args.scale > 0:
        raise UserError(
            f"{args.model}: a model with the log scale feature needs --scale > 0, got {args.scale}"
        )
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
        summary, _ = louo_curve(
            frame,
            args.metric,
            w=args.w,
            n_repeats=args.repeats,
            progress=_progress,
            scale_feature=args.scale_feature,
        )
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
    if args.jobs < 1:
        raise UserError(f"--jobs must be ≥ 1, got {args.jobs}")
    try:
        written = analyze(
            frame, args.out, w=args.w, n_repeats=args.repeats, jobs=args.jobs, progress=_progress
        )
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


def _candidates_text(candidates: Any) -> str:
    if candidates.scales is not None:
        return "scales " + ", ".join(f"{s:g}" for s in candidates.scales)
    lo, hi = candidates.interval
    return f"the interval {lo:g}–{hi:g}"


def _load_prior(path: Path) -> Any:
    from modeling.population import PopulationPrior, PriorFileError

    try:
        return PopulationPrior.resolve(path)
    except PriorFileError as exc:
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
