"""Fast calibration (``--plan adaptive --budget N``): each next trial chosen to learn s*(d) fastest.

The plan starts from the population prior and, after every measured trial, runs the cell of its
grid with the largest *knowledge gradient* for s*(d) summed over the grid's delays: the expected
improvement, in the metric, of the optimum the model would pick after seeing that one more trial,
Σ_d E_y[max_s μ′(s, d)] − Σ_d max_s μ(s, d), with μ the posterior-mean surface now and μ′ after
observing y at the cell. Equivalently it is the cell that most reduces the expected regret of
running the model's s*(d) instead of the participant's true best scale, so trials go where the
posterior is unsure *which* scale wins and where getting it wrong costs performance; near-ties
that cost nothing (0.1 against 0.15 with equal throughput) are not worth a trial.

In the conjugate model this is exact and cheap: after y at features x, the posterior mean moves
along one direction, m′ = m + k·T with k = V x √(a/b) / √(1 + xᵀVx) and T ~ Student-t(b) (the
predictive of y, standardised), so every μ′(s, d) is a line in T and E[max of lines] has a closed
form over the pieces of their upper envelope. No sampling, so a decision is deterministic given
the rows; exact ties (e.g. a posterior so sure that no trial can change s*) go to the cell first
in an order drawn from the plan's seed and the trial count.

The plan chooses among the cells run least so far: with a budget of the grid's size it is an
order of the paper's grid, most informative first, and its last trial completes the full grid.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from functools import cached_property
from typing import TYPE_CHECKING, Any

import numpy as np
import pandas as pd
import scipy.linalg
import scipy.special
import scipy.stats

from modeling.bpr import N_FEATURES, NIG, FeatureScaler
from modeling.optimal import WP, WPNormalisation, design, direction
from modeling.plans import DEFAULT_PRACTICE, BudgetPlan, Cell, Row, paper_grid, row_cell

if TYPE_CHECKING:
    from modeling.population import PopulationPrior

CRITERION = "knowledge gradient of s*(d), summed over the grid's delays (exact, conjugate model)"
# gains this close to the best count as a tie: a posterior certain of s* gives gains of ~1e-300
_TIE_RELATIVE = 1e-9


@dataclass(frozen=True)
class AdaptivePlan(BudgetPlan):
    """A plan that picks each measured trial's cell from the posterior; ``budget`` trials in all."""

    prior: NIG
    scaler: FeatureScaler
    metric: str
    w: float | None
    normalisation: WPNormalisation | None
    grid: tuple[Cell, ...]  # the cells it may run; each runs once before any runs twice
    budget: int
    seed: int
    practice: tuple[Cell, ...] = ()
    name: str = "adaptive"

    def __post_init__(self) -> None:
        direction(self.metric)
        if self.metric == WP and (self.w is None or self.normalisation is None):
            raise ValueError("an adaptive plan for metric 'wp' needs w and a WPNormalisation")
        if self.budget < 1:
            raise ValueError(f"an adaptive plan's budget must be ≥ 1 trial, got {self.budget}")
        if not self.grid or len(set(self.grid)) != len(self.grid):
            raise ValueError("an adaptive plan needs a non-empty grid of distinct cells")
        # the criterion integrates over the predictive of the next trial: its mean must exist
        if not (self.prior.is_proper and self.prior.b > 1):
            raise ValueError(
                "an adaptive plan needs a proper prior with shape b > 1 (a population prior), got "
                f"b = {self.prior.b:g}{'' if self.prior.is_proper else ' and a singular precision'}"
            )

    @classmethod
    def from_population(
        cls,
        population: PopulationPrior,
        *,
        budget: int,
        seed: int,
        practice: Sequence[Cell] = DEFAULT_PRACTICE,
        grid: Sequence[Cell] | None = None,
    ) -> AdaptivePlan:
        """The plan that starts from a population prior (its metric, w, normalisation and scaling)."""
        return cls(
            prior=population.prior,
            scaler=population.scaler,
            metric=population.metric,
            w=population.w,
            normalisation=population.normalisation,
            grid=tuple(paper_grid() if grid is None else grid),
            budget=budget,
            seed=seed,
            practice=tuple(practice),
        )

    def choose(self, measured: Sequence[Row]) -> Cell:
        gains = self.expected_gains(self.posterior(measured))
        # the least-run cells only: every cell once before any runs twice, as in the paper's one
        # trial per cell. The knowledge gradient alone keeps returning to the few corner cells that
        # pin a quadratic best; a participant's surface is only roughly quadratic, and the quadratic
        # fitted to those corners is not the one fitted to the full grid.
        visits = self._visits(measured)
        gains = np.where(visits == visits.min(), gains, -np.inf)
        return self.grid[self._first_best(gains, len(measured))]

    def design(self, measured: Sequence[Row]) -> tuple[np.ndarray, np.ndarray]:
        """(Φ, y) of trials-table rows, in the plan's feature scaling and metric."""
        if not measured:
            return np.empty((0, N_FEATURES)), np.empty(0)
        frame = pd.DataFrame(list(measured))
        return design(frame, self.scaler, self.metric, w=self.w or 0.0, norm=self.normalisation)

    def posterior(self, measured: Sequence[Row]) -> NIG:
        """The participant's posterior after the measured rows (the prior when there are none)."""
        return self.prior.update(*self.design(measured)) if measured else self.prior

    def expected_gains(self, posterior: NIG) -> np.ndarray:
        """Knowledge gradient of each grid cell (≥ 0, in metric units summed over the delays)."""
        sign = direction(self.metric)
        chol = np.linalg.cholesky(posterior.precision)
        V_x = scipy.linalg.cho_solve((chol, True), self._cell_features.T)  # (6, C)
        x_V_x = np.sum(self._cell_features.T * V_x, axis=0)
        step = V_x * math.sqrt(posterior.a / posterior.b) / np.sqrt(1.0 + x_V_x)  # m′ − m per unit T
        n_delays, n_scales = self._evaluation_shape
        intercept = sign * (self._evaluation_features @ posterior.m).reshape(n_delays, n_scales)
        slope = sign * (self._evaluation_features @ step).T.reshape(-1, n_delays, n_scales)
        gain = expected_max_of_lines(np.broadcast_to(intercept, slope.shape), slope, posterior.b)
        return np.maximum(gain - intercept.max(axis=-1), 0.0).sum(axis=-1)

    def to_json(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "seed": self.seed,
            "budget": self.budget,
            "practice": [c.to_json() for c in self.practice],
            "grid": [c.to_json() for c in self.grid],
            "criterion": CRITERION,
            "metric": self.metric,
            "w": self.w,
            "normalisation": None if self.normalisation is None else self.normalisation.to_json(),
            "scaler": self.scaler.to_json(),
            # the precision, not V: JSON floats round-trip exactly, so a resumed plan decides bit
            # for bit as the original did (inverting V back would not)
            "prior": {
                "m": self.prior.m.tolist(),
                "precision": self.prior.precision.tolist(),
                "a": self.prior.a,
                "b": self.prior.b,
            },
        }

    @classmethod
    def from_json(cls, obj: dict[str, Any]) -> AdaptivePlan:
        """The plan ``to_json`` wrote (a resumed study rebuilds its plan from ``study.json``)."""
        prior = obj["prior"]
        return cls(
            prior=NIG(
                np.asarray(prior["m"], float),
                np.asarray(prior["precision"], float),
                float(prior["a"]),
                float(prior["b"]),
            ),
            scaler=FeatureScaler.from_json(obj["scaler"]),
            metric=str(obj["metric"]),
            w=None if obj["w"] is None else float(obj["w"]),
            normalisation=None
            if obj["normalisation"] is None
            else WPNormalisation.from_json(obj["normalisation"]),
            grid=tuple(Cell.from_json(c) for c in obj["grid"]),
            budget=int(obj["budget"]),
            seed=int(obj["seed"]),
            practice=tuple(Cell.from_json(c) for c in obj["practice"]),
            name=str(obj["name"]),
        )

    @cached_property
    def _cell_features(self) -> np.ndarray:
        return self.scaler.features(
            np.array([c.scale for c in self.grid]), np.array([c.latency_s for c in self.grid])
        )

    @cached_property
    def _evaluation_shape(self) -> tuple[int, int]:
        return len(self._delays_s), len(self._scales)

    @cached_property
    def _evaluation_features(self) -> np.ndarray:
        """Features of every (delay, scale) pair of the grid's values, delay-major: where s* is judged."""
        return self.scaler.features(self._scales[None, :], self._delays_s[:, None]).reshape(-1, N_FEATURES)

    @cached_property
    def _delays_s(self) -> np.ndarray:
        return np.array(sorted({c.latency_s for c in self.grid}))

    @cached_property
    def _scales(self) -> np.ndarray:
        return np.array(sorted({c.scale for c in self.grid}))

    def _visits(self, measured: Sequence[Row]) -> np.ndarray:
        """How many of the measured rows ran each grid cell (by the cell planned, not the one measured)."""
        index = {cell: i for i, cell in enumerate(self.grid)}
        visits = np.zeros(len(self.grid), dtype=int)
        for row in measured:
            i = index.get(row_cell(row))
            if i is not None:
                visits[i] += 1
        return visits

    def _first_best(self, gains: np.ndarray, n_measured: int) -> int:
        best = float(gains.max())
        tied = np.flatnonzero(np.isfinite(gains) & (gains >= best - _TIE_RELATIVE * abs(best)))
        rank = np.random.default_rng([self.seed, n_measured]).permutation(len(gains))
        return int(tied[np.argmin(rank[tied])])


def expected_max_of_lines(intercept: np.ndarray, slope: np.ndarray, dof: float) -> np.ndarray:
    """E[max_j (intercept_j + slope_j·T)] over the last axis, T ~ standard Student-t(dof), dof > 1.

    The maximum of lines is convex and piecewise linear in T with its kinks among the pairwise
    crossings; between consecutive crossings one line wins, and each piece contributes
    A·P(piece) + B·E[T; piece] with E[T; T < c] = −(dof + c²)/(dof − 1)·pdf(c).
    """
    n_lines = intercept.shape[-1]
    first, second = np.triu_indices(n_lines, 1)
    with np.errstate(divide="ignore", invalid="ignore"):
        crossings = (intercept[..., first] - intercept[..., second]) / (
            slope[..., second] - slope[..., first]
        )
    crossings = np.where(np.isfinite(crossings), crossings, np.inf)  # parallel lines never cross
    ends = np.full((*crossings.shape[:-1], 1), np.inf)
    edges = np.sort(np.concatenate([-ends, crossings, ends], axis=-1), axis=-1)
    lo, hi = edges[..., :-1], edges[..., 1:]
    # a point inside each piece decides its winner; (inf, inf) pieces have zero mass either way
    with np.errstate(invalid="ignore"):
        inside = np.where(
            np.isfinite(lo) & np.isfinite(hi),
            (lo + hi) / 2.0,
            np.where(np.isfinite(lo), lo + 1.0, np.where(np.isfinite(hi), hi - 1.0, 0.0)),
        )
    values = intercept[..., None, :] + slope[..., None, :] * inside[..., None]
    winner = np.argmax(values, axis=-1)[..., None]
    a_win = np.take_along_axis(np.broadcast_to(intercept[..., None, :], values.shape), winner, axis=-1)
    b_win = np.take_along_axis(np.broadcast_to(slope[..., None, :], values.shape), winner, axis=-1)
    mass = np.diff(scipy.stats.t.cdf(edges, dof), axis=-1)
    partial_mean = np.diff(_lower_partial_mean(edges, dof), axis=-1)
    return np.sum(a_win[..., 0] * mass + b_win[..., 0] * partial_mean, axis=-1)


def _lower_partial_mean(c: np.ndarray, dof: float) -> np.ndarray:
    """E[T; T < c] for T ~ Student-t(dof): −dof/(dof − 1)·k·(1 + c²/dof)^(−(dof − 1)/2), 0 at ±∞."""
    log_norm = (
        scipy.special.gammaln((dof + 1) / 2) - scipy.special.gammaln(dof / 2) - 0.5 * math.log(dof * math.pi)
    )
    return -dof / (dof - 1.0) * np.exp(log_norm - (dof - 1.0) / 2.0 * np.log1p(c * c / dof))
