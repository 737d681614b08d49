"""The per-user model file the gateway loads: versioned JSON with a precomputed s*(d) table.

The gateway calls ``ScaleModel.load(path)`` once and then ``model.optimal_scale(delay_s)`` at ~10 Hz.
That call is a table lookup (uniform delay grid, ≤ 1 ms apart, nearest entry) costing about a
microsecond; outside the delay range seen in training it returns the end value with
``clamped=True`` rather than extrapolating a quadratic. The slow, complete answer (probabilities
per candidate) is ``model.optimal(delay_s)``.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from modeling.bpr import N_FEATURES, NIG, FeatureScaler, StudentT
from modeling.optimal import Candidates, OptimalScale, WPNormalisation, best_scales, direction, optimal_scale
from modeling.trials import write_text_atomic

MODEL_FORMAT = "telescale-scale-model"
MODEL_VERSION = 2  # 2: the task the trials were run on
TABLE_STEP_S = 0.001


class ModelFileError(ValueError):
    """A model file that cannot be used; the message names the file and the reason."""


class ScaleChoice(NamedTuple):
    scale: float
    clamped: bool  # True when the delay was outside the trained range and the end value was used


@dataclass(frozen=True)
class ScaleModel:
    user: str
    task: str  # the follower backend whose task the trials were run on, e.g. "cursor2d"
    metric: str
    w: float | None
    normalisation: WPNormalisation | None
    scaler: FeatureScaler
    prior: dict[str, Any]  # how the prior was chosen, for provenance; the posterior is self-contained
    posterior: NIG
    candidates: Candidates
    delay_range_s: tuple[float, float]
    n_points: int
    table_scale: tuple[float, ...]  # s* at delay_range_s[0] + i·step, i = 0 … len − 1
    _lookup: tuple[float, float, float, list[ScaleChoice], ScaleChoice, ScaleChoice] = field(
        init=False, repr=False, compare=False
    )

    def __post_init__(self) -> None:
        lo, hi = self.delay_range_s
        n = len(self.table_scale)
        inv_step = (n - 1) / (hi - lo) if n > 1 else 0.0
        choices = [ScaleChoice(s, False) for s in self.table_scale]
        below, above = ScaleChoice(self.table_scale[0], True), ScaleChoice(self.table_scale[-1], True)
        object.__setattr__(self, "_lookup", (lo, hi, inv_step, choices, below, above))

    @classmethod
    def build(
        cls,
        *,
        user: str,
        task: str,
        metric: str,
        w: float | None,
        normalisation: WPNormalisation | None,
        scaler: FeatureScaler,
        prior: dict[str, Any],
        posterior: NIG,
        candidates: Candidates,
        delay_range_s: tuple[float, float],
        n_points: int,
    ) -> ScaleModel:
        """A model with its s*(d) table computed from the posterior-mean surface."""
        posterior.require_proper()
        lo, hi = delay_range_s
        n = max(math.ceil((hi - lo) / TABLE_STEP_S), 0) + 1
        grid = np.linspace(lo, hi, n)
        table = best_scales(posterior.m, scaler, direction(metric), candidates, grid)[0]
        return cls(
            user, task, metric, w, normalisation, scaler, prior, posterior, candidates,
            (float(lo), float(hi)), n_points, tuple(float(s) for s in table),
        )  # fmt: skip

    def optimal_scale(self, delay_s: float) -> ScaleChoice:
        """s* for a measured delay: the hot path of the gateway (no allocation, no logging)."""
        lo, hi, inv_step, choices, below, above = self._lookup
        if delay_s >= lo:
            if delay_s <= hi:
                return choices[int((delay_s - lo) * inv_step + 0.5)]
            if delay_s < math.inf:
                return above
        elif delay_s > -math.inf:
            return below
        raise ValueError(f"delay_s must be a finite number of seconds, got {delay_s!r}")

    def in_range(self, delay_s: float) -> bool:
        return self.delay_range_s[0] <= delay_s <= self.delay_range_s[1]

    def predict(self, scale: float | np.ndarray, delay_s: float | np.ndarray) -> StudentT:
        """Posterior predictive of the metric (in its model units: z-units for 'wp')."""
        return self.posterior.predictive(self.scaler.features(scale, delay_s))

    def optimal(self, delay_s: float, *, n_samples: int = 4000, seed: int = 0) -> OptimalScale:
        """s* with the posterior probability that each candidate is best (or s* quantiles)."""
        return optimal_scale(
            self.posterior, self.scaler, self.metric, self.candidates, delay_s, n_samples=n_samples, seed=seed
        )

    def to_json(self) -> dict[str, Any]:
        lo, hi = self.delay_range_s
        return {
            "format": MODEL_FORMAT,
            "version": MODEL_VERSION,
            "user": self.user,
            "task": self.task,
            "metric": self.metric,
            "w": self.w,
            "normalisation": None if self.normalisation is None else self.normalisation.to_json(),
            "feature_scaling": self.scaler.to_json(),
            "prior": self.prior,
            "posterior": nig_to_json(self.posterior),
            "candidates": self.candidates.to_json(),
            "delay_range_s": [lo, hi],
            "n_points": self.n_points,
            "table": {
                "latency_s": np.linspace(lo, hi, len(self.table_scale)).tolist(),
                "scale": list(self.table_scale),
            },
        }

    def save(self, path: str | os.PathLike[str]) -> None:
        write_text_atomic(Path(path), json.dumps(self.to_json(), indent=1) + "\n")

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> ScaleModel:
        """Read and validate a model file; raises ``ModelFileError`` naming the file and the problem."""
        path = Path(path)
        try:
            obj = json.loads(path.read_text())
        except FileNotFoundError:
            raise ModelFileError(f"{path}: no such model file") from None
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise ModelFileError(f"{path}: not a readable JSON model file ({exc})") from None
        if not isinstance(obj, dict) or obj.get("format") != MODEL_FORMAT:
            raise ModelFileError(f'{path}: not a Telescale scale model (expected "format": {MODEL_FORMAT!r})')
        if obj.get("version") != MODEL_VERSION:
            raise ModelFileError(
                f"{path}: model file version {obj.get('version')!r}, this Telescale reads version "
                f"{MODEL_VERSION}; refit it with 'telescale fit'"
            )
        try:
            return cls._from_json(obj)
        except KeyError as exc:
            raise ModelFileError(f"{path}: malformed model file (missing field {exc})") from None
        except (TypeError, ValueError, IndexError) as exc:
            raise ModelFileError(f"{path}: malformed model file ({exc})") from None

    @classmethod
    def _from_json(cls, obj: dict[str, Any]) -> ScaleModel:
        metric = str(obj["metric"])
        direction(metric)
        posterior = nig_from_json(obj["posterior"], what="posterior")
        posterior.require_proper()
        lo, hi = (float(v) for v in obj["delay_range_s"])
        table_delay = np.asarray(obj["table"]["latency_s"], dtype=float)
        table_scale = np.asarray(obj["table"]["scale"], dtype=float)
        if table_delay.ndim != 1 or table_delay.shape != table_scale.shape or len(table_delay) == 0:
            raise ValueError("table latency_s and scale must be non-empty lists of one length")
        if not (np.all(np.isfinite(table_delay)) and np.all(np.isfinite(table_scale)) and lo <= hi):
            raise ValueError("table and delay_range_s must be finite, with lo <= hi")
        if not np.allclose(table_delay, np.linspace(lo, hi, len(table_delay)), rtol=0, atol=1e-9):
            raise ValueError("table latency_s must be the uniform grid from delay_range_s[0] to [1]")
        normalisation = obj["normalisation"]
        w = obj["w"]
        return cls(
            user=str(obj["user"]),
            task=str(obj["task"]),
            metric=metric,
            w=None if w is None else float(w),
            normalisation=None if normalisation is None else WPNormalisation.from_json(normalisation),
            scaler=FeatureScaler.from_json(obj["feature_scaling"]),
            prior=dict(obj["prior"]),
            posterior=posterior,
            candidates=Candidates.from_json(obj["candidates"]),
            delay_range_s=(lo, hi),
            n_points=int(obj["n_points"]),
            table_scale=tuple(float(s) for s in table_scale),
        )


def nig_to_json(nig: NIG) -> dict[str, Any]:
    """An NIG as the JSON of model and population prior files: m, V (not the precision), a, b."""
    return {"m": nig.m.tolist(), "V": nig.V.tolist(), "a": nig.a, "b": nig.b}


def nig_from_json(obj: dict[str, Any], *, what: str) -> NIG:
    """The NIG ``nig_to_json`` wrote; ``ValueError``s name it as ``what`` ("posterior", "prior")."""
    m = np.asarray(obj["m"], dtype=float)
    V = np.asarray(obj["V"], dtype=float)
    if m.shape != (N_FEATURES,) or V.shape != (N_FEATURES, N_FEATURES) or not np.allclose(V, V.T):
        raise ValueError(f"{what} needs m of length {N_FEATURES} and a symmetric {N_FEATURES}×{N_FEATURES} V")
    if not (np.all(np.isfinite(m)) and np.all(np.isfinite(V))):
        raise ValueError(f"{what} m and V must be finite")
    return NIG.from_covariance(m, V, float(obj["a"]), float(obj["b"]))
