"""Optimal scale s*(d) from a fitted BPR posterior, with its uncertainty; metric definitions.

s*(d) is the argmax of the predicted surface φ(s, d)ᵀm* for throughput and weighted performance and
the argmin for error metrics (ERRATA), over a discrete grid of scales or a continuous interval. On
an interval the surface is a quadratic in the scale feature (s, or log s) for fixed d, so the
optimum is the clipped vertex or an end point: exact, no search. The uncertainty comes from
posterior draws of β (fixed seed): the probability that each grid scale is best, or quantiles of
s* on an interval.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import pandas as pd

from modeling.bpr import NIG, FeatureScaler

WP = "wp"
_MAXIMISED = frozenset({"throughput", "throughput_nominal", WP})
_MINIMISED = frozenset({"total_error", "osd", "target_error", "movement_time_s", "clutches"})
METRICS: tuple[str, ...] = tuple(sorted(_MAXIMISED | _MINIMISED))
DEFAULT_SAMPLES = 4000
DEFAULT_SEED = 0


def direction(metric: str) -> int:
    """+1 if larger is better, −1 if smaller is better."""
    if metric in _MAXIMISED:
        return 1
    if metric in _MINIMISED:
        return -1
    raise ValueError(f"unknown metric {metric!r}; choose one of {', '.join(METRICS)}")


@dataclass(frozen=True)
class WPNormalisation:
    """z-score constants of throughput and total error, pooled over the training users' trials."""

    throughput_mean: float
    throughput_sd: float
    total_error_mean: float
    total_error_sd: float

    @classmethod
    def pooled(cls, frame: pd.DataFrame) -> WPNormalisation:
        tp, err = frame["throughput"].to_numpy(float), frame["total_error"].to_numpy(float)
        if len(tp) < 2 or tp.std() == 0 or err.std() == 0:
            raise ValueError("weighted performance needs at least 2 trials with varying throughput and error")
        return cls(float(tp.mean()), float(tp.std()), float(err.mean()), float(err.std()))

    def to_json(self) -> dict[str, float]:
        return dict(self.__dict__)

    @classmethod
    def from_json(cls, obj: dict[str, float]) -> WPNormalisation:
        return cls(**{key: float(obj[key]) for key in cls.__dataclass_fields__})


def weighted_performance(frame: pd.DataFrame, w: float, norm: WPNormalisation) -> np.ndarray:
    """WP = (1 − w)·z(TP) − w·z(OSD + ΔD): both terms unit-free, so w is a real trade-off."""
    if not 0.0 <= w <= 1.0:
        raise ValueError(f"w must be in [0, 1], got {w}")
    z_tp = (frame["throughput"].to_numpy(float) - norm.throughput_mean) / norm.throughput_sd
    z_err = (frame["total_error"].to_numpy(float) - norm.total_error_mean) / norm.total_error_sd
    return (1.0 - w) * z_tp - w * z_err


def metric_values(frame: pd.DataFrame, metric: str, *, w: float, norm: WPNormalisation | None) -> np.ndarray:
    direction(metric)
    if metric == WP:
        if norm is None:
            raise ValueError("metric 'wp' needs a WPNormalisation")
        return weighted_performance(frame, w, norm)
    return frame[metric].to_numpy(float)


def design(
    frame: pd.DataFrame, scaler: FeatureScaler, metric: str, *, w: float, norm: WPNormalisation | None
) -> tuple[np.ndarray, np.ndarray]:
    """(Φ, y) of trials-table rows: the features of their (scale, latency) and their metric values."""
    y = metric_values(frame, metric, w=w, norm=norm)
    return scaler.features(frame["scale"].to_numpy(float), frame["latency_s"].to_numpy(float)), y


@dataclass(frozen=True)
class Candidates:
    """Where s* is searched: a discrete grid of scales, or a closed interval."""

    scales: tuple[float, ...] | None = None
    interval: tuple[float, float] | None = None

    def __post_init__(self) -> None:
        if (self.scales is None) == (self.interval is None):
            raise ValueError("Candidates needs exactly one of scales= or interval=")
        if self.scales is not None and (
            len(self.scales) == 0 or list(self.scales) != sorted(set(self.scales))
        ):
            raise ValueError(f"candidate scales must be distinct and ascending, got {self.scales}")
        if self.interval is not None and not self.interval[0] < self.interval[1]:
            raise ValueError(f"candidate interval needs lo < hi, got {self.interval}")

    @classmethod
    def grid(cls, scales: Sequence[float]) -> Candidates:
        return cls(scales=tuple(sorted({float(s) for s in scales})))

    def to_json(self) -> dict[str, object]:
        if self.scales is not None:
            return {"kind": "grid", "scales": list(self.scales)}
        return {"kind": "interval", "range": list(self.interval or ())}

    @classmethod
    def from_json(cls, obj: dict[str, object]) -> Candidates:
        if obj["kind"] == "grid":
            return cls.grid(obj["scales"])  # type: ignore[arg-type]
        if obj["kind"] == "interval":
            lo, hi = obj["range"]  # type: ignore[misc]
            return cls(interval=(float(lo), float(hi)))
        raise ValueError(f"candidates kind must be 'grid' or 'interval', got {obj['kind']!r}")


def best_scales(
    beta: np.ndarray, scaler: FeatureScaler, sign: int, candidates: Candidates, delay_s: np.ndarray
) -> np.ndarray:
    """s* for every coefficient row of beta (K, 6) and every delay (D,): shape (K, D)."""
    beta = np.atleast_2d(beta)
    delay_s = np.atleast_1d(np.asarray(delay_s, float))
    if candidates.scales is not None:
        grid = np.asarray(candidates.scales)
        index = _grid_best_index(beta, scaler, sign, grid, delay_s)
        return grid[index]
    d = scaler.scaled_delay(delay_s)
    lo, hi = scaler.scaled_scale(np.asarray(candidates.interval))
    # for fixed d, sign·μ(s) = sign·(c1·s + c2·s²) + const in scaled coordinates (s itself or log(s):
    # either map is monotone, so the clipped vertex there, unscaled, is the optimum on the interval)
    c1 = sign * (beta[:, 1:2] + beta[:, 4:5] * d)
    c2 = np.broadcast_to(sign * beta[:, 3:4], c1.shape)
    with np.errstate(divide="ignore", invalid="ignore"):
        vertex = np.where(c2 < 0, -c1 / (2 * c2), lo)
    options = np.stack([np.full_like(c1, lo), np.full_like(c1, hi), np.clip(vertex, lo, hi)])
    value = c1 * options + c2 * options**2
    best = np.take_along_axis(options, np.argmax(value, axis=0)[None], axis=0)[0]
    return scaler.unscale_scale(best)


def _grid_best_index(
    beta: np.ndarray, scaler: FeatureScaler, sign: int, grid: np.ndarray, delay_s: np.ndarray
) -> np.ndarray:
    phi = scaler.features(grid[None, :], delay_s[:, None])  # (D, S, 6)
    means = np.einsum("dsf,kf->kds", phi, beta)
    return np.argmax(sign * means, axis=2)


@dataclass(frozen=True)
class OptimalScale:
    """s* at one delay from the posterior-mean surface, and how sure the posterior is about it."""

    delay_s: float
    scale: float
    predicted: dict[float, float]  # grid: predicted mean (location) per candidate; interval: at s*
    probabilities: dict[float, float] | None  # grid only: P(candidate is best | data)
    quantiles: dict[float, float] | None  # interval only: 5/50/95 % posterior quantiles of s*

    def to_json(self) -> dict[str, object]:
        return {
            "latency_s": self.delay_s,
            "scale": self.scale,
            "predicted": [{"scale": s, "mean": m} for s, m in self.predicted.items()],
            "probabilities": None
            if self.probabilities is None
            else [{"scale": s, "p_best": p} for s, p in self.probabilities.items()],
            "quantiles": None if self.quantiles is None else {str(q): v for q, v in self.quantiles.items()},
        }


def optimal_scale(
    posterior: NIG,
    scaler: FeatureScaler,
    metric: str,
    candidates: Candidates,
    delay_s: float,
    *,
    n_samples: int = DEFAULT_SAMPLES,
    seed: int = DEFAULT_SEED,
) -> OptimalScale:
    sign = direction(metric)
    scale = float(best_scales(posterior.m, scaler, sign, candidates, np.array([delay_s]))[0, 0])
    beta, _ = posterior.sample(n_samples, np.random.default_rng(seed))
    if candidates.scales is not None:
        grid = np.asarray(candidates.scales)
        means = scaler.features(grid, delay_s) @ posterior.m
        wins = np.bincount(
            _grid_best_index(beta, scaler, sign, grid, np.array([delay_s]))[:, 0], minlength=len(grid)
        )
        return OptimalScale(
            delay_s,
            scale,
            {float(s): float(v) for s, v in zip(grid, means, strict=True)},
            {float(s): float(c) / n_samples for s, c in zip(grid, wins, strict=True)},
            None,
        )
    draws = best_scales(beta, scaler, sign, candidates, np.array([delay_s]))[:, 0]
    predicted = float(scaler.features(scale, delay_s) @ posterior.m)
    quantiles = {q: float(np.quantile(draws, q)) for q in (0.05, 0.5, 0.95)}
    return OptimalScale(delay_s, scale, {scale: predicted}, None, quantiles)
