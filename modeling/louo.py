"""The leave-one-user-out protocol behind the paper's "MSE vs number of training points" (ERRATA).

For each held-out user: fit the informative prior on the other users; draw random subsets of n of
the held-out user's cells (n = 1 … 22), train on them, and score the posterior-mean prediction on the
remaining cells. The noninformative prior (OLS) is scored on the same subsets where it is defined:
n ≥ 7 and a full-rank design; elsewhere it is marked undefined. All subsets of one n are solved as
one batch of 6×6 systems.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Sequence

import numpy as np
import pandas as pd

from modeling.bpr import N_FEATURES, ScaleFeature, batch_posterior_means
from modeling.fitting import prepare
from modeling.priors import (
    DEFAULT_REGULARISERS,
    MIN_NONINFORMATIVE_POINTS,
    fit_informative_prior,
    random_train_masks,
)

MAX_TRAIN_POINTS = 22
DEFAULT_REPEATS = 50


def louo_curve(
    frame: pd.DataFrame,
    metric: str,
    *,
    w: float = 0.5,
    n_repeats: int = DEFAULT_REPEATS,
    seed: int = 0,
    regularisers: Sequence[float] = DEFAULT_REGULARISERS,
    progress: Callable[[Iterable[str]], Iterable[str]] = iter,
    scale_feature: ScaleFeature = "linear",
) -> tuple[pd.DataFrame, pd.DataFrame]:
    """(summary per n, detail per user and n). MSE in metric units (z-units for 'wp').

    ``scale_feature``: the surface is a quadratic in the scale (linear, the paper) or in its log.
    """
    users = sorted(frame["user"].astype(str).unique())
    if len(users) < 3:
        raise ValueError(f"leave-one-user-out needs at least 3 users (2 for the prior), got {len(users)}")
    rng = np.random.default_rng(seed)
    detail = []
    for user in progress(users):
        # WP z-scores come from the other users only, so the held-out outcomes never leak in
        data = prepare(
            frame, metric, w=w, reference=frame[frame["user"] != user], scale_feature=scale_feature
        )
        others = [u for u in users if u != user]
        prior = fit_informative_prior(data.datasets(others), regularisers=regularisers).prior
        Phi, y = data.features[user], data.values[user]
        for n_train in range(1, min(MAX_TRAIN_POINTS, len(y) - 1) + 1):
            train = random_train_masks(len(y), n_train, n_repeats, rng)
            informed = batch_posterior_means(prior.precision, prior.m, Phi, y, train)
            mse_inf = _test_mse(Phi, y, train, informed)
            mse_non = np.full(n_repeats, np.nan)
            if n_train >= MIN_NONINFORMATIVE_POINTS:
                flat = batch_posterior_means(
                    np.zeros((N_FEATURES, N_FEATURES)), np.zeros(N_FEATURES), Phi, y, train
                )
                mse_non = _test_mse(Phi, y, train, flat)
            defined = np.isfinite(mse_non)
            detail.append(
                {
                    "user": user,
                    "n_train": n_train,
                    "mse_informative": float(mse_inf.mean()),
                    "mse_noninformative": float(mse_non[defined].mean()) if defined.any() else np.nan,
                    "noninformative_defined": float(defined.mean()),
                }
            )
    per_user = pd.DataFrame(detail)
    summary = per_user.groupby("n_train").agg(
        mse_informative=("mse_informative", "mean"),
        mse_noninformative=("mse_noninformative", lambda v: v.mean() if v.notna().all() else np.nan),
        noninformative_defined=("noninformative_defined", "mean"),
        n_users=("user", "count"),
    )
    summary.insert(0, "metric", metric)
    return summary.reset_index(), per_user


def _test_mse(Phi: np.ndarray, y: np.ndarray, train: np.ndarray, beta: np.ndarray) -> np.ndarray:
    residual = (y - beta @ Phi.T) * ~train
    return np.sum(residual**2, axis=1) / np.sum(~train, axis=1)
