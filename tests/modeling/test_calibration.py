"""The adaptive calibration plan: its criterion against Monte Carlo, determinism, budget, where it looks."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest

from modeling.bpr import NIG, FeatureScaler
from modeling.calibration import AdaptivePlan, expected_max_of_lines
from modeling.optimal import direction
from modeling.plans import DEFAULT_PRACTICE, PAPER_SCALES, Cell, next_trial, paper_grid
from modeling.population import PopulationPrior
from modeling.priors import noninformative

SCALER = FeatureScaler((0.1, 1.0), (0.0, 0.75))
SIGMA = 0.2
KNOWN_DELAYS_S = (0.0, 0.25, 0.5)


def tied_at_last_delay() -> np.ndarray:
    """A throughput surface whose best scales at 0.75 s, 0.7 and 1.0, tie; clear winners elsewhere."""
    beta = np.array([0.5, 0.3, -0.6, -0.8, 0.0, 0.1])
    s_07 = float(SCALER.scaled(0.7, 0.0)[0])
    # at scaled d = 1: μ(1.0) − μ(0.7) = (β₁ + β₄)(1 − s) + β₃(1 − s²) = 0
    beta[4] = -beta[3] * (1.0 + s_07) - beta[1]
    return beta


def prior_known_at(delays_s: tuple[float, ...], beta: np.ndarray, replicates: int) -> NIG:
    """The posterior after ``replicates`` trials of every scale at each delay of ``delays_s``."""
    Phi = SCALER.features(np.array(PAPER_SCALES)[None, :], np.array(delays_s)[:, None]).reshape(-1, 6)
    return NIG(beta, replicates * Phi.T @ Phi, a=SIGMA**2 * 50, b=50.0)


def plan_with(prior: NIG, *, budget: int = 24, seed: int = 0, metric: str = "throughput") -> AdaptivePlan:
    return AdaptivePlan(prior, SCALER, metric, None, None, paper_grid(), budget, seed)


def trial_row(cell: Cell, beta: np.ndarray, rng: np.random.Generator) -> dict[str, float]:
    mean = float(SCALER.features(cell.scale, cell.latency_s) @ beta)
    return {"latency_s": cell.latency_s, "scale": cell.scale, "throughput": mean + rng.normal(0, SIGMA)}


def run_plan(plan: AdaptivePlan, beta: np.ndarray, seed: int = 0) -> list[dict[str, float]]:
    rng = np.random.default_rng(seed)
    rows: list[dict[str, float]] = []
    while (cell := plan.next_cell(rows)) is not None:
        rows.append(trial_row(cell, beta, rng))
    return rows


@pytest.mark.parametrize("dof", [3.0, 6.0, 30.0])  # the plan's posteriors have b ≥ the prior's (≈ 29)
def test_expected_max_of_lines_matches_monte_carlo(dof: float) -> None:
    rng = np.random.default_rng(1)
    intercept, slope = rng.normal(size=(5, 6)), rng.normal(size=(5, 6))
    slope[1] = slope[1, 0]  # all parallel: the max is one line
    slope[2, :3] = slope[2, 3:]  # some parallel pairs
    intercept[3] = intercept[3, 0]  # one point where every line meets
    t = rng.standard_t(dof, size=200_000)
    # within 5 standard errors of the Monte Carlo mean
    draws = np.max(intercept[:, None, :] + slope[:, None, :] * t[None, :, None], axis=-1)
    tolerance = 5 * draws.std(axis=1) / np.sqrt(len(t)) + 1e-9
    exact = expected_max_of_lines(intercept, slope, dof)
    assert np.all(np.abs(exact - draws.mean(axis=1)) <= tolerance)
    assert exact[1] == pytest.approx(intercept[1].max())  # parallel: E[a + bT] = a


def test_gains_are_the_expected_improvement_of_the_optimum_after_one_trial() -> None:
    """Against the definition, by Monte Carlo: draw y from the predictive, update, take the optimum."""
    beta = tied_at_last_delay()
    plan = plan_with(prior_known_at(KNOWN_DELAYS_S, beta, 1))
    prior = plan.prior
    delays, scales = np.array([0.0, 0.25, 0.5, 0.75]), np.array(PAPER_SCALES)
    surface = SCALER.features(scales[None, :], delays[:, None])  # (D, S, 6)
    now = (surface @ prior.m).max(axis=1).sum()
    gains = plan.expected_gains(prior)
    rng = np.random.default_rng(2)
    for index in (5, 17, 23):
        cell = plan.grid[index]
        x = SCALER.features(cell.scale, cell.latency_s)
        draws, sigma2 = prior.sample(4000, rng)
        y = draws @ x + rng.standard_normal(4000) * np.sqrt(sigma2)
        after = [(surface @ prior.update(x[None, :], np.array([v])).m).max(axis=1).sum() for v in y]
        improvement = np.array(after) - now
        assert gains[index] == pytest.approx(improvement.mean(), abs=4 * improvement.std() / np.sqrt(4000))


def test_a_smaller_is_better_metric_is_the_same_search_mirrored() -> None:
    prior = prior_known_at(KNOWN_DELAYS_S, tied_at_last_delay(), 1)
    mirrored = NIG(-prior.m, prior.precision, prior.a, prior.b)
    assert direction("total_error") == -1
    np.testing.assert_allclose(
        plan_with(mirrored, metric="total_error").expected_gains(mirrored),
        plan_with(prior).expected_gains(prior),
    )


def test_with_s_star_known_at_three_delays_it_spends_its_trials_at_the_fourth() -> None:
    beta = tied_at_last_delay()
    plan = plan_with(prior_known_at(KNOWN_DELAYS_S, beta, 10), budget=4)
    gains = plan.expected_gains(plan.prior).reshape(4, 6)
    assert gains[3].max() > gains[:3].max()
    delays_s = [row["latency_s"] for row in run_plan(plan, beta)]
    assert delays_s[0] == 0.75 and delays_s.count(0.75) >= 3


def test_decisions_depend_only_on_the_rows_and_the_seed() -> None:
    beta = tied_at_last_delay()
    plan = plan_with(prior_known_at(KNOWN_DELAYS_S, beta, 1), budget=10, seed=5)
    rows = run_plan(plan, beta, seed=3)
    resumed = AdaptivePlan.from_json(json.loads(json.dumps(plan.to_json())))
    assert resumed.to_json() == plan.to_json()
    for n in range(len(rows)):
        assert (
            resumed.next_cell(rows[:n])
            == plan.next_cell(rows[:n])
            == Cell(rows[n]["latency_s"], rows[n]["scale"])
        )


def test_ties_are_broken_by_the_seed() -> None:
    """A posterior certain of s* everywhere gains nothing from any trial: the seed's order decides."""
    certain = prior_known_at((0.0, 0.25, 0.5, 0.75), np.array([2.0, 1.0, -1.0, -0.5, -0.3, 0.2]), 10_000)
    assert np.all(plan_with(certain).expected_gains(certain) == 0.0)
    first = {seed: plan_with(certain, seed=seed).next_cell([]) for seed in range(8)}
    assert len(set(first.values())) > 1
    assert all(plan_with(certain, seed=seed).next_cell([]) == cell for seed, cell in first.items())


def test_every_cell_runs_once_before_any_runs_twice_and_the_budget_is_kept() -> None:
    beta = tied_at_last_delay()
    plan = plan_with(prior_known_at(KNOWN_DELAYS_S, beta, 1), budget=30)
    rows = run_plan(plan, beta)
    cells = [Cell(r["latency_s"], r["scale"]) for r in rows]
    assert len(cells) == plan.planned_trials == 30
    assert sorted(cells[:24]) == sorted(paper_grid())
    assert len(set(cells[24:])) == 6
    assert plan.next_cell(rows) is None and plan.next_cell([*rows, rows[0]]) is None


def test_live_rows_count_by_their_planned_cell_and_fit_their_measured_values() -> None:
    """The live runner measures a round trip a little off the planned latency; the cell still counts."""
    beta = tied_at_last_delay()
    plan = plan_with(prior_known_at(KNOWN_DELAYS_S, beta, 1), budget=30)
    exact = run_plan(plan, beta)
    live = [
        {
            **row,
            "latency_s": row["latency_s"] + 0.003,
            "cell_latency_s": row["latency_s"],
            "cell_scale": row["scale"],
        }
        for row in exact
    ]
    # 23 cells run by plan: the 24th is the only one left; counted by the measured latency none
    # would have run yet, and the plan would choose among all 24 again
    assert plan.next_cell(live[:23]) == Cell(exact[23]["latency_s"], exact[23]["scale"])
    Phi, _ = plan.design(live)
    measured = SCALER.features(np.array([r["scale"] for r in live]), np.array([r["latency_s"] for r in live]))
    np.testing.assert_array_equal(Phi, measured)


def test_the_protocol_runs_the_practice_then_exactly_the_budget() -> None:
    population = PopulationPrior.default()
    plan = AdaptivePlan.from_population(population, budget=5, seed=11)
    rng = np.random.default_rng(0)
    trials, practice_done, measured = [], 0, []
    while (trial := next_trial(plan, practice_done=practice_done, measured=measured)) is not None:
        trials.append(trial)
        if trial.practice:
            practice_done += 1
        else:
            tp, err = rng.normal(2.5, 0.5), rng.normal(20.0, 5.0)
            measured.append(
                {
                    "latency_s": trial.cell.latency_s,
                    "scale": trial.cell.scale,
                    "throughput": tp,
                    "total_error": err,
                }
            )
    assert [t.practice for t in trials] == [True] * len(DEFAULT_PRACTICE) + [False] * 5
    assert len(set((r["latency_s"], r["scale"]) for r in measured)) == 5


def test_from_population_takes_the_population_prior_and_its_units() -> None:
    population = PopulationPrior.default()
    plan = AdaptivePlan.from_population(population, budget=24, seed=1)
    assert plan.prior is population.prior and plan.scaler == population.scaler
    assert (plan.metric, plan.w, plan.normalisation) == (
        population.metric,
        population.w,
        population.normalisation,
    )
    assert plan.grid == paper_grid() and plan.practice == DEFAULT_PRACTICE
    # the same (Φ, y) as the population's own conversion (WP z-scored with the population's constants)
    rows = [{"latency_s": 0.25, "scale": 0.4, "throughput": 2.7, "total_error": 15.0}]
    np.testing.assert_array_equal(plan.design(rows)[1], population.values(pd.DataFrame(rows))[1])
    assert plan.next_cell([]) in paper_grid()
    resumed = AdaptivePlan.from_json(json.loads(json.dumps(plan.to_json())))
    assert resumed.next_cell(rows) == plan.next_cell(rows)


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"prior": noninformative()}, "proper prior"),
        ({"budget": 0}, "budget"),
        ({"metric": "wp"}, "WPNormalisation"),
        ({"metric": "speed"}, "unknown metric"),
        ({"grid": (Cell(0.0, 1.0), Cell(0.0, 1.0))}, "distinct cells"),
    ],
)
def test_bad_configurations_say_what_is_wrong(change: dict, message: str) -> None:
    fields = {
        "prior": prior_known_at(KNOWN_DELAYS_S, tied_at_last_delay(), 1),
        "scaler": SCALER,
        "metric": "throughput",
        "w": None,
        "normalisation": None,
        "grid": paper_grid(),
        "budget": 24,
        "seed": 0,
    }
    with pytest.raises(ValueError, match=message):
        AdaptivePlan(**{**fields, **change})
