"""``telescale simulate-study`` end to end, its participants, and its bad-input errors."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import pytest

from modeling.plans import FixedOrderPlan, paper_grid, participant_seed, target_seed
from modeling.simulated_study import StudyConfig
from modeling.simulated_study import simulate_study as simulate_study_in_process
from modeling.trials import read_trials
from teleop_core import study as live_study
from teleop_core.demo import telescale_command


def simulate_study(*args: str, timeout_s: float = 60.0) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        telescale_command("simulate-study", *args),
        stdin=subprocess.DEVNULL,
        capture_output=True,
        text=True,
        timeout=timeout_s,
    )


@pytest.mark.timeout(900)
def test_three_users_give_the_trials_table_and_the_analysis(tmp_path: Path) -> None:
    out = tmp_path / "study"
    done = simulate_study(
        *("--users", "3", "--seed", "4", "--out", str(out), "--repeats", "1", "--operator-rate-hz", "100"),
        timeout_s=880,
    )
    assert done.returncode == 0, done.stderr[-3000:]
    assert f"wrote {out / 'trials.csv'} (72 trials of 3 users)" in done.stdout

    trials = read_trials(out / "trials.csv")
    study = json.loads((out / "simulated_study.json").read_text())
    assert not (out / "study.json").exists()  # a live study's file, of another format
    users = [p["user"] for p in study["participants"]]
    assert sorted(trials["user"].unique()) == sorted(users) and len(set(users)) == 3
    for participant in study["participants"]:
        own = trials[trials["user"] == participant["user"]]
        # every cell once, in the order of the participant's recorded plan, after the practice
        assert participant["plan_seed"] == participant_seed(participant["user"])  # as study run seeds it
        plan = FixedOrderPlan.paper_2d(participant["plan_seed"])
        assert participant["plan"] == plan.to_json()
        assert list(zip(own["latency_s"], own["scale"], strict=True)) == [
            (c.latency_s, c.scale) for c in plan.cells
        ]
        # the live study's trial columns: numbered in the session, the plan cell, the targets
        assert list(own["trial"]) == list(range(4, 28))
        assert (own["practice"] == 0).all()
        assert list(zip(own["cell_latency_s"], own["cell_scale"], strict=True)) == [
            (c.latency_s, c.scale) for c in plan.cells
        ]
        assert list(own["target_seed"]) == [target_seed(plan.seed, i) for i in range(4, 28)]
        assert sorted(zip(own["latency_s"], own["scale"], strict=True)) == [
            (c.latency_s, c.scale) for c in paper_grid()
        ]
    assert (trials["throughput"] > 0).all() and (trials["rtt_measured_s"] >= trials["latency_s"] - 1e-9).all()
    practice = read_trials(out / "practice.csv")
    assert len(practice) == 12 and set(practice["trial"]) == {0, 1, 2, 3}
    assert (practice["practice"] == 1).all()
    assert study["seed"] == 4 and study["operator_rate_hz"] == 100.0

    figures = {path.name for path in (out / "analysis").glob("*.png")}
    assert figures >= {f"heatmap_{user}.png" for user in users} | {
        "optimal_scale_vs_latency.png",
        "ttests.png",
        "louo_mse.png",
    }
    assert (out / "analysis" / "optimal_scales.csv").is_file()


def test_participants_come_from_the_study_seed() -> None:
    first = StudyConfig(users=5, seed=0).participants()
    assert first == StudyConfig(users=5, seed=0).participants()
    assert len({p.operator_seed for p in first}) == 5
    assert all(p.user == f"sim{p.operator_seed}" for p in first)
    other = StudyConfig(users=5, seed=1).participants()
    assert not {p.operator_seed for p in first} & {p.operator_seed for p in other}
    assert len({p.plan_seed for p in first}) == 5
    assert all(p.plan_seed == participant_seed(p.user) for p in first)


@pytest.mark.parametrize("plan", ["paper-2d", "adaptive"])
def test_a_participant_runs_the_plan_study_run_would_run_it(tmp_path: Path, plan: str) -> None:
    """``study run --participant sim<N> --operator sim:<N>`` with the same plan flags: the same plan."""
    practice, grid = live_study.practice_cells(2), live_study.build_grid((0.0, 0.5), (0.2, 1.0))
    budget = 3 if plan == "adaptive" else None
    config = StudyConfig(users=2, seed=7, plan=plan, budget=budget, practice=practice, grid=grid)
    for participant in config.participants():
        live = live_study.open_study(
            live_study.StudyConfig(
                out_dir=tmp_path,
                participant=participant.user,
                operator=live_study.Operator("sim", participant.operator_seed),
                plan=plan,
                budget=budget,
                practice=2,
                latencies_s=(0.0, 0.5),
                scales=(0.2, 1.0),
            )
        )
        assert config.make_plan(participant.plan_seed).to_json() == live.plan.to_json()


THREE = ("--users", "3", "--seed", "0")


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (("--users", "2", "--seed", "0"), "--users must be ≥ 3: the analysis"),
        (("--users", "3", "--seed", "-1"), "--seed must be ≥ 0, got -1"),
        ((*THREE, "--budget", "5"), "a budget is for the adaptive plan"),
        ((*THREE, "--plan", "adaptive"), "the adaptive plan needs a budget"),
        ((*THREE, "--plan", "adaptive", "--budget", "0"), "the budget must be at least 1"),
        ((*THREE, "--plan", "paper-3d"), "argument --plan: invalid choice: 'paper-3d'"),
        ((*THREE, "--practice", "-1"), "--practice must be in [0, "),
        ((*THREE, "--latencies", "0,x"), "--latencies takes comma-separated numbers"),
        ((*THREE, "--scales", "0,1"), "a cell's scale must be in (0, 10], got 0.0"),
        ((*THREE, "--prior-file", "default"), "--prior-file is for --plan adaptive"),
        (
            (*THREE, "--plan", "adaptive", "--budget", "3", "--prior-file", "missing.json"),
            "--prior-file: missing.json: no such population prior file",
        ),
        ((*THREE, "--jobs", "0"), "--jobs must be ≥ 1, got 0"),
        ((*THREE, "--operator-rate-hz", "0"), "--operator-rate-hz must be in"),
    ],
)
def test_bad_input_is_one_line_and_exit_2(tmp_path: Path, args: tuple[str, ...], message: str) -> None:
    done = simulate_study(*args, "--out", str(tmp_path / "study"))
    assert done.returncode == 2, done.stderr
    assert done.stderr.strip().splitlines()[-1].startswith(f"telescale simulate-study: error: {message}")
    assert not (tmp_path / "study").exists()


def test_a_non_empty_folder_is_refused_unless_forced(tmp_path: Path) -> None:
    (tmp_path / "notes.txt").write_text("an earlier run's\n")
    done = simulate_study("--users", "3", "--seed", "0", "--out", str(tmp_path))
    assert done.returncode == 2
    assert "is not empty: give a new folder, or --force" in done.stderr
    assert (tmp_path / "notes.txt").read_text() == "an earlier run's\n"


def test_the_adaptive_plan_runs_its_budget_and_workers_do_not_change_the_result() -> None:
    config = StudyConfig(users=2, seed=3, plan="adaptive", budget=1, operator_rate_hz=100.0)
    alone = simulate_study_in_process(config, jobs=1)
    assert [len(r.rows) for r in alone] == [1, 1] and [len(r.practice) for r in alone] == [4, 4]
    assert alone[0].plan["name"] == "adaptive" and alone[0].rows[0]["trial"] == 4
    # the live study's trial columns; offline, the cell planned is the cell measured
    row = alone[0].rows[0]
    assert (row["practice"], row["cell_latency_s"], row["cell_scale"]) == (0, row["latency_s"], row["scale"])
    assert [r["practice"] for r in alone[0].practice] == [1] * 4
    assert simulate_study_in_process(config, jobs=2) == alone
