"""Everything ``telescale analyze`` produces from one trials table: CSV tables and PNG figures.

All results are computed and written into a staging folder first and moved into place at the end,
so a failure leaves the output folder as it was.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from collections.abc import Callable, Iterable
from pathlib import Path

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
    progress: Callable[[Iterable[str]], Iterable[str]] = iter,
) -> list[Path]:
    """Write all tables and figures into out_dir; returns the files written."""
    users = sorted(frame["user"].astype(str).unique())
    if len(users) < 3:
        raise AnalysisError(f"the analysis needs at least 3 users (paired tests, priors), got {len(users)}")
    frame = frame.assign(user=frame["user"].astype(str))
    frame[WP] = weighted_performance(frame, w, WPNormalisation.pooled(frame))
    out_dir = Path(out_dir)
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.", dir=out_dir.parent))
    try:
        steps = ["statistics", "optimal scales", *[f"louo {m}" for m in STUDY_METRICS], "figures"]
        tests: dict[str, pd.DataFrame] = {}
        curves: dict[str, pd.DataFrame] = {}
        optimal = probabilities = pd.DataFrame()
        for step in progress(steps):
            if step == "statistics":
                tests = _statistics(frame, staging)
            elif step == "optimal scales":
                optimal, probabilities = _optimal_scales(frame, w)
                optimal.to_csv(staging / "optimal_scales.csv", index=False)
                probabilities.to_csv(staging / "optimal_scale_probabilities.csv", index=False)
            elif step.startswith("louo"):
                metric = step.split()[1]
                curves[metric], per_user = louo_curve(frame, metric, w=w, n_repeats=n_repeats)
                curves[metric].to_csv(staging / f"louo_{metric}.csv", index=False)
                per_user.to_csv(staging / f"louo_{metric}_per_user.csv", index=False)
            else:
                for user in users:
                    figures.user_heatmaps(frame, user, staging / f"heatmap_{user}.png")
                figures.optimal_vs_latency(optimal, probabilities, staging / "optimal_scale_vs_latency.png")
                figures.ttest_grid(tests, staging / "ttests.png")
                figures.mse_curve(curves, staging / "louo_mse.png")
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
