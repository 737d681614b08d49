"""Everything ``telescale analyze`` produces from one trials table: CSV tables and PNG figures.

All results are computed and written into a staging folder first and moved into place at the end,
so a failure leaves the output folder as it was.
"""

from __future__ import annotations

import contextlib
import functools
import multiprocessing
import os
import shutil
import tempfile
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from modeling import figures
from modeling.fitting import FitError, posterior_for, prepare
from modeling.louo import louo_curve
from modeling.optimal import (
    DEFAULT_SAMPLES,
    DEFAULT_SEED,
    WP,
    Candidates,
    WPNormalisation,
    best_scales,
    direction,
    weighted_performance,
)
from modeling.stats import (
    ALTERNATIVES,
    StatsError,
    anova_repeated_measures,
    anova_two_way,
    mixed_model,
    paired_ttests,
)

STUDY_METRICS = ("throughput", "total_error", WP)


class AnalysisError(ValueError):
    """The table cannot support the analysis; the message says why."""


def analyze(
    frame: pd.DataFrame,
    out_dir: Path,
    *,
    w: float = 0.5,
    n_repeats: int = 50,
    jobs: int | None = None,
    progress: Callable[[Iterable[str]], Iterable[str]] = iter,
) -> list[Path]:
    """Write all tables and figures into out_dir; returns the files written.

    The independent steps (statistics, optimal scales, each leave-one-user-out curve, each user's
    heatmaps) run in ``jobs`` worker processes (default: the CPU count; 1: in this process, in
    order), then the summary figures from their results. ``progress`` wraps the names of the steps
    as they finish, e.g. in a progress bar; it is called once the workers have started, so a bar's
    thread is never forked into them.
    """
    jobs = (os.cpu_count() or 1) if jobs is None else jobs
    if jobs < 1:
        raise ValueError(f"jobs must be ≥ 1, got {jobs}")
    users = sorted(frame["user"].astype(str).unique())
    if len(users) < 3:
        raise AnalysisError(f"the analysis needs at least 3 users (paired tests, priors), got {len(users)}")
    frame = frame.assign(user=frame["user"].astype(str))
    frame[WP] = weighted_performance(frame, w, WPNormalisation.pooled(frame))
    out_dir = Path(out_dir)
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.", dir=out_dir.parent))
    try:
        steps = [
            "statistics",
            "optimal scales",
            *[f"louo {m}" for m in STUDY_METRICS],
            *[f"{_HEATMAP} {u}" for u in users],
        ]
        run = functools.partial(_run_step, frame=frame, staging=staging, w=w, n_repeats=n_repeats)
        results: dict[str, Any] = {}
        with contextlib.ExitStack() as stack:
            if jobs == 1:
                outcomes: Iterable[tuple[int, object]] = map(run, enumerate(steps))
            else:
                # fork: the workers start with everything imported (spawn would re-import numpy, …)
                pool = stack.enter_context(multiprocessing.get_context("fork").Pool(min(jobs, len(steps))))
                outcomes = pool.imap_unordered(run, enumerate(steps))
            for _ in progress(_Finished(outcomes, steps, results)):
                pass
        figures.optimal_vs_latency(*results["optimal scales"], staging / "optimal_scale_vs_latency.png")
        figures.ttest_grid(results["statistics"], staging / "ttests.png")
        figures.mse_curve({m: results[f"louo {m}"] for m in STUDY_METRICS}, staging / "louo_mse.png")
        out_dir.mkdir(exist_ok=True)
        written = []
        for path in sorted(staging.iterdir()):
            os.replace(path, out_dir / path.name)
            written.append(out_dir / path.name)
        return written
    except (FitError, StatsError) as exc:
        raise AnalysisError(str(exc)) from None
    finally:
        shutil.rmtree(staging, ignore_errors=True)


_HEATMAP = "heatmap"


def _run_step(
    indexed_step: tuple[int, str], *, frame: pd.DataFrame, staging: Path, w: float, n_repeats: int
) -> tuple[int, object]:
    """(index, the step's result or the error that stopped it); the step writes its files into staging.

    The error is returned, not raised, so that the parent raises the one of the first failing step
    in the steps' order, whichever worker finished first.
    """
    index, step = indexed_step
    kind, _, name = step.partition(" ")
    try:
        if step == "statistics":
            return index, _statistics(frame, staging)
        if step == "optimal scales":
            optimal, probabilities = _optimal_scales(frame, w)
            optimal.to_csv(staging / "optimal_scales.csv", index=False)
            probabilities.to_csv(staging / "optimal_scale_probabilities.csv", index=False)
            return index, (optimal, probabilities)
        if kind == _HEATMAP:
            figures.user_heatmaps(frame, name, staging / f"heatmap_{name}.png")
            return index, None
        curve, per_user = louo_curve(frame, name, w=w, n_repeats=n_repeats)
        curve.to_csv(staging / f"louo_{name}.csv", index=False)
        per_user.to_csv(staging / f"louo_{name}_per_user.csv", index=False)
        return index, curve
    except (FitError, StatsError) as exc:
        return index, exc


class _Finished:
    """The steps' names as they finish (results stored by name), with a length for progress bars.

    A failure raises the error of the first failing step in the steps' order once every step before
    it has finished, so any number of workers raises what one would.
    """

    def __init__(
        self, outcomes: Iterable[tuple[int, object]], steps: list[str], results: dict[str, Any]
    ) -> None:
        self._outcomes, self._steps, self._results = outcomes, steps, results

    def __len__(self) -> int:
        return len(self._steps)

    def __iter__(self) -> Iterator[str]:
        failures: dict[int, Exception] = {}
        done: set[int] = set()
        for index, outcome in self._outcomes:
            done.add(index)
            if isinstance(outcome, FitError | StatsError):
                failures[index] = outcome
            else:
                self._results[self._steps[index]] = outcome
                yield self._steps[index]
            if failures and done.issuperset(range(min(failures))):
                raise failures[min(failures)]


def _statistics(frame: pd.DataFrame, out: Path) -> dict[str, pd.DataFrame]:
    tests = {}
    notes = []
    for metric in STUDY_METRICS:
        tests[metric] = paired_ttests(frame, metric, alternative=ALTERNATIVES[metric])
        tests[metric].to_csv(out / f"ttests_{metric}.csv", index=False)
        anova_two_way(frame, metric).to_csv(out / f"anova_{metric}.csv", index=False)
        mixed = mixed_model(frame, metric)
        mixed.to_frame().to_csv(out / f"mixed_{metric}.csv", index=False)
        notes.append(
            f"{metric}: mixed model (random intercept per user, REML) on all {len(mixed.users)} users"
            + (f" incl. incomplete {', '.join(mixed.incomplete_users)}" if mixed.incomplete_users else "")
            + f"; user variance {mixed.user_variance:.4g}, residual {mixed.residual_variance:.4g}, "
            f"ICC {mixed.icc:.2f}"
            + ("" if mixed.converged else "; WARNING: did not converge")
            + "".join(f"; statsmodels: {message}" for message in mixed.warnings)
        )
        try:
            table, used = anova_repeated_measures(frame, metric)
        except StatsError as exc:
            notes.append(f"{metric}: repeated-measures ANOVA skipped: {exc}")
            continue
        table.to_csv(out / f"rm_anova_{metric}.csv", index=False)
        notes.append(f"{metric}: repeated-measures ANOVA on users {', '.join(used)}")
    (out / "notes.txt").write_text("\n".join(notes) + "\n")
    return tests


def _optimal_scales(frame: pd.DataFrame, w: float) -> tuple[pd.DataFrame, pd.DataFrame]:
    """s* of the WP model (informative prior) per user and tested latency, with its uncertainty.

    Returns (one row per user and latency: s* of the posterior-mean surface, P(that scale is best),
    the 5–95 % posterior interval of s* on the user's grid, and the best tested cell; one row per
    user, latency and candidate scale: P(scale is best | data) from posterior draws of β).
    """
    data = prepare(frame, WP, w=w)
    sign = direction(WP)
    rows, probabilities = [], []
    for user in data.users:
        posterior, _ = posterior_for(data, user, prior="informative")
        own = data.frames[user]
        candidates = Candidates.grid(own["scale"].unique())
        grid = np.asarray(candidates.scales)
        latencies = np.sort(own["latency_s"].unique())
        model_best = best_scales(posterior.m, data.scaler, sign, candidates, latencies)[0]
        beta, _ = posterior.sample(DEFAULT_SAMPLES, np.random.default_rng(DEFAULT_SEED))
        draws = best_scales(beta, data.scaler, sign, candidates, latencies)  # (samples, latencies)
        cells = own.assign(value=data.values[user]).groupby(["latency_s", "scale"])["value"].mean()
        for j, (latency_s, s_model) in enumerate(zip(latencies, model_best, strict=True)):
            p_best = (draws[:, j, None] == grid).mean(axis=0)
            lo, hi = np.quantile(draws[:, j], [0.05, 0.95], method="inverted_cdf")
            rows.append(
                {
                    "user": user,
                    "latency_s": latency_s,
                    "s_star_model": s_model,
                    "p_best_model": float(p_best[np.searchsorted(grid, s_model)]),
                    "s_star_q05": float(lo),
                    "s_star_q95": float(hi),
                    "s_star_data": cells.loc[latency_s].idxmax(),
                }
            )
            probabilities += [
                {"user": user, "latency_s": latency_s, "scale": float(s), "p_best": float(p)}
                for s, p in zip(grid, p_best, strict=True)
            ]
    return pd.DataFrame(rows), pd.DataFrame(probabilities)
