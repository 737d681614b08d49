"""The 3D reach task: target placement in the scene, whole trials driven at 1 kHz, metrics in mm
with the force penalty, trials and the view."""

from __future__ import annotations

import csv
import dataclasses
import io
import math
import re

import numpy as np
import pytest

from modeling.metrics import TrialMetrics, force_penalty, trial_metrics
from modeling.trials import TRIAL_COLUMNS, format_rows
from robots.psm.scene import TaskScene
from robots.psm.task import ReachTask, ReachTaskConfig
from robots.target_task import POSITION
from teleop_core.messages import TaskEvent, decode, encode
from teleop_core.session import TrialCollector

SCENE = TaskScene()
BOARD_TOP_M = SCENE.board_top_z_m
STIFFNESS_N_PER_M = 2000.0  # the driver's stand-in for MuJoCo's contact: 2 N per mm of push
MISS_M = 0.002  # every click lands this far from the target centre


# ---- placement -----------------------------------------------------------------------------------


def _reach_and_click(task: ReachTask, target_m: np.ndarray, now_s: float) -> None:
    """Two cycles: the tip arrives on the target, then the click takes effect there."""
    for clicks, t_s in enumerate((now_s, now_s + 1e-3)):
        task.record(t_s, target_m, engaged=True, clicks=clicks, scale=1.0, contact_force_n=0.0)


def _trial_targets(config: ReachTaskConfig, trials: int) -> list[np.ndarray]:
    """The targets of the first ``trials`` trials, clicking straight through each."""
    task = ReachTask(dataclasses.replace(config, trials=trials), SCENE)
    out = []
    for trial in range(trials):
        out.append(task.targets.copy())
        for k, target_m in enumerate(task.targets.copy()):
            _reach_and_click(task, target_m, trial + k * 0.01)
    return out


ALL_TARGETS = [t for seed in range(20) for t in _trial_targets(ReachTaskConfig(seed=seed), trials=3)]


def test_every_target_is_inside_the_task_box() -> None:
    radius_m = ReachTaskConfig().target_radius_m
    for targets in ALL_TARGETS:
        assert targets.shape == (10, 3)
        assert np.all(targets - radius_m >= SCENE.box_lower_m - 1e-12)
        assert np.all(targets + radius_m <= SCENE.box_upper_m + 1e-12)


def test_one_target_of_each_pair_rests_on_the_board_and_the_other_hangs_above_it() -> None:
    config = ReachTaskConfig()
    raised_first = []
    for targets in ALL_TARGETS:
        bottom_above_board_m = targets[:, 2] - config.target_radius_m - BOARD_TOP_M
        pairs = bottom_above_board_m.reshape(-1, 2)
        np.testing.assert_allclose(pairs.min(axis=1), 0.0, atol=1e-12)  # resting on the board
        assert np.all(pairs.max(axis=1) >= config.min_height_m - 1e-12)
        assert np.all(pairs.max(axis=1) <= config.max_height_m + 1e-12)
        raised_first += list(pairs[:, 0] > pairs[:, 1])
        # the targets on the board lie over it
        on_board = targets[np.isclose(bottom_above_board_m, 0.0, atol=1e-12)]
        assert np.all(
            np.abs(on_board[:, :2] - SCENE.box_center_m[:2]) + config.target_radius_m
            <= np.array(SCENE.board_half_m) + 1e-12
        )
    assert 0.3 < np.mean(raised_first) < 0.7  # which one is raised is drawn, not fixed


def test_seen_from_above_the_targets_are_the_iso_ring() -> None:
    for targets in ALL_TARGETS:
        plan_m = targets[:, :2] - np.array(SCENE.box_center_m[:2])
        np.testing.assert_allclose(np.hypot(*plan_m.T), 0.03, atol=1e-12)
        np.testing.assert_allclose(plan_m[0::2] + plan_m[1::2], 0.0, atol=1e-12)  # diametric pairs
        angles = np.arctan2(plan_m[0::2, 1], plan_m[0::2, 0])
        turns = np.angle(np.exp(1j * np.diff(angles)))
        np.testing.assert_allclose(np.abs(turns), math.radians(36), atol=1e-9)  # the pair axis turns 36°


def test_successive_targets_are_3_to_8_cm_apart() -> None:
    steps_m = np.concatenate([np.linalg.norm(np.diff(t, axis=0), axis=1) for t in ALL_TARGETS])
    assert steps_m.min() >= 0.03 and steps_m.max() <= 0.08
    assert steps_m.max() - steps_m.min() > 0.01  # the heights make the distances vary


def test_targets_are_reproducible_per_seed_and_differ_per_trial_and_seed() -> None:
    first = _trial_targets(ReachTaskConfig(seed=3), trials=2)
    again = _trial_targets(ReachTaskConfig(seed=3), trials=2)
    other = _trial_targets(ReachTaskConfig(seed=4), trials=1)
    np.testing.assert_array_equal(first[0], again[0])
    np.testing.assert_array_equal(first[1], again[1])
    assert not np.allclose(first[0], first[1])
    assert not np.allclose(first[0], other[0])


# ---- a whole trial -------------------------------------------------------------------------------


class Operator:
    """Drives a ReachTask once per 1 ms cycle along straight lines, with a contact force whenever the
    tip is pushed into the board, and keeps, independently, the log the task should keep."""

    def __init__(self, task: ReachTask, rng: np.random.Generator) -> None:
        self.task = task
        self.rng = rng
        self.t_s = 0.0
        self.tip_m = np.add(task.center_m, (0.0, 0.0, 0.02))  # 2 cm above the centre of the board
        self._buffer_m = np.zeros(3)  # reused every cycle, as a backend reuses its state arrays
        self.rows: list[tuple[float, float, float, float, bool, bool, float, float]] = []

    def cycle(self, *, clicks: int = 0, engaged: bool = True, scale: float = 0.4) -> None:
        self.t_s += 1e-3
        force_n = STIFFNESS_N_PER_M * max(0.0, BOARD_TOP_M - self.tip_m[2])
        self._buffer_m[:] = self.tip_m
        self.task.record(
            self.t_s, self._buffer_m, engaged=engaged, clicks=clicks, scale=scale, contact_force_n=force_n
        )
        if clicks or self.rows:  # the log starts at the first click
            self.rows.append((self.t_s, *self.tip_m, clicks > 0, engaged, scale, force_n))

    def move_to(self, goal_m: np.ndarray, speed_m_s: float = 0.12, **kw: object) -> None:
        start_m = self.tip_m.copy()
        steps = max(1, math.ceil(np.linalg.norm(goal_m - start_m) / speed_m_s / 1e-3))
        for fraction in np.arange(1, steps + 1) / steps:
            self.tip_m = start_m + fraction * (goal_m - start_m)
            self.cycle(**kw)  # type: ignore[arg-type]

    def miss(self, target_m: np.ndarray) -> np.ndarray:
        direction = self.rng.normal(size=3)
        return target_m + MISS_M * direction / np.linalg.norm(direction)

    def play_trial(self, *, clutch_on: int = 4, push_before_start: bool = False) -> np.ndarray:
        """Reach and click every target of the current trial; a target on the board is pushed into
        the board on the way (a 1 mm press), movement ``clutch_on`` has a clutch in the middle."""
        targets_m = self.task.targets.copy()
        if push_before_start:  # before the first click: not part of the trial
            self.move_to(np.array([*targets_m[0, :2], BOARD_TOP_M - 0.003]))
        self.move_to(targets_m[0])
        self.cycle(clicks=1)
        for k in range(1, len(targets_m)):
            goal_m = self.miss(targets_m[k])
            if k == clutch_on:
                self.move_to((self.tip_m + goal_m) / 2)
                for _ in range(20):
                    self.cycle(engaged=False)
            if np.isclose(targets_m[k, 2], self.task.board_z_m):
                self.move_to(np.array([*goal_m[:2], BOARD_TOP_M - 0.001]))
                for _ in range(50):
                    self.cycle()  # holding the press
            self.move_to(goal_m, scale=0.4 if k < 8 else 0.7)
            self.cycle(clicks=1)
        return targets_m

    def expected_metrics(self, targets_m: np.ndarray, radius_m: float) -> dict[str, float]:
        log = np.array(self.rows, dtype=float)
        time_s = log[:, 0] - log[0, 0]
        metrics = trial_metrics(
            time_s,
            log[:, 1:4] * 1000,
            log[:, 4] != 0,
            log[:, 5] != 0,
            targets_m * 1000,
            target_width=2000 * radius_m,
        )
        return {
            **{k: float(v) for k, v in metrics.as_row().items()},
            "scale": float(np.median(log[:, 6])),
            "force_penalty": force_penalty(time_s, log[:, 7]),
        }


def test_a_trial_produces_start_clicks_end_with_its_metrics_in_mm_and_the_force_penalty() -> None:
    task = ReachTask(ReachTaskConfig(trials=1, seed=1), SCENE)
    (start,) = task.take_events()
    assert (start.kind, start.trial) == ("trial_start", 0)
    assert start.targets == tuple(tuple(t) for t in task.targets.tolist())  # in m
    operator = Operator(task, np.random.default_rng(0))
    targets_m = operator.play_trial(push_before_start=True)
    events = task.take_events()
    assert [e.kind for e in events] == ["click"] * 10 + ["trial_end", "task_done"]
    assert all(e.trial == 0 for e in events)
    assert [e.position for e in events[:10]] == [tuple(row[1:4]) for row in operator.rows if row[4]]
    metrics = events[10].metrics
    expected = operator.expected_metrics(targets_m, task.config.target_radius_m)
    assert set(metrics) == {*TrialMetrics.__dataclass_fields__, "scale", "force_penalty"}
    assert metrics == pytest.approx(expected, rel=1e-12)
    # in mm: every click was 2 mm from its target's centre, inside the 5 mm radius
    assert metrics["target_error"] == pytest.approx(1000 * MISS_M, rel=1e-9)
    assert metrics["target_error_rate"] == 0.0
    assert 30 < metrics["effective_distance"] < 80
    assert metrics["clutches"] == 1.0 and metrics["scale"] == 0.4
    # the presses on the board, and not the harder one before the first click
    assert 0 < metrics["force_penalty"] < STIFFNESS_N_PER_M * 0.001
    assert task.done and task.view().done


def test_the_metrics_become_a_trials_table_row_with_a_force_penalty_column() -> None:
    task = ReachTask(ReachTaskConfig(trials=1, seed=2), SCENE)
    Operator(task, np.random.default_rng(4)).play_trial()
    collector = TrialCollector(user="u1")
    for sequence, occurrence in enumerate(task.take_events()):
        event = TaskEvent(
            sender="f",
            seq=sequence,
            t_s=1.0,
            kind=occurrence.kind,
            trial=occurrence.trial,
            targets=occurrence.targets,
            position=occurrence.position,
            metrics=occurrence.metrics,
        )
        collector.on_event(decode(encode(event), TaskEvent))  # as it travels
    (row,) = csv.DictReader(io.StringIO(format_rows(collector.rows)))
    assert list(row)[: len(TRIAL_COLUMNS)] == list(TRIAL_COLUMNS) and "force_penalty" in row
    assert float(row["force_penalty"]) > 0
    assert float(row["target_error"]) == pytest.approx(1000 * MISS_M, rel=1e-9)  # mm
    assert (row["scale"], row["clutches"]) == ("0.4", "1")


def test_the_tip_position_is_copied_not_kept() -> None:
    task = ReachTask(ReachTaskConfig(), SCENE)
    tip_m = np.array(task.targets[0])
    task.record(0.001, tip_m, engaged=True, clicks=1, scale=1.0, contact_force_n=0.0)
    for k in range(1, 4):
        tip_m += 0.001  # the caller's buffer changes in place
        task.record(0.001 * (k + 1), tip_m, engaged=True, clicks=0, scale=1.0, contact_force_n=0.0)
    logged_m = np.array(list(task._log))[:, POSITION]
    np.testing.assert_allclose(logged_m - logged_m[0], np.arange(4)[:, None] * np.full(3, 0.001), atol=1e-12)


def test_the_next_trial_has_new_targets_and_its_own_log_then_the_task_is_done() -> None:
    task = ReachTask(ReachTaskConfig(trials=2, seed=5), SCENE)
    task.take_events()
    operator = Operator(task, np.random.default_rng(2))
    first_m = operator.play_trial()
    events = task.take_events()
    assert [(e.kind, e.trial) for e in events[-2:]] == [("trial_end", 0), ("trial_start", 1)]
    first_end, first_expected = events[-2], operator.expected_metrics(first_m, task.config.target_radius_m)
    second_m = np.array(events[-1].targets)
    np.testing.assert_array_equal(second_m, task.targets)
    assert not np.allclose(second_m, first_m) and not task.done
    operator.rows.clear()  # the task's log restarts at the next trial's first click
    for _ in range(5):
        operator.cycle(scale=1.0)  # samples before the first click are not logged
    operator.play_trial(clutch_on=99)
    events = task.take_events()
    assert [(e.kind, e.trial) for e in events[-2:]] == [("trial_end", 1), ("task_done", 1)]
    assert events[-2].metrics == pytest.approx(
        operator.expected_metrics(second_m, task.config.target_radius_m), rel=1e-12
    )
    assert events[-2].metrics["clutches"] == 0.0
    # the first trial's metrics, computed only now, on first read, come from its own log and targets
    assert first_end.metrics == pytest.approx(first_expected, rel=1e-12)
    assert first_end.metrics["clutches"] == 1.0
    assert task.done
    operator.cycle(clicks=1)  # once done, nothing more happens
    assert task.take_events() == [] and task.clicks_total == 20


def test_unlimited_trials() -> None:
    task = ReachTask(ReachTaskConfig(trials=0, seed=6), SCENE)
    task.take_events()
    operator = Operator(task, np.random.default_rng(3))
    for trial in range(3):
        operator.play_trial()
        events = task.take_events()
        assert [(e.kind, e.trial) for e in events[-2:]] == [("trial_end", trial), ("trial_start", trial + 1)]
        assert not task.done
    assert task.clicks_total == 30


def test_first_trial_numbers_the_events_and_the_view_and_trials_still_counts_them() -> None:
    task = ReachTask(ReachTaskConfig(trials=2, first_trial=5, seed=5), SCENE)
    assert [(e.kind, e.trial) for e in task.take_events()] == [("trial_start", 5)]
    assert (task.view().trial, task.view().n_targets) == (5, 10)
    operator = Operator(task, np.random.default_rng(2))
    for trial, then in ((5, ("trial_start", 6)), (6, ("task_done", 6))):
        operator.play_trial()
        *clicks, end, after = task.take_events()
        assert {(e.kind, e.trial) for e in clicks} == {("click", trial)} and len(clicks) == 10
        assert (end.kind, end.trial) == ("trial_end", trial) and "force_penalty" in end.metrics
        assert (after.kind, after.trial) == then
        assert task.done == (trial == 6) and task.view().done == task.done
        assert task.done or task.view().trial == 6


def test_view_shows_the_current_and_next_target_in_m() -> None:
    task = ReachTask(ReachTaskConfig(trials=1, seed=7), SCENE)
    targets_m = task.targets.copy()
    view = task.view()
    assert task.view() is view  # built once, until a click or a new trial changes it
    assert (view.trial, view.target_index, view.clicks, view.done) == (0, 0, 0, False)
    assert view.target == tuple(targets_m[0]) and view.next_target == tuple(targets_m[1])
    assert view.target_radius == 0.005
    for k, target_m in enumerate(targets_m[:9]):
        _reach_and_click(task, target_m, k * 0.01)
        view = task.view()
        assert (view.target_index, view.clicks) == (k + 1, k + 1)
    assert view.target == tuple(targets_m[9]) and view.next_target is None
    _reach_and_click(task, targets_m[9], 1.0)
    view = task.view()
    assert view.done and view.target == task.center_m and view.clicks == 10


# ---- configuration -------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"n_targets": 9}, "n_targets must be even and ≥ 2"),
        ({"n_targets": 0}, "n_targets must be even and ≥ 2"),
        ({"trials": -1}, "trials must be ≥ 0 (0 = unlimited), got -1"),
        ({"first_trial": -1}, "first_trial must be ≥ 0, got -1"),
        ({"target_radius_m": 0.0}, "target_radius_m must be a finite length > 0 m, got 0.0"),
        ({"target_radius_m": math.nan}, "target_radius_m must be a finite length > 0 m, got nan"),
        ({"ring_diameter_m": 0.01}, "ring_diameter_m must exceed 2·target_radius_m = 0.01 m"),
        ({"min_height_m": 0.03, "max_height_m": 0.02}, "need 0 ≤ min_height_m ≤ max_height_m"),
        ({"min_height_m": -0.01}, "need 0 ≤ min_height_m ≤ max_height_m"),
    ],
)
def test_config_validation(kwargs: dict, match: str) -> None:
    with pytest.raises(ValueError, match=re.escape(match)):
        ReachTaskConfig(**kwargs)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"ring_diameter_m": 0.092}, "ring_diameter_m = 0.092 puts targets 0.0510 m from the centre"),
        ({"max_height_m": 0.051}, "max_height_m = 0.051 raises targets to z = -0.1140 m, above the task box"),
    ],
)
def test_targets_that_would_leave_the_board_or_box_are_refused(kwargs: dict, match: str) -> None:
    ReachTask(ReachTaskConfig(ring_diameter_m=0.09, max_height_m=0.05), SCENE)  # the limits fit
    with pytest.raises(ValueError, match=re.escape(match)):
        ReachTask(ReachTaskConfig(**kwargs), SCENE)
