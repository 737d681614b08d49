"""Study plans: the paper's grid in a per-participant order, and the one protocol order (next_trial)."""

from __future__ import annotations

import pytest

from modeling.plans import (
    DEFAULT_PRACTICE,
    PAPER_LATENCIES_S,
    PAPER_SCALES,
    PLANS,
    Cell,
    FixedOrderPlan,
    make_plan,
    next_trial,
    paper_grid,
    participant_seed,
)


def run_protocol(plan: FixedOrderPlan) -> list:
    trials, practice_done, measured = [], 0, []
    while (trial := next_trial(plan, practice_done=practice_done, measured=measured)) is not None:
        trials.append(trial)
        if trial.practice:
            practice_done += 1
        else:
            measured.append({"latency_s": trial.cell.latency_s, "scale": trial.cell.scale})
    return trials


def test_the_paper_grid_is_every_latency_with_every_scale() -> None:
    grid = paper_grid()
    assert len(grid) == 24 == len(set(grid))
    assert {c.latency_s for c in grid} == set(PAPER_LATENCIES_S) == {0.0, 0.25, 0.5, 0.75}
    assert {c.scale for c in grid} == set(PAPER_SCALES) == {0.1, 0.15, 0.2, 0.4, 0.7, 1.0}


def test_a_participant_gets_every_cell_once_in_an_order_of_its_own() -> None:
    orders = {p: FixedOrderPlan.paper_2d(participant_seed(p)).cells for p in ("P1", "P2", "P3")}
    for cells in orders.values():
        assert sorted(cells) == sorted(paper_grid())
    assert len(set(orders.values())) == 3  # three participants, three orders
    assert FixedOrderPlan.paper_2d(participant_seed("P1")).cells == orders["P1"]  # reproducible


def test_participant_seeds_are_stable_numbers() -> None:
    # sha256-based: the same on every machine and interpreter (hash() is salted per process)
    assert participant_seed("P1") == participant_seed("P1")
    assert participant_seed("P1") != participant_seed("P2")
    assert 0 <= participant_seed("anyone") < 2**32


def test_the_protocol_is_practice_first_then_the_plan_in_order() -> None:
    plan = FixedOrderPlan.paper_2d(7)
    trials = run_protocol(plan)
    assert [t.index for t in trials] == list(range(len(DEFAULT_PRACTICE) + 24))
    assert [t.practice for t in trials] == [True] * len(DEFAULT_PRACTICE) + [False] * 24
    assert [t.cell for t in trials if t.practice] == list(DEFAULT_PRACTICE)
    assert tuple(t.cell for t in trials if not t.practice) == plan.cells
    seeds = [t.target_seed for t in trials]
    assert len(set(seeds)) == len(seeds)  # a new target layout every trial
    assert seeds == [t.target_seed for t in run_protocol(FixedOrderPlan.paper_2d(7))]


def test_a_resumed_session_continues_with_the_trial_it_would_have_run() -> None:
    plan = FixedOrderPlan.paper_2d(3, practice=(Cell(0.0, 1.0),))
    full = run_protocol(plan)
    measured = [{"latency_s": t.cell.latency_s} for t in full[1:6]]
    resumed = next_trial(plan, practice_done=1, measured=measured)
    assert resumed == full[6]


def test_a_custom_grid_and_no_practice() -> None:
    grid = (Cell(0.0, 1.0), Cell(0.1, 0.7))
    plan = FixedOrderPlan.paper_2d(1, practice=(), grid=grid)
    assert sorted(plan.cells) == sorted(grid) and plan.planned_trials == 2
    assert [t.practice for t in run_protocol(plan)] == [False, False]


def test_plan_json_records_the_seed_and_the_order() -> None:
    plan = FixedOrderPlan.paper_2d(11)
    obj = plan.to_json()
    assert obj["name"] == "paper-2d" and obj["seed"] == 11
    assert tuple(Cell.from_json(c) for c in obj["cells"]) == plan.cells


def test_make_plan_builds_the_paper_plan_from_its_seed_practice_and_grid() -> None:
    grid = (Cell(0.0, 1.0), Cell(0.1, 0.7), Cell(0.2, 0.4))
    plan = make_plan("paper-2d", seed=5, practice=(Cell(0.5, 0.4),), grid=grid)
    assert plan == FixedOrderPlan.paper_2d(5, practice=(Cell(0.5, 0.4),), grid=grid)
    assert make_plan("paper-2d", seed=5) == FixedOrderPlan.paper_2d(5)
    assert make_plan("paper-2d", seed=5).practice == DEFAULT_PRACTICE


def test_make_plan_builds_the_adaptive_plan_from_the_shipped_prior_by_default() -> None:
    from modeling.calibration import AdaptivePlan
    from modeling.population import PopulationPrior

    grid = (Cell(0.0, 1.0), Cell(0.5, 0.4))
    plan = make_plan("adaptive", seed=3, budget=4, practice=(), grid=grid)
    assert isinstance(plan, AdaptivePlan)
    assert (plan.budget, plan.seed, plan.practice, plan.grid) == (4, 3, (), grid)
    expected = AdaptivePlan.from_population(
        PopulationPrior.default(), budget=4, seed=3, practice=(), grid=grid
    )
    assert plan.to_json() == expected.to_json()
    assert set(PLANS) == {"paper-2d", "adaptive"}


@pytest.mark.parametrize(
    ("name", "budget", "message"),
    [
        ("paper-3d", None, "unknown plan 'paper-3d'; plans: paper-2d, adaptive"),
        ("paper-2d", 5, "a budget is for the adaptive plan"),
        ("adaptive", None, "the adaptive plan needs a budget"),
        ("adaptive", 0, "the budget must be at least 1 trial, got 0"),
    ],
)
def test_make_plan_refuses_a_bad_name_or_budget(name: str, budget: int | None, message: str) -> None:
    with pytest.raises(ValueError, match=message) as caught:
        make_plan(name, seed=1, budget=budget)
    assert "\n" not in str(caught.value)


@pytest.mark.parametrize(("latency_s", "scale"), [(-0.1, 1.0), (0.0, 0.0), (float("nan"), 1.0), (0.0, 11.0)])
def test_cells_reject_values_out_of_range(latency_s: float, scale: float) -> None:
    with pytest.raises(ValueError, match="a cell's"):
        Cell(latency_s, scale)


def test_cell_labels_are_the_authors_file_names() -> None:
    assert Cell(0.25, 0.4).label() == "l0.25s0.4"
    assert Cell(0.0, 1.0).label() == "l0s1"
