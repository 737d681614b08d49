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

from modeling.bpr import N_FEATURES
from modeling.fitting import prepare
from modeling.priors import DEFAULT_REGULARISERS, MIN_NONINFORMATIVE_POINTS, fit_informative_prior

MAX_TRAIN_POINTS = 22
DEFAULT_REPEATS = 50
_RANK_TOL = 1e-8


def louo_curve(
    frame: pd.DataFrame,
    metric: str,
    *,
    w: float = 0.5,
    n_repeats: int = DEFAULT_REPEATS,
    seed: int = 0,
    regularisers: Sequence[float] = DEFAULT_REGULARISERS,
    progress: Callable[[Iterable[str]], Iterable[str]] = iter,
) -> tuple[pd.DataFrame, pd.DataFrame]:
    """(summary per n, detail per user and n). MSE in metric units (z-units for 'wp')."""
    users = sorted(frame["user"].astype(str).unique())
    if len(users) < 3:
        raise ValueError(f"leave-one-user-out needs at least 3 users (2 for the prior), got {len(users)}")
    rng = np.random.default_rng(seed)
    detail = []
    for user in progress(users):
        # WP z-scores come from the other users only, so the held-out outcomes never leak in
        data = prepare(frame, metric, w=w, reference=frame[frame["user"] != user])
        others = [u for u in users if u != user]
        prior = fit_informative_prior(data.datasets(others), regularisers=regularisers).prior
        Phi, y = data.features[user], data.values[user]
        for n_train in range(1, min(MAX_TRAIN_POINTS, len(y) - 1) + 1):
            train = _random_masks(len(y), n_train, n_repeats, rng)
            mse_inf = _test_mse(Phi, y, train, _solve(Phi, y, train, prior.precision, prior.m))
            mse_non = np.full(n_repeats, np.nan)
            if n_train >= MIN_NONINFORMATIVE_POINTS:
                zero = np.zeros((N_FEATURES, N_FEATURES))
                mse_non = _test_mse(Phi, y, train, _solve(Phi, y, train, zero, np.zeros(N_FEATURES)))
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


def _random_masks(n_points: int, n_train: int, n_repeats: int, rng: np.random.Generator) -> np.ndarray:
    order = np.argsort(rng.random((n_repeats, n_points)), axis=1)
    masks = np.zeros((n_repeats, n_points), dtype=bool)
    np.put_along_axis(masks, order[:, :n_train], True, axis=1)
    return masks


def _solve(
    Phi: np.ndarray, y: np.ndarray, train: np.ndarray, precision: np.ndarray, m: np.ndarray
) -> np.ndarray:
    """Posterior means (R, 6) for R training masks; NaN rows where V⁻¹ + ΦᵀΦ is singular."""
    weights = train.astype(float)
    prec_post = precision + np.einsum("rn,ni,nj->rij", weights, Phi, Phi)
    rhs = precision @ m + (weights * y) @ Phi
    eig = np.linalg.eigvalsh(prec_post)
    singular = eig[:, 0] <= _RANK_TOL * eig[:, -1]
    prec_post[singular] = np.eye(N_FEATURES)  # placeholder so the batch solve runs; result masked below
    beta = np.linalg.solve(prec_post, rhs[:, :, None])[:, :, 0]
    beta[singular] = np.nan
    return beta


def _test_mse(Phi: np.ndarray, y: np.ndarray, train: np.ndarray, beta: np.ndarray) -> np.ndarray:
    residual = (y - beta @ Phi.T) * ~train
    return np.sum(residual**2, axis=1) / np.sum(~train, axis=1)
