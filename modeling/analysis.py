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
from modeling.optimal import WP, Candidates, WPNormalisation, best_scales, direction, weighted_performance
from modeling.stats import ALTERNATIVES, StatsError, anova_repeated_measures, anova_two_way, paired_ttests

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
        optimal = pd.DataFrame()
        for step in progress(steps):
            if step == "statistics":
                tests = _statistics(frame, staging)
            elif step == "optimal scales":
                optimal = _optimal_scales(frame, w)
                optimal.to_csv(staging / "optimal_scales.csv", index=False)
            elif step.startswith("louo"):
                metric = step.split()[1]
                curves[metric], per_user = louo_curve(frame, metric, w=w, n_repeats=n_repeats)
                curves[metric].to_csv(staging / f"louo_{metric}.csv", index=False)
                per_user.to_csv(staging / f"louo_{metric}_per_user.csv", index=False)
            else:
                for user in users:
                    figures.user_heatmaps(frame, user, staging / f"heatmap_{user}.png")
                figures.optimal_vs_latency(optimal, staging / "optimal_scale_vs_latency.png")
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
        try:
            table, used = anova_repeated_measures(frame, metric)
        except StatsError as exc:
            notes.append(f"{metric}: repeated-measures ANOVA skipped: {exc}")
            continue
        table.to_csv(out / f"rm_anova_{metric}.csv", index=False)
        notes.append(f"{metric}: repeated-measures ANOVA on users {', '.join(used)}")
    (out / "notes.txt").write_text("\n".join(notes) + "\n")
    return tests


def _optimal_scales(frame: pd.DataFrame, w: float) -> pd.DataFrame:
    """Per user and tested latency: s* of the WP model (informative prior) and of the best tested cell."""
    data = prepare(frame, WP, w=w)
    rows = []
    for user in data.users:
        posterior, _ = posterior_for(data, user, prior="informative")
        own = data.frames[user]
        candidates = Candidates.grid(own["scale"].unique())
        latencies = np.sort(own["latency_s"].unique())
        model_best = best_scales(posterior.m, data.scaler, direction(WP), candidates, latencies)[0]
        cells = own.assign(value=data.values[user]).groupby(["latency_s", "scale"])["value"].mean()
        for latency_s, s_model in zip(latencies, model_best, strict=True):
            row = cells.loc[latency_s]
            rows.append(
                {"user": user, "latency_s": latency_s, "s_star_model": s_model, "s_star_data": row.idxmax()}
            )
    return pd.DataFrame(rows)
