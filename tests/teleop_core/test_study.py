"""The study runner's bookkeeping: settings, plans, the folder, resuming, and the checks made before any trial."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import pytest

from modeling.calibration import AdaptivePlan
from modeling.plans import DEFAULT_PRACTICE, Cell, FixedOrderPlan, Trial, participant_seed
from modeling.population import PopulationPrior
from modeling.trials import TRIAL_COLUMNS
from teleop_core.messages import GatewayStatus, TaskEvent
from teleop_core.study import (
    PLAN_COLUMNS,
    Operator,
    StudyConfig,
    StudyError,
    StudyFolder,
    StudySettings,
    TrialWatch,
    build_grid,
    check_participant,
    keep_as,
    missing_values,
    open_study,
    practice_cells,
    recording_name,
    study_row,
    study_status,
)

GRID = build_grid((0.0, 0.1), (0.7, 1.0))


def measured_row(user: str = "P01", **values: float) -> dict[str, float | int | str]:
    """A row as the follower's trial_end gives it (standard columns plus one extra)."""
    row: dict[str, float | int | str] = {column: 1.5 for column in TRIAL_COLUMNS}
    row.update(user=user, trial=0, clutches=0, rtt_measured_s=0.1, **values)
    return row


def small_config(tmp_path: Path, **changes: object) -> StudyConfig:
    fields = {
        "out_dir": tmp_path,
        "participant": "P01",
        "operator": Operator.parse("sim:3"),
        "practice": 1,
        "latencies_s": (0.0, 0.1),
        "scales": (0.7, 1.0),
    }
    fields.update(changes)
    return StudyConfig(**fields)  # type: ignore[arg-type]


def finish(folder: StudyFolder, trial: Trial) -> dict[str, object]:
    """Book ``trial`` as finished, with its (empty) recording, as the runner does."""
    folder.recording(trial).write_bytes(b"mcap")
    row = study_row(measured_row(folder.participant), trial, recording_name(trial))
    folder.add_row(row, practice=trial.practice)
    return row


# ---------------------------------------------------------------------------------- plans, cells


def test_the_cell_order_is_reproducible_per_participant_and_differs_between_participants(
    tmp_path: Path,
) -> None:
    def order(participant: str, out: str) -> tuple[Cell, ...]:
        config = StudyConfig(out_dir=tmp_path / out, participant=participant, operator=Operator("mouse"))
        plan = open_study(config).plan  # the paper's grid and practice block by default
        assert isinstance(plan, FixedOrderPlan) and plan.seed == participant_seed(participant)
        assert plan.practice == DEFAULT_PRACTICE
        return plan.cells

    assert order("P01", "a") == order("P01", "b")
    assert order("P01", "a") != order("P02", "a")
    assert sorted(order("P01", "a")) == sorted(order("P02", "a")) and len(order("P01", "a")) == 24


def test_the_adaptive_plan_comes_from_the_population_prior_and_needs_a_budget(tmp_path: Path) -> None:
    plan = open_study(small_config(tmp_path, plan="adaptive", budget=3)).plan
    assert isinstance(plan, AdaptivePlan)
    assert plan.planned_trials == 3 and plan.grid == GRID and plan.practice == (Cell(0.0, 1.0),)
    assert plan.next_cell([]) in GRID
    with pytest.raises(StudyError, match=r"^--plan adaptive: the adaptive plan needs a budget"):
        open_study(small_config(tmp_path / "none", plan="adaptive"))
    with pytest.raises(StudyError, match=r"^--plan paper-2d --budget 3: a budget is for the adaptive plan"):
        open_study(small_config(tmp_path / "fixed", budget=3))
    with pytest.raises(StudyError, match=r"^--plan nope: unknown plan 'nope'; plans: paper-2d, adaptive"):
        open_study(small_config(tmp_path / "nope", plan="nope"))


def test_practice_repeats_the_default_block_and_is_bounded() -> None:
    assert practice_cells(0) == ()
    assert practice_cells(2) == DEFAULT_PRACTICE[:2]
    assert practice_cells(5) == (*DEFAULT_PRACTICE, DEFAULT_PRACTICE[0])
    with pytest.raises(StudyError, match="--practice must be in"):
        practice_cells(-1)


def test_grid_flags_are_checked() -> None:
    assert build_grid((0.0, 0.1), (0.7, 1.0)) == (
        Cell(0.0, 0.7),
        Cell(0.0, 1.0),
        Cell(0.1, 0.7),
        Cell(0.1, 1.0),
    )
    with pytest.raises(StudyError, match="--scales has a value twice"):
        build_grid((0.0,), (0.7, 0.7))
    with pytest.raises(StudyError, match="scale must be in"):
        build_grid((0.0,), (0.0,))
    with pytest.raises(StudyError, match="--latencies needs"):
        build_grid((), (1.0,))


def test_operators_and_participants_are_checked() -> None:
    assert Operator.parse("mouse") == Operator("mouse") and str(Operator.parse("sim:12")) == "sim:12"
    assert Operator.parse("sim:3").leader_args(2) == [
        "leader",
        "--device",
        "sim-operator",
        "--seed",
        "3",
        "-o",
        "dims=2",
    ]
    for bad in ("sim", "sim:", "sim:x", "keyboard"):
        with pytest.raises(StudyError, match="--operator must be mouse or sim:SEED"):
            Operator.parse(bad)
    assert check_participant("P01.b-2") == "P01.b-2"
    for bad in ("", "../x", "a/b", ".hidden", "x" * 65):
        with pytest.raises(StudyError, match="--participant must be"):
            check_participant(bad)


def test_a_row_carries_its_session_number_and_the_plans_cell() -> None:
    trial = Trial(index=6, cell=Cell(0.5, 0.2), practice=False, target_seed=99)
    # Trial.index throughout, as modeling.plans.next_trial and the offline simulate-study number trials
    assert recording_name(trial) == "006_trial_l0.5s0.2.mcap"
    assert recording_name(dataclasses.replace(trial, index=0, practice=True)) == "000_practice_l0.5s0.2.mcap"
    row = study_row(measured_row(latency_s=0.51, scale=0.2), trial, recording_name(trial))
    assert row["trial"] == 6 and row["latency_s"] == 0.51  # the live measurement stays
    assert {k: row[k] for k in PLAN_COLUMNS} == {
        "practice": 0,
        "cell_latency_s": 0.5,
        "cell_scale": 0.2,
        "target_seed": 99,
        "recording": "006_trial_l0.5s0.2.mcap",
    }
    assert missing_values(row) == []
    assert missing_values({**row, "latency_s": float("nan"), "throughput": None}) == [
        "latency_s",
        "throughput",
    ]


# ------------------------------------------------------------------------------------- settings


def test_settings_round_trip_and_name_their_differences(tmp_path: Path) -> None:
    study = open_study(small_config(tmp_path))
    saved = StudyFolder(tmp_path, "P01").read_settings()
    assert saved == study.settings
    on_disk = json.loads((tmp_path / "P01" / "study.json").read_text())
    assert on_disk["plan"]["seed"] == participant_seed("P01") and on_disk["operator"] == "sim:3"
    assert on_disk["plan"]["cells"] == [c.to_json() for c in study.plan.cells]  # type: ignore[attr-defined]
    assert StudySettings.from_json(study.settings.to_json()) == study.settings
    assert saved.differences(dataclasses.replace(saved, created="later")) == []

    other = open_study(small_config(tmp_path / "other", practice=2, operator=Operator("sim", 4))).settings
    differences = saved.differences(other)
    assert len(differences) == 2, differences
    assert differences[0].startswith(
        "plan.practice is [[0.0, 1.0]] in study.json but [[0.0, 1.0], [0.0, 0.2]] now"
    )
    assert differences[1] == 'operator is "sim:3" in study.json but "sim:4" now'
    grid = open_study(small_config(tmp_path / "grid", scales=(0.4, 1.0))).settings
    assert [d.split(" is ")[0] for d in saved.differences(grid)] == ["plan.cells"]


def test_a_damaged_study_file_is_one_clear_error(tmp_path: Path) -> None:
    open_study(small_config(tmp_path))
    (tmp_path / "P01" / "study.json").write_text('{"format": "something else"}')
    with pytest.raises(
        StudyError, match=r"study.json: cannot read the study's settings: not a Telescale study file"
    ):
        open_study(small_config(tmp_path, resume=True))


# ----------------------------------------------------------------------------- folder and resume


def test_rows_grow_and_keep_their_bytes(tmp_path: Path) -> None:
    study = open_study(small_config(tmp_path))
    folder = study.folder
    first = Trial(1, study.plan.cells[0], False, 5)  # type: ignore[attr-defined]
    finish(folder, first)
    before = folder.trials_file.read_bytes()
    finish(folder, Trial(2, study.plan.cells[1], False, 6))  # type: ignore[attr-defined]
    after = folder.trials_file.read_bytes()
    assert after.startswith(before) and after.count(b"\n") == 3
    rows = folder.rows(practice=False)
    assert [r["trial"] for r in rows] == [1, 2] and rows[0]["recording"] == recording_name(first)
    assert folder.rows(practice=True) == []


def test_finished_trials_refuse_a_new_start_and_a_resume_with_other_flags(tmp_path: Path) -> None:
    study = open_study(small_config(tmp_path))
    finish(study.folder, Trial(0, Cell(0.0, 1.0), True, 1))
    finish(study.folder, Trial(1, study.plan.cells[0], False, 2))  # type: ignore[attr-defined]
    with pytest.raises(
        StudyError, match=r"already holds 2 finished trials of P01: pass --resume .* another --participant"
    ):
        open_study(small_config(tmp_path))
    with pytest.raises(
        StudyError, match=r"--resume: .*differ.*: plan\.practice is \[\[0\.0, 1\.0\]\] in study\.json"
    ):
        open_study(small_config(tmp_path, resume=True, practice=0))
    with pytest.raises(
        StudyError, match=r"--resume: .*differ.*: operator is \"sim:3\" in study.json but \"mouse\""
    ):
        open_study(small_config(tmp_path, resume=True, operator=Operator("mouse")))
    resumed = open_study(small_config(tmp_path, resume=True))
    assert resumed.settings.created == study.settings.created


def test_a_started_study_with_no_finished_trial_names_its_other_settings_without_resume(
    tmp_path: Path,
) -> None:
    open_study(small_config(tmp_path))
    with pytest.raises(StudyError) as raised:
        open_study(small_config(tmp_path, practice=0))
    message = str(raised.value)
    assert message.startswith(
        f"this command's settings differ from the study already started in {tmp_path / 'P01'}"
    )
    assert "(no trial finished yet): " in message
    assert "plan.practice is [[0.0, 1.0]] in study.json" in message and "--resume" not in message


def test_resume_sets_aside_the_recording_of_an_interrupted_trial(tmp_path: Path) -> None:
    study = open_study(small_config(tmp_path))
    folder = study.folder
    practice = Trial(0, Cell(0.0, 1.0), True, 1)
    finish(folder, practice)
    cut_off = Trial(1, study.plan.cells[0], False, 2)  # type: ignore[attr-defined]
    folder.recording(cut_off).write_bytes(b"partial")
    open_study(small_config(tmp_path, resume=True))
    assert not folder.recording(cut_off).exists()
    aside = folder.recordings / recording_name(cut_off).replace(".mcap", ".interrupted.mcap")
    assert aside.read_bytes() == b"partial"
    assert folder.recording(practice).read_bytes() == b"mcap"  # a finished trial's stays
    folder.recording(cut_off).write_bytes(b"again")  # cut off a second time: a second name, nothing lost
    open_study(small_config(tmp_path, resume=True))
    assert (folder.recordings / aside.name.replace(".interrupted", ".interrupted-2")).read_bytes() == b"again"
    assert aside.read_bytes() == b"partial"
    lines = study_status(tmp_path, "P01")
    assert "practice: 1 of 1 done" in lines and "trials: 0 of 4 done" in lines
    assert f"next: trial 1 ({study.plan.cells[0].label()})" in lines  # type: ignore[attr-defined]


def test_setting_aside_a_recording_never_written_says_so_and_keeps_nothing_else(tmp_path: Path) -> None:
    folder = open_study(small_config(tmp_path)).folder
    trial = Trial(0, Cell(0.0, 1.0), True, 1)
    assert folder.set_aside(folder.recording(trial), "aborted") is None  # no recorder file: nothing to move
    assert list(folder.recordings.iterdir()) == []


def test_keep_as_never_overwrites(tmp_path: Path) -> None:
    model = tmp_path / "P01.model.json"
    model.write_text("first")
    assert keep_as(model, "previous") == tmp_path / "P01.model.previous.json"
    model.write_text("second")
    assert keep_as(model, "previous") == tmp_path / "P01.model.previous-2.json"
    assert (tmp_path / "P01.model.previous.json").read_text() == "first" and not model.exists()
    assert keep_as(model, "previous") is None


# ------------------------------------------------------------------ checks before the first trial


def test_a_corrupt_prior_fails_before_any_trial(tmp_path: Path) -> None:
    bad = tmp_path / "prior.json"
    bad.write_text("{not json")
    with pytest.raises(StudyError, match=r"--prior-file: .*prior.json: not a readable JSON population prior"):
        open_study(small_config(tmp_path / "study", prior=bad))
    assert not (tmp_path / "study").exists()


def test_a_prior_for_another_task_or_metric_fails_before_any_trial(tmp_path: Path) -> None:
    other_task = tmp_path / "psm.json"
    dataclasses.replace(PopulationPrior.default(), task="psm-mujoco").save(other_task)
    with pytest.raises(
        StudyError, match=r"is for the psm-mujoco task, not the cursor2d follower: pass --prior-file"
    ):
        open_study(small_config(tmp_path / "study", prior=other_task))
    with pytest.raises(StudyError, match=r"shipped population prior is for the metric wp, not throughput"):
        open_study(small_config(tmp_path / "study", metric="throughput"))
    assert not (tmp_path / "study").exists()


def test_follower_and_leader_options_are_checked_before_any_trial(tmp_path: Path) -> None:
    for runners in ("trials=3", "first_trial=2"):
        with pytest.raises(
            StudyError, match=f"--follower-option {runners.split('=')[0]} is set by the study runner"
        ):
            open_study(small_config(tmp_path, follower_options=(runners,)))
    with pytest.raises(StudyError, match="Cursor2DConfig has no option"):
        open_study(small_config(tmp_path, follower_options=("targets=3",)))
    with pytest.raises(StudyError, match="unknown follower 'nope'"):
        open_study(small_config(tmp_path, follower="nope"))
    with pytest.raises(StudyError, match="SimOperatorConfig has no option"):
        open_study(small_config(tmp_path, leader_options=("colour=red",)))
    assert not (tmp_path / "P01").exists()


# ------------------------------------------------------------------------------------ the watch


def event(kind: str, **fields: object) -> TaskEvent:
    return TaskEvent(sender="follower", seq=1, t_s=1.0, kind=kind, trial=0, **fields)  # type: ignore[arg-type]


def test_the_watch_gives_the_follower_row_with_the_gateways_delay() -> None:
    watch = TrialWatch("P01")
    status = GatewayStatus(
        sender="gateway", seq=1, t_s=1.0, rtt_s=0.25, rtt_last_s=0.25, nominal_rtt_s=0.25, forward_delay_s=0.125,
        return_delay_s=0.125, scale=0.4, policy="fixed", engaged=True, following=True, forwarded=10,
        returned=10, dropped_forward=0, dropped_return=0, rejected={},
    )  # fmt: skip
    watch.on_status(status)
    watch.on_event(event("trial_start"))
    assert not watch.settled.is_set()
    metrics = {column: 2.0 for column in TRIAL_COLUMNS[4:]} | {"scale": 0.4}
    watch.on_event(event("trial_end", metrics=metrics))
    assert watch.settled.is_set() and not watch.aborted
    assert watch.row is not None and watch.row["latency_s"] == 0.25 and watch.row["scale"] == 0.4
    watch.on_event(event("trial_abort"))  # too late: the trial is finished
    assert not watch.aborted


def test_the_watch_settles_on_an_abort() -> None:
    watch = TrialWatch("P01")
    watch.on_event(event("trial_start"))
    watch.on_event(TaskEvent(sender="leader", seq=1, t_s=1.0, kind="trial_abort", trial=0))
    assert watch.settled.is_set() and watch.aborted and watch.row is None
