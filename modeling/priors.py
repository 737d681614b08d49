"""Priors for the BPR model: the noninformative one and the empirical-Bayes informative one.

Noninformative (ERRATA): V⁻¹ = 0, a = 0, b = −6, i.e. p(β, σ²) ∝ 1/σ². The posterior is proper only if
the design has full rank 6 and N ≥ 7 (then b* = N − 6 ≥ 1); the predictive mean needs N ≥ 8 and its
variance N ≥ 9; the evidence never exists. Failures raise ``ImproperPosteriorError``.

Informative: type-II maximum likelihood of (m, V, a, b) over other users' datasets, using the exact
log evidence, with V = LLᵀ (log-Cholesky: log of L's diagonal is free, so V stays positive definite)
and log a, log b free. With fewer users than the 27 free parameters the evidence is maximised by a
singular V, so the objective carries an inverse-Wishart-like penalty λ·(tr V⁻¹ + log|V|), finite only
for positive definite V and smallest at V = I (V is σ²-relative, so unit-free).

λ is chosen by leave-one-user-out predictive error, the quantity of the paper's "MSE vs number of
training points" figure: for each candidate λ and each user u, the prior is fitted on the other
users; u's posterior mean after n of u's points (random subsets, n = 1 … N_u − 2) predicts u's
remaining points; the score is the mean squared error averaged over subsets, n and users. The subsets
are the same for every λ (common random numbers), so differences between λ are not sampling noise
of the subsets. The held-out log evidence of every λ is kept beside it as a diagnostic.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import scipy.linalg.lapack
import scipy.optimize
import scipy.special

from modeling.bpr import N_FEATURES, NIG, ImproperPosteriorError, batch_posterior_means

Dataset = tuple[np.ndarray, np.ndarray]
DEFAULT_REGULARISERS: tuple[float, ...] = (10.0, 1.0, 0.1, 0.01)  # V → I at the top, V free at the bottom
SELECTION_SUBSETS = 20  # random training subsets per n and held-out user when choosing λ
SELECTION_SEED = 0
MIN_NONINFORMATIVE_POINTS = N_FEATURES + 1

_TRIL = np.tril_indices(N_FEATURES)
_DIAG_IN_TRIL = np.flatnonzero(_TRIL[0] == _TRIL[1])
_DIAG = np.arange(N_FEATURES)
_N_THETA = N_FEATURES + 2 + len(_TRIL[0])
_LOG_DIAG = N_FEATURES + 2 + _DIAG_IN_TRIL  # where θ holds log L_ii
_LOG_BOUND = 12.0  # e^±12 spans every plausible a, b and Cholesky pivot of standardised data
_BOUNDS = [(None, None)] * N_FEATURES + [(-_LOG_BOUND, _LOG_BOUND)] * 2
_BOUNDS += [(-_LOG_BOUND, _LOG_BOUND) if i in _DIAG_IN_TRIL else (None, None) for i in range(len(_TRIL[0]))]
# leave-one-out folds only score λ: a looser stop (relative change of the objective) saves ~30 % of
# their evaluations and moves their MSE by ~1e-4 relative for WP, up to ~1e-2 for the total error
# (against fits to ftol 1e-15); that can swap two λ only where their scores are that close, so a
# swap costs at most that much held-out fit
_FOLD_FTOL = 1e-6
# L-BFGS-B's default memory of 10 steps is short for these ill-conditioned 35-parameter fits: a memory
# as long as θ takes ~25 % fewer evaluations and ends nearer the optimum (measured against tight fits)
_LBFGS_MEMORY = _N_THETA
_MIN_SCORED_POINTS = 3


def noninformative() -> NIG:
    return NIG(np.zeros(N_FEATURES), np.zeros((N_FEATURES, N_FEATURES)), 0.0, -float(N_FEATURES))


def noninformative_posterior(Phi: np.ndarray, y: np.ndarray) -> NIG:
    """OLS as a posterior; raises ``ImproperPosteriorError`` stating the exact condition that failed."""
    n_points = len(y)
    if n_points < MIN_NONINFORMATIVE_POINTS:
        raise ImproperPosteriorError(
            f"the noninformative prior needs at least {MIN_NONINFORMATIVE_POINTS} points for a proper "
            f"posterior (8 for a predictive mean, 9 for its variance), got {n_points}"
        )
    posterior = noninformative().update(Phi, y)
    posterior.require_proper()
    return posterior


@dataclass(frozen=True)
class InformativePrior:
    """The fitted prior, the chosen regulariser and the leave-one-user-out scores of every candidate."""

    prior: NIG
    regulariser: float
    held_out_mse: dict[float, float]  # the criterion: mean LOUO predictive MSE, in units of y²
    held_out_nll: dict[float, float]  # diagnostic: mean over left-out users of −log p(y_user)


def fit_informative_prior(
    datasets: Sequence[Dataset],
    *,
    regularisers: Sequence[float] = DEFAULT_REGULARISERS,
    n_subsets: int = SELECTION_SUBSETS,
    seed: int = SELECTION_SEED,
) -> InformativePrior:
    """Empirical-Bayes prior from other users' (Phi, y) datasets; λ chosen by LOUO predictive MSE.

    Every dataset enters the evidence; those with ≥ 3 points (1 to train, 2 to test) are also held
    out in turn to score λ. ``n_subsets`` random training subsets per size n and held-out user are
    drawn once from ``seed``.
    """
    if len(datasets) < 2:
        raise ValueError(
            f"an informative prior needs datasets of at least 2 other users, got {len(datasets)}"
        )
    if not regularisers or min(regularisers) <= 0:
        raise ValueError(f"regularisers must be a non-empty list of values > 0, got {list(regularisers)}")
    if n_subsets < 1:
        raise ValueError(f"n_subsets must be ≥ 1, got {n_subsets}")
    scored = [i for i, (_, y) in enumerate(datasets) if len(y) >= _MIN_SCORED_POINTS]
    if not scored:
        raise ValueError(
            f"choosing the regulariser needs at least one user with ≥ {_MIN_SCORED_POINTS} points "
            f"(1 to train, 2 to test); the datasets have {[len(y) for _, y in datasets]}"
        )
    # work in standardised y: the optimum is equivariant (m and a carry the units, V is unit-free)
    pooled = np.concatenate([y for _, y in datasets])
    centre, spread = float(pooled.mean()), float(pooled.std()) or 1.0
    standardised = [(Phi, (y - centre) / spread) for Phi, y in datasets]
    stats = _SufficientStats.of(standardised)
    rng = np.random.default_rng(seed)
    masks = {i: _selection_masks(len(standardised[i][1]), n_subsets, rng) for i in scored}
    theta = _initial_theta(stats)
    held_out_mse: dict[float, float] = {}
    held_out_nll: dict[float, float] = {}
    fitted: dict[float, np.ndarray] = {}
    # strongest regulariser first: each fit warm-starts the next, weaker one
    for lam in sorted(regularisers, reverse=True):
        theta = fitted[lam] = _maximise(theta, stats, lam)
        mse, nll = [], []
        for left_out in scored:
            Phi, y = standardised[left_out]
            keep = np.arange(stats.n_users) != left_out
            fold = _maximise(theta, stats.subset(keep), lam, ftol=_FOLD_FTOL)
            nll.append(-_log_evidences(fold, stats.subset(~keep))[0])
            mse.append(_predictive_mse(fold, Phi, y, masks[left_out]))
        # back to original units: MSE scales with spread², log p(y) = log p(y') − N log(spread)
        held_out_mse[lam] = float(np.mean(mse)) * spread**2
        held_out_nll[lam] = float(np.mean(nll) + np.mean(stats.n[scored]) * math.log(spread))
    best = min(held_out_mse, key=held_out_mse.__getitem__)
    m, a, b, chol = _unpack(fitted[best])
    m = m * spread
    m[0] += centre  # feature 0 is the constant
    prior = NIG.from_covariance(m, chol @ chol.T, a * spread**2, b)
    return InformativePrior(
        prior, best, dict(sorted(held_out_mse.items())), dict(sorted(held_out_nll.items()))
    )


def random_train_masks(n_points: int, n_train: int, n_subsets: int, rng: np.random.Generator) -> np.ndarray:
    """(n_subsets, n_points) boolean masks, each selecting n_train points uniformly at random."""
    order = np.argsort(rng.random((n_subsets, n_points)), axis=1)
    masks = np.zeros((n_subsets, n_points), dtype=bool)
    np.put_along_axis(masks, order[:, :n_train], True, axis=1)
    return masks


def _selection_masks(n_points: int, n_subsets: int, rng: np.random.Generator) -> np.ndarray:
    """Training masks for n = 1 … n_points − 2, n_subsets each, stacked: ((n_points − 2)·n_subsets, N)."""
    return np.concatenate([random_train_masks(n_points, n, n_subsets, rng) for n in range(1, n_points - 1)])


def _predictive_mse(theta: np.ndarray, Phi: np.ndarray, y: np.ndarray, train: np.ndarray) -> float:
    """Mean over training subsets (hence over n) of the posterior-mean MSE on the untrained points."""
    m, _, _, chol = _unpack(theta)
    chol_inv = np.linalg.inv(chol)
    beta = batch_posterior_means(chol_inv.T @ chol_inv, m, Phi, y, train)
    test = ~train
    residual = (y - beta @ Phi.T) * test
    return float(np.mean(np.sum(residual**2, axis=1) / np.sum(test, axis=1)))


@dataclass(frozen=True)
class _SufficientStats:
    """Per-user ΦᵀΦ, Φᵀy, yᵀy, N: everything the evidence needs, stacked for vectorised evaluation."""

    gram: np.ndarray  # (U, 6, 6)
    phi_y: np.ndarray  # (U, 6)
    yy: np.ndarray  # (U,)
    n: np.ndarray  # (U,)

    @classmethod
    def of(cls, datasets: Sequence[Dataset]) -> _SufficientStats:
        return cls(
            np.stack([Phi.T @ Phi for Phi, _ in datasets]),
            np.stack([Phi.T @ y for Phi, y in datasets]),
            np.array([y @ y for _, y in datasets]),
            np.array([len(y) for _, y in datasets], dtype=float),
        )

    # one maximisation evaluates the evidence of the same stats tens of times: data-only terms are cached
    @functools.cached_property
    def gram_total(self) -> np.ndarray:
        return self.gram.sum(axis=0)

    @functools.cached_property
    def log_pi_terms(self) -> np.ndarray:
        return self.n / 2 * math.log(math.pi)

    @property
    def n_users(self) -> int:
        return len(self.n)

    def subset(self, mask: np.ndarray) -> _SufficientStats:
        return _SufficientStats(self.gram[mask], self.phi_y[mask], self.yy[mask], self.n[mask])


def _unpack(theta: np.ndarray) -> tuple[np.ndarray, float, float, np.ndarray]:
    chol = np.zeros((N_FEATURES, N_FEATURES))
    chol[_TRIL] = theta[N_FEATURES + 2 :]
    chol[_DIAG, _DIAG] = np.exp(theta[_LOG_DIAG])
    return theta[:N_FEATURES].copy(), math.exp(theta[N_FEATURES]), math.exp(theta[N_FEATURES + 1]), chol


def _initial_theta(stats: _SufficientStats) -> np.ndarray:
    gram = stats.gram.sum(axis=0)
    # pooled least squares with a tiny ridge: defined even if the pooled design is rank deficient
    m = np.linalg.solve(gram + 1e-6 * np.eye(N_FEATURES), stats.phi_y.sum(axis=0))
    rss = stats.yy.sum() - 2 * m @ stats.phi_y.sum(axis=0) + m @ gram @ m
    b = 4.0
    a = b * max(rss / stats.n.sum(), 1e-3)
    theta = np.zeros(_N_THETA)
    theta[:N_FEATURES] = m
    theta[N_FEATURES : N_FEATURES + 2] = math.log(a), math.log(b)
    return theta  # L = I


def _log_evidences(theta: np.ndarray, stats: _SufficientStats) -> np.ndarray:
    return _evidence_terms(theta, stats, 0.0, gradient=False)[0]


def _maximise(
    theta0: np.ndarray, stats: _SufficientStats, lam: float, *, ftol: float | None = None
) -> np.ndarray:
    result = scipy.optimize.minimize(
        _negative_objective,
        theta0,
        args=(stats, lam),
        jac=True,
        method="L-BFGS-B",
        bounds=_BOUNDS,
        options={"maxcor": _LBFGS_MEMORY} | ({} if ftol is None else {"ftol": ftol}),
    )
    return result.x


def _negative_objective(theta: np.ndarray, stats: _SufficientStats, lam: float) -> tuple[float, np.ndarray]:
    logp, penalty, grad = _evidence_terms(theta, stats, lam, gradient=True)
    return -(float(logp.sum()) - penalty), -grad


def _evidence_terms(
    theta: np.ndarray, stats: _SufficientStats, lam: float, *, gradient: bool
) -> tuple[np.ndarray, float, np.ndarray]:
    """Per-user log evidence, the penalty on V and the gradient of Σ log p − penalty w.r.t. θ.

    Uses S = I + ΦVΦᵀ only through p×p identities: S⁻¹ = I − ΦV*Φᵀ (Woodbury), |S| = |V*⁻¹||V|.
    """
    # cost per call is numpy's per-call overhead on (U, 6, 6) batches, hence the few, fused calls
    m, a, b, chol = _unpack(theta)
    chol_inv = scipy.linalg.lapack.dtrtri(chol, lower=1)[0]
    V_inv = chol_inv.T @ chol_inv
    prec_post = V_inv + stats.gram
    V_post = np.linalg.inv(prec_post)
    gram_m = stats.gram @ m
    g = stats.phi_y - gram_m  # Φᵀ(y − Φm)
    V_post_g = (V_post @ g[:, :, None])[:, :, 0]
    # (yᵀy − 2mᵀΦᵀy + mᵀΦᵀΦm) − gᵀV*g
    a_post = a + stats.yy - ((stats.phi_y + g) @ m) - (g * V_post_g).sum(axis=1)
    b_post = b + stats.n
    log_a_post = np.log(a_post)
    logdet_V = 2.0 * float(theta[_LOG_DIAG].sum())
    logdet_prec_post = np.linalg.slogdet(prec_post)[1]
    logp = (
        scipy.special.gammaln(b_post / 2)
        + (b / 2 * math.log(a) - math.lgamma(b / 2) - 0.5 * logdet_V)
        - b_post / 2 * log_a_post
        - 0.5 * logdet_prec_post
        - stats.log_pi_terms
    )
    penalty = lam * (float(V_inv.trace()) + logdet_V)
    if not gradient:
        return logp, penalty, np.empty(0)
    u = g - (stats.gram @ V_post_g[:, :, None])[:, :, 0]  # ΦᵀS⁻¹(y − Φm)
    weight = b_post / a_post
    d_m = weight @ u
    # Σ_u ΦᵀS⁻¹Φ with ΦᵀS⁻¹Φ = G − G V* G
    phi_s_phi = stats.gram_total - (stats.gram @ V_post @ stats.gram).sum(axis=0)
    d_V = 0.5 * (u.T * weight) @ u - 0.5 * phi_s_phi + lam * (V_inv @ V_inv - V_inv)
    n_users = stats.n_users
    d_log_a = n_users * b / 2 - a / 2 * float(weight.sum())
    d_log_b = (
        0.5
        * b
        * (
            float(scipy.special.digamma(b_post / 2).sum() - log_a_post.sum())
            + n_users * (math.log(a) - float(scipy.special.digamma(b / 2)))
        )
    )
    d_chol = 2.0 * d_V @ chol
    d_chol_vec = d_chol[_TRIL]
    d_chol_vec[_DIAG_IN_TRIL] *= chol[_DIAG, _DIAG]  # chain rule through L_ii = exp(θ)
    return logp, penalty, np.concatenate([d_m, [d_log_a, d_log_b], d_chol_vec])


__all__ = [
    "DEFAULT_REGULARISERS",
    "MIN_NONINFORMATIVE_POINTS",
    "SELECTION_SUBSETS",
    "Dataset",
    "ImproperPosteriorError",
    "InformativePrior",
    "fit_informative_prior",
    "noninformative",
    "noninformative_posterior",
    "random_train_masks",
]
