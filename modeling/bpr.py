"""Bayesian polynomial regression with the conjugate Normal-Inverse-Gamma prior (ERRATA.md, corrected).

Model, with φ(s, d) = [1, s, d, s², s·d, d²] on inputs scaled to [−1, 1] (s: the scale, or its log)::

    y | β, σ² ~ N(Φβ, σ² I),   β | σ² ~ N(m, σ² V),   1/σ² ~ Gamma(shape b/2, rate a/2)

A distribution is stored with the *precision* V⁻¹ rather than V, so the noninformative prior (V⁻¹ = 0)
is an ordinary value and updating is a sum: sequential updates equal one batch update exactly.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property
from typing import Any, Literal, get_args

import numpy as np
import scipy.linalg
import scipy.special
import scipy.stats

N_FEATURES = 6
_RANK_TOL = 1e-8
FEATURE_NAMES: tuple[str, ...] = ("1", "s", "d", "s^2", "s*d", "d^2")
ScaleFeature = Literal["linear", "log"]
SCALE_FEATURES: tuple[str, ...] = get_args(ScaleFeature)


class ImproperPosteriorError(ValueError):
    """The requested quantity does not exist for this prior and data (e.g. too few points)."""


@dataclass(frozen=True)
class FeatureScaler:
    """Affine map of (scale, delay) onto [−1, 1]², fixed once from the training design.

    The fitted surface is the same with or without it; the Gram matrix is far better conditioned
    (raw delays near 0 make s², s·d and d² nearly collinear with 1). ``scale_feature`` "linear" (the
    paper) maps the scale itself; "log" maps log(scale), so the surface is a quadratic in log(s):
    the studied scales (0.1 … 1.0) are roughly log-spaced, and a performance peak at a small scale
    is narrow in s but not in log(s).
    """

    scale_range: tuple[float, float]
    delay_range_s: tuple[float, float]
    scale_feature: ScaleFeature = "linear"

    def __post_init__(self) -> None:
        for name, (lo, hi) in (("scale_range", self.scale_range), ("delay_range_s", self.delay_range_s)):
            if not (math.isfinite(lo) and math.isfinite(hi) and hi > lo):
                raise ValueError(
                    f"FeatureScaler.{name} must be finite with hi > lo (need at least two distinct values), "
                    f"got ({lo}, {hi})"
                )
        if self.scale_feature not in SCALE_FEATURES:
            raise ValueError(
                f"scale feature must be one of {', '.join(SCALE_FEATURES)}, got {self.scale_feature!r}"
            )
        if self.scale_feature == "log" and self.scale_range[0] <= 0:
            raise ValueError(f"the log scale feature needs scales > 0, got scale_range {self.scale_range}")

    @classmethod
    def from_data(
        cls, scale: np.ndarray, delay_s: np.ndarray, scale_feature: ScaleFeature = "linear"
    ) -> FeatureScaler:
        return cls(
            (float(np.min(scale)), float(np.max(scale))),
            (float(np.min(delay_s)), float(np.max(delay_s))),
            scale_feature,
        )

    def scaled_scale(self, scale: np.ndarray | float) -> np.ndarray:
        """The scale feature in [−1, 1] over scale_range (linear in s, or in log(s))."""
        scale = np.asarray(scale, dtype=float)
        lo, hi = self.scale_range
        if self.scale_feature == "log":
            if np.any(scale <= 0):
                raise ValueError("the log scale feature needs scales > 0")
            scale, lo, hi = np.log(scale), math.log(lo), math.log(hi)
        return (2.0 * scale - (lo + hi)) / (hi - lo)

    def scaled_delay(self, delay_s: np.ndarray | float) -> np.ndarray:
        lo, hi = self.delay_range_s
        return (2.0 * np.asarray(delay_s, dtype=float) - (lo + hi)) / (hi - lo)

    def scaled(self, scale: np.ndarray | float, delay_s: np.ndarray | float) -> tuple[np.ndarray, np.ndarray]:
        return self.scaled_scale(scale), self.scaled_delay(delay_s)

    def unscale_scale(self, s_scaled: np.ndarray | float) -> np.ndarray:
        """The inverse of ``scaled_scale``."""
        lo, hi = self.scale_range
        if self.scale_feature == "log":
            lo, hi = math.log(lo), math.log(hi)
        unscaled = (np.asarray(s_scaled, dtype=float) * (hi - lo) + (lo + hi)) / 2.0
        return np.exp(unscaled) if self.scale_feature == "log" else unscaled

    def features(self, scale: np.ndarray | float, delay_s: np.ndarray | float) -> np.ndarray:
        """Design matrix, shape (..., 6), for broadcastable scale and delay arrays."""
        s, d = np.broadcast_arrays(*self.scaled(scale, delay_s))
        return np.stack([np.ones_like(s), s, d, s * s, s * d, d * d], axis=-1)

    def to_json(self) -> dict[str, Any]:
        obj: dict[str, Any] = {"scale": list(self.scale_range), "latency_s": list(self.delay_range_s)}
        if self.scale_feature != "linear":
            # linear is written as before (no key), so files from before the option are unchanged
            obj["scale_feature"] = self.scale_feature
        return obj

    @classmethod
    def from_json(cls, obj: dict[str, Any]) -> FeatureScaler:
        """Without a ``scale_feature`` key (every file from before the option) the feature is linear."""
        return cls(
            (float(obj["scale"][0]), float(obj["scale"][1])),
            (float(obj["latency_s"][0]), float(obj["latency_s"][1])),
            obj.get("scale_feature", "linear"),
        )


@dataclass(frozen=True)
class StudentT:
    """Independent Student-t marginals: loc, scale (arrays of one shape) and one dof."""

    loc: np.ndarray
    scale: np.ndarray
    dof: float

    @property
    def mean(self) -> np.ndarray:
        if self.dof <= 1:
            raise ImproperPosteriorError(f"the predictive mean needs dof > 1, got dof = {self.dof:g}")
        return self.loc

    @property
    def variance(self) -> np.ndarray:
        if self.dof <= 2:
            raise ImproperPosteriorError(f"the predictive variance needs dof > 2, got dof = {self.dof:g}")
        return self.scale**2 * self.dof / (self.dof - 2.0)

    def logpdf(self, y: np.ndarray | float) -> np.ndarray:
        return scipy.stats.t.logpdf(y, df=self.dof, loc=self.loc, scale=self.scale)

    def interval(self, level: float = 0.95) -> tuple[np.ndarray, np.ndarray]:
        if not 0.0 < level < 1.0:
            raise ValueError(f"interval level must be in (0, 1), got {level}")
        half = scipy.stats.t.ppf(0.5 + level / 2.0, df=self.dof) * self.scale
        return self.loc - half, self.loc + half


@dataclass(frozen=True)
class NIG:
    """Normal-Inverse-Gamma distribution: mean m, precision V⁻¹, rate parameter a, shape parameter b."""

    m: np.ndarray
    precision: np.ndarray
    a: float
    b: float

    @classmethod
    def from_covariance(cls, m: np.ndarray, V: np.ndarray, a: float, b: float) -> NIG:
        return cls(np.asarray(m, float), _spd_inverse(np.asarray(V, float), "V"), float(a), float(b))

    @property
    def is_proper(self) -> bool:
        return self.a > 0 and self.b > 0 and _is_positive_definite(self.precision)

    @cached_property
    def V(self) -> np.ndarray:
        if not _is_positive_definite(self.precision):
            raise ImproperPosteriorError("V is undefined: the precision matrix V⁻¹ is singular")
        return _spd_inverse(self.precision, "V⁻¹")

    def require_proper(self) -> None:
        """Raise ``ImproperPosteriorError`` naming the failed condition unless this is a proper NIG."""
        if not _is_positive_definite(self.precision):
            raise ImproperPosteriorError(
                "the design cannot identify the model: the 6 quadratic features of (scale, latency) "
                "are linearly dependent (need at least 3 distinct scales, 3 distinct latencies and "
                "6 points in general position)"
            )
        if self.b <= 0:
            raise ImproperPosteriorError(f"the shape b = {self.b:g} must be > 0 (too few points)")
        if self.a <= 0:
            raise ImproperPosteriorError(f"the rate a = {self.a:g} must be > 0 (the data fit exactly)")

    def update(self, Phi: np.ndarray, y: np.ndarray) -> NIG:
        """Posterior after observing y at design rows Phi (prior × likelihood)."""
        Phi, y = _check_design(Phi, y)
        precision = self.precision + Phi.T @ Phi
        try:
            m_post = np.linalg.solve(precision, self.precision @ self.m + Phi.T @ y)
        except np.linalg.LinAlgError:
            raise ImproperPosteriorError(
                "the design cannot identify the model: V⁻¹ + ΦᵀΦ is singular (too few distinct "
                "(scale, latency) points for a quadratic surface)"
            ) from None
        resid = y - Phi @ m_post
        shift = m_post - self.m
        # the stable form of a* (ERRATA): no cancellation between yᵀy and m*ᵀ(V*)⁻¹m*
        a_post = self.a + float(resid @ resid) + float(shift @ self.precision @ shift)
        return NIG(m_post, precision, a_post, self.b + len(y))

    def predictive(self, Phi: np.ndarray) -> StudentT:
        """Posterior predictive of a new observation at each row of Phi (ERRATA: Student-t, dof b*)."""
        self.require_proper()
        Phi = np.asarray(Phi, dtype=float)
        chol = np.linalg.cholesky(self.precision)
        # φᵀ V φ with V = (LLᵀ)⁻¹ is ‖L⁻¹φ‖²
        z = scipy.linalg.solve_triangular(chol, Phi.reshape(-1, N_FEATURES).T, lower=True)
        quad = np.sum(z * z, axis=0).reshape(Phi.shape[:-1])
        scale = np.sqrt(self.a / self.b * (1.0 + quad))
        return StudentT(Phi @ self.m, scale, self.b)

    def sample(self, n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """n draws of (β, σ²): shapes (n, 6) and (n,)."""
        self.require_proper()
        sigma2 = 1.0 / rng.gamma(shape=self.b / 2.0, scale=2.0 / self.a, size=n)
        chol = np.linalg.cholesky(self.precision)
        # β − m = σ L⁻ᵀ z has covariance σ² (LLᵀ)⁻¹ = σ² V
        z = rng.standard_normal((N_FEATURES, n))
        beta = self.m + (scipy.linalg.solve_triangular(chol.T, z, lower=False) * np.sqrt(sigma2)).T
        return beta, sigma2


def log_evidence(prior: NIG, Phi: np.ndarray, y: np.ndarray) -> float:
    """log p(y) under a proper prior (ERRATA); undefined, so an error, for an improper one."""
    if not prior.is_proper:
        raise ImproperPosteriorError(
            "the log evidence is undefined under an improper prior (e.g. the noninformative one)"
        )
    post = prior.update(Phi, y)
    _, logdet_prec_post = np.linalg.slogdet(post.precision)
    _, logdet_prec = np.linalg.slogdet(prior.precision)
    return float(
        scipy.special.gammaln(post.b / 2.0)
        - scipy.special.gammaln(prior.b / 2.0)
        + prior.b / 2.0 * math.log(prior.a)
        - post.b / 2.0 * math.log(post.a)
        - 0.5 * logdet_prec_post
        + 0.5 * logdet_prec
        - len(y) / 2.0 * math.log(math.pi)
    )


def batch_posterior_means(
    precision: np.ndarray, m: np.ndarray, Phi: np.ndarray, y: np.ndarray, train: np.ndarray
) -> np.ndarray:
    """Posterior means m* (R, 6) after observing the rows of (Phi, y) selected by each of R masks.

    m* = (V⁻¹ + ΦₜᵀΦₜ)⁻¹ (V⁻¹m + Φₜᵀyₜ) depends on the prior only through (m, V⁻¹), so a, b are not
    needed. All R 6×6 systems are solved as one batch; rows whose V⁻¹ + ΦₜᵀΦₜ is numerically
    singular (the noninformative prior on a rank-deficient subset) are NaN.
    """
    weights = np.asarray(train, dtype=float)
    # one (R, N) @ (N, 36) product: ~20× faster than the equivalent einsum over r, n, i, j
    outer = (Phi[:, :, None] * Phi[:, None, :]).reshape(len(Phi), N_FEATURES * N_FEATURES)
    prec_post = precision + (weights @ outer).reshape(-1, N_FEATURES, N_FEATURES)
    rhs = precision @ m + (weights * y) @ Phi
    # λ_min(V⁻¹ + A) ≥ λ_min(V⁻¹) and λ_max(V⁻¹ + A) ≤ λ_max(V⁻¹) + tr A for A = ΦₜᵀΦₜ ⪰ 0: a prior this
    # well conditioned leaves no row singular, and the R eigendecompositions (most of the cost) are skipped
    prior_eig = np.linalg.eigvalsh(precision)
    if prior_eig[0] > 2 * _RANK_TOL * (prior_eig[-1] + (weights @ np.sum(Phi**2, axis=1)).max()):
        singular = np.zeros(len(prec_post), dtype=bool)
    else:
        eig = np.linalg.eigvalsh(prec_post)
        singular = eig[:, 0] <= _RANK_TOL * eig[:, -1]
    prec_post[singular] = np.eye(N_FEATURES)  # placeholder so the batch solve runs; result masked below
    beta = np.linalg.solve(prec_post, rhs[:, :, None])[:, :, 0]
    beta[singular] = np.nan
    return beta


def _check_design(Phi: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    Phi = np.asarray(Phi, dtype=float)
    y = np.asarray(y, dtype=float)
    if Phi.ndim != 2 or Phi.shape[1] != N_FEATURES or y.shape != (Phi.shape[0],):
        raise ValueError(
            f"need Phi of shape (N, {N_FEATURES}) and y of shape (N,), got {Phi.shape}, {y.shape}"
        )
    if not (np.all(np.isfinite(Phi)) and np.all(np.isfinite(y))):
        raise ValueError("Phi and y must be finite")
    return Phi, y


def _is_positive_definite(matrix: np.ndarray) -> bool:
    try:
        chol = np.linalg.cholesky(matrix)
    except np.linalg.LinAlgError:
        return False
    # a Cholesky factor with a tiny pivot is numerically singular: treat as not identified
    diag = np.diag(chol)
    return bool(diag.min() > 1e-7 * max(diag.max(), 1.0))


def _spd_inverse(matrix: np.ndarray, name: str) -> np.ndarray:
    try:
        chol = scipy.linalg.cho_factor(matrix, lower=True)
    except np.linalg.LinAlgError:
        raise ImproperPosteriorError(f"{name} is not positive definite") from None
    inv = scipy.linalg.cho_solve(chol, np.eye(len(matrix)))
    return (inv + inv.T) / 2.0
