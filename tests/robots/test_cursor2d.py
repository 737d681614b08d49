"""The cursor2d backend and its Fitts task: ring geometry, trial events, metrics, clamping."""

from __future__ import annotations

import math

import numpy as np
import pytest

from modeling.metrics import trial_metrics
from robots.base import Setpoint
from robots.cursor2d.backend import Cursor2D
from robots.cursor2d.config import Cursor2DConfig
from robots.cursor2d.task import FittsTask, ring_targets
from teleop_core.messages import TaskEvent, decode, encode

D_PX = 222.0


# ---- geometry ------------------------------------------------------------------------------------


@pytest.mark.parametrize(("theta0", "direction"), [(0.0, 1), (1.234, -1), (5.9, 1)])
def test_ring_follows_the_readme_rule(theta0: float, direction: int) -> None:
    centre = (1280.0, 540.0)
    targets = ring_targets(centre, D_PX, n=10, theta0=theta0, direction=direction)
    assert targets.shape == (10, 2)
    # every centre on the circle of diameter D
    np.testing.assert_allclose(np.hypot(*(targets - centre).T), D_PX / 2, atol=1e-9)
    # successive distances alternate D (even → odd k) and D·sin 72° (odd → even k)
    steps = np.linalg.norm(np.diff(targets, axis=0), axis=1)
    np.testing.assert_allclose(steps[0::2], D_PX, atol=1e-9)
    np.testing.assert_allclose(steps[1::2], D_PX * math.sin(math.radians(72)), atol=1e-9)
    # diametric pairs: k and k + 1 (k even) are mirror images through the centre
    np.testing.assert_allclose(
        targets[0::2] + targets[1::2], np.tile(2 * np.array(centre), (5, 1)), atol=1e-9
    )
    # the first target is at θ0, and each pair axis turns 36° in the trial's direction
    assert targets[0] == pytest.approx(
        (centre[0] + 111 * math.cos(theta0), centre[1] + 111 * math.sin(theta0))
    )
    angles = np.arctan2(targets[0::2, 1] - centre[1], targets[0::2, 0] - centre[0])
    turns = np.angle(np.exp(1j * np.diff(angles)))
    np.testing.assert_allclose(turns, direction * math.radians(36), atol=1e-9)


def test_ring_visits_every_direction_once() -> None:
    targets = ring_targets((0.0, 0.0), 2.0, n=10, theta0=0.0, direction=1)
    angles = np.sort(np.round(np.degrees(np.arctan2(targets[:, 1], targets[:, 0])) % 360, 6))
    np.testing.assert_allclose(angles, np.arange(0, 360, 36), atol=1e-6)


def test_task_centres_the_ring_on_the_canvas_and_draws_orientation_per_seed() -> None:
    task = FittsTask(Cursor2DConfig(trials=1, seed=3))
    assert task.center_px == (1280.0, 540.0)
    other = FittsTask(Cursor2DConfig(trials=1, seed=4))
    assert not np.allclose(task.targets, other.targets)
    np.testing.assert_array_equal(task.targets, FittsTask(Cursor2DConfig(trials=1, seed=3)).targets)
    odd = FittsTask(Cursor2DConfig(canvas_width_px=2501.0, canvas_height_px=1051.0))
    assert odd.center_px == (1250.0, 525.0)  # screen // 2, as the authors' game


# ---- a whole trial -------------------------------------------------------------------------------


class Driver:
    """Applies setpoints to a backend and keeps, independently, the log the task should keep."""

    def __init__(self, backend: Cursor2D) -> None:
        self.backend = backend
        self.t_s = 0.0
        self.clicks = 0
        self.log: list[tuple[float, float, float, bool, bool]] = []  # time, x, y, click, engaged

    def apply(
        self, x: float, y: float, *, click: int = 0, engaged: bool = True, scale: float = 1.0
    ) -> Setpoint:
        self.t_s += 0.0107
        self.clicks += click
        applied = self.backend.apply(
            Setpoint(position=(x, y, 0.0), clicks=self.clicks, engaged=engaged, scale=scale), self.t_s
        )
        self.backend.step(0.0107, self.t_s)  # one control cycle per setpoint: the task logs there
        if click:
            self.log.append((self.t_s, x, y, True, engaged))
        elif self.log:
            self.log.append((self.t_s, x, y, False, engaged))
        return applied

    def move(self, start: np.ndarray, goal: np.ndarray, steps: int, **kw: object) -> None:
        for f in np.linspace(0, 1, steps + 1)[1:]:
            self.apply(*(start + f * (goal - start)), **kw)  # type: ignore[arg-type]

    def expected_metrics(self, targets: np.ndarray) -> dict[str, float]:
        log = np.array([row[:3] for row in self.log])
        flags = np.array([row[3:] for row in self.log], dtype=bool)
        metrics = trial_metrics(log[:, 0] - log[0, 0], log[:, 1:3], flags[:, 0], flags[:, 1], targets)
        return {k: float(v) for k, v in metrics.as_row().items()}


def _play_trial(driver: Driver, targets: np.ndarray, rng: np.random.Generator, *, clutch_on: int = 4) -> None:
    """From the current position to target 0, click, then each next target with a click; movement
    ``clutch_on`` has a clutch in the middle; end points miss the centre a little."""
    position = np.array(driver.backend.state().position[:2])
    driver.move(position, targets[0], 5)
    driver.apply(*targets[0], click=1)
    position = targets[0]
    for k in range(1, 10):
        goal = targets[k] + rng.normal(scale=4.0, size=2)
        middle = (position + goal) / 2
        driver.move(position, middle, 7)
        if k == clutch_on:
            for _ in range(4):
                driver.apply(*middle, engaged=False)
        driver.move(middle, goal, 7 + k)
        driver.apply(*goal, click=1)
        position = goal


def test_a_trial_produces_start_ten_clicks_end_with_its_metrics_then_done() -> None:
    backend = Cursor2D(Cursor2DConfig(trials=1, seed=1))
    (start,) = backend.take_events()
    assert start.kind == "trial_start" and start.trial == 0
    targets = backend.task.targets.copy()
    assert start.targets == tuple((float(x), float(y), 0.0) for x, y in targets)
    driver = Driver(backend)
    driver.apply(1280.0, 540.0)  # the first setpoint sets the click baseline
    _play_trial(driver, targets, np.random.default_rng(0))
    events = backend.take_events()
    kinds = [e.kind for e in events]
    assert kinds == ["click"] * 10 + ["trial_end", "task_done"]
    assert all(e.trial == 0 for e in events)
    click_rows = [row for row in driver.log if row[3]]
    assert [e.position for e in events[:10]] == [(x, y, 0.0) for _, x, y, _, _ in click_rows]
    metrics = events[10].metrics
    expected = driver.expected_metrics(targets)
    assert set(metrics) == {*expected, "scale"}
    for key, value in expected.items():
        assert metrics[key] == pytest.approx(value, rel=1e-12), key
    assert metrics["clutches"] == 1.0
    assert metrics["scale"] == 1.0
    assert backend.finished and backend.task.done
    assert backend.state().task.done  # type: ignore[union-attr]


def test_task_done_is_reported_once_and_later_clicks_are_ignored() -> None:
    backend = Cursor2D(Cursor2DConfig(trials=1, seed=2))
    backend.take_events()
    driver = Driver(backend)
    driver.apply(0.0, 0.0)
    _play_trial(driver, backend.task.targets.copy(), np.random.default_rng(1))
    assert backend.take_events()[-1].kind == "task_done"
    driver.apply(10.0, 10.0, click=1)
    driver.apply(20.0, 10.0, click=1)
    assert backend.take_events() == []
    assert backend.task.clicks_total == 10


def test_the_next_trial_starts_with_a_new_ring_and_its_own_log() -> None:
    backend = Cursor2D(Cursor2DConfig(trials=2, seed=5))
    backend.take_events()
    first_targets = backend.task.targets.copy()
    driver = Driver(backend)
    driver.apply(1280.0, 540.0)
    _play_trial(driver, first_targets, np.random.default_rng(2))
    events = backend.take_events()
    assert [e.kind for e in events[-2:]] == ["trial_end", "trial_start"]
    first_end, first_expected = events[-2], driver.expected_metrics(first_targets)
    assert events[-1].trial == 1 and not backend.finished
    second_targets = np.array([t[:2] for t in events[-1].targets])
    np.testing.assert_array_equal(second_targets, backend.task.targets)
    assert not np.allclose(second_targets, first_targets)
    driver.log.clear()  # the task's log restarts at the next trial's first click
    for _ in range(3):
        driver.apply(1280.0, 540.0)  # samples before the first click are not logged
    _play_trial(driver, second_targets, np.random.default_rng(3), clutch_on=99)
    events = backend.take_events()
    assert [e.kind for e in events[-2:]] == ["trial_end", "task_done"]
    assert events[-2].trial == 1 and events[-1].trial == 1
    expected = driver.expected_metrics(second_targets)
    assert events[-2].metrics["clutches"] == 0.0
    for key, value in expected.items():
        assert events[-2].metrics[key] == pytest.approx(value, rel=1e-12), key
    # the first trial's metrics, computed only now, on first read, come from its own log and ring
    for key, value in first_expected.items():
        assert first_end.metrics[key] == pytest.approx(value, rel=1e-12), key
    assert first_end.metrics["clutches"] == 1.0
    assert backend.finished


def test_unlimited_trials() -> None:
    backend = Cursor2D(Cursor2DConfig(trials=0, seed=6))
    backend.take_events()
    driver = Driver(backend)
    driver.apply(1280.0, 540.0)
    for trial in range(3):
        _play_trial(driver, backend.task.targets.copy(), np.random.default_rng(trial))
        events = backend.take_events()
        assert [e.kind for e in events[-2:]] == ["trial_end", "trial_start"]
        assert events[-1].trial == trial + 1
        assert not backend.finished
    assert backend.task.clicks_total == 30


def test_first_trial_numbers_the_events_and_the_view_and_trials_still_counts_them() -> None:
    """A session split over follower processes: this one runs its trials 3 and 4, two of them."""
    backend = Cursor2D(Cursor2DConfig(trials=2, first_trial=3, seed=8))
    (start,) = backend.take_events()
    assert (start.kind, start.trial) == ("trial_start", 3)
    view = backend.state().task
    assert view is not None and (view.trial, view.n_targets, view.done) == (3, 10, False)
    driver = Driver(backend)
    driver.apply(1280.0, 540.0)
    _play_trial(driver, backend.task.targets.copy(), np.random.default_rng(4))
    events = backend.take_events()
    assert {e.trial for e in events[:-1]} == {3} and events[-1].kind == "trial_start"
    assert events[-2].kind == "trial_end" and events[-2].metrics["clutches"] == 1.0
    assert events[-1].trial == 4 and backend.state().task.trial == 4  # type: ignore[union-attr]
    assert not backend.finished
    _play_trial(driver, backend.task.targets.copy(), np.random.default_rng(5))
    events = backend.take_events()
    assert [(e.kind, e.trial) for e in events[-2:]] == [("trial_end", 4), ("task_done", 4)]
    assert backend.finished and backend.state().task.done  # type: ignore[union-attr]
    # the same seed draws the same rings whatever the trials are called
    same = Cursor2D(Cursor2DConfig(trials=2, seed=8))
    np.testing.assert_array_equal(same.task.targets, np.array([t[:2] for t in start.targets]))


def test_view_shows_the_current_and_next_target() -> None:
    backend = Cursor2D(Cursor2DConfig(trials=1, seed=7))
    targets = backend.task.targets
    view = backend.state().task
    assert view is not None
    assert (view.trial, view.target_index, view.clicks, view.done) == (0, 0, 0, False)
    assert view.target == (float(targets[0, 0]), float(targets[0, 1]), 0.0)
    assert view.next_target == (float(targets[1, 0]), float(targets[1, 1]), 0.0)
    assert view.target_radius == 20.0
    driver = Driver(backend)
    driver.apply(0.0, 0.0)
    for _ in range(9):
        driver.apply(0.0, 0.0, click=1)
    view = backend.state().task
    assert view.target_index == 9 and view.next_target is None and view.clicks == 9  # type: ignore[union-attr]


def test_the_instrument_starts_at_the_centre_and_reset_restarts() -> None:
    backend = Cursor2D(Cursor2DConfig(trials=1, seed=0))
    assert backend.state().position == (1280.0, 540.0, 0.0)
    Driver(backend).apply(100.0, 100.0)
    backend.reset(5.0)
    assert backend.state().position == (1280.0, 540.0, 0.0)
    assert [e.kind for e in backend.take_events()] == ["trial_start"]


# ---- clamping and clicks -------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("position", "clamped"),
    [((-5.0, 500.0), (0.0, 500.0)), ((3000.0, 2000.0), (2560.0, 1080.0)), ((10.0, -1.0), (10.0, 0.0))],
)
def test_canvas_clamping_is_flagged(position: tuple[float, float], clamped: tuple[float, float]) -> None:
    backend = Cursor2D(Cursor2DConfig())
    applied = backend.apply(Setpoint(position=(*position, 0.0)), 0.0)
    assert applied.position == (*clamped, 0.0)
    state = backend.state()
    assert state.position == (*clamped, 0.0) and state.flags == ("clamped",)
    backend.apply(Setpoint(position=(2560.0, 0.0, 0.0)), 0.01)  # on the edge is inside
    assert backend.state().flags == ()


def test_z_is_dropped() -> None:
    backend = Cursor2D(Cursor2DConfig())
    assert backend.apply(Setpoint(position=(5.0, 6.0, 7.0)), 0.0).position == (5.0, 6.0, 0.0)
    assert backend.state().flags == ()


def test_the_first_click_count_seen_is_only_a_baseline() -> None:
    backend = Cursor2D(Cursor2DConfig())
    backend.take_events()
    for now_s, clicks in ((0.0, 42), (0.01, 42), (0.02, 43), (0.03, 40)):  # 40: a count that goes back
        backend.apply(Setpoint(position=(0.0, 0.0, 0.0), clicks=clicks), now_s)
        backend.step(0.01, now_s)
        assert [e.kind for e in backend.take_events()] == (["click"] if clicks == 43 else []), now_s


@pytest.mark.filterwarnings("ignore:divide by zero:RuntimeWarning")  # modeling.metrics, see the report
def test_several_clicks_in_one_setpoint() -> None:
    backend = Cursor2D(Cursor2DConfig(trials=1, seed=8))
    backend.take_events()
    targets = backend.task.targets
    driver = Driver(backend)
    driver.apply(1280.0, 540.0)
    driver.apply(*targets[0], click=1)
    driver.move(targets[0], targets[1], 5)
    driver.apply(*targets[1], click=2)  # two clicks take effect in one sample
    events = backend.take_events()
    assert [e.kind for e in events] == ["click"] * 3
    assert events[1].position == events[2].position
    assert backend.task.clicks_in_trial == 3
    times = [row[0] for row in backend.task._log]
    assert np.all(np.diff(times) > 0)  # the second click row is a hair later
    # finish the trial: the metrics are still computed, with an undefined efficiency (a one-row
    # segment has no path) that goes out on the wire as null
    for k in range(3, 10):
        driver.move(targets[k - 1], targets[k], 5)
        driver.apply(*targets[k], click=1)
    end = next(e for e in backend.take_events() if e.kind == "trial_end")
    assert math.isinf(end.metrics["translation_efficiency"])
    assert math.isfinite(end.metrics["throughput"])
    event = TaskEvent(sender="f", seq=1, t_s=1.0, kind=end.kind, trial=end.trial, metrics=end.metrics)
    assert decode(encode(event), TaskEvent).metrics["translation_efficiency"] is None


@pytest.mark.filterwarnings("ignore:divide by zero:RuntimeWarning")
def test_a_setpoint_with_more_clicks_than_left_ends_the_trial_and_starts_the_next() -> None:
    backend = Cursor2D(Cursor2DConfig(trials=2, seed=9))
    backend.take_events()
    driver = Driver(backend)
    driver.apply(1280.0, 540.0)
    for _ in range(8):
        driver.apply(1280.0, 540.0, click=1)
    driver.apply(1290.0, 540.0)
    driver.apply(1300.0, 540.0, click=3)  # clicks 9 and 10 end trial 0, click 11 is trial 1's first
    kinds = [(e.kind, e.trial) for e in backend.take_events()]
    assert kinds[-5:] == [("click", 0), ("click", 0), ("trial_end", 0), ("trial_start", 1), ("click", 1)]
    assert backend.task.clicks_in_trial == 1 and backend.task.clicks_total == 11


def test_engaged_and_scale_are_logged() -> None:
    backend = Cursor2D(Cursor2DConfig(trials=1, seed=10))
    backend.take_events()
    driver = Driver(backend)
    driver.apply(0.0, 0.0)
    for k in range(10):
        driver.apply(100.0 + 10 * k, 500.0, scale=0.4)
        driver.apply(100.0 + 10 * k, 505.0, scale=0.4, engaged=k % 3 != 0)
        driver.apply(100.0 + 10 * k + 5, 505.0, click=1, scale=0.4 if k < 6 else 0.7)
    end = backend.take_events()[-2]
    assert end.kind == "trial_end"
    assert end.metrics["scale"] == 0.4  # the median over the trial's rows
    assert end.metrics["clutches"] == 3.0  # disengaged at k = 3, 6, 9 (k = 0 is before the log)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"canvas_width_px": 0.0}, "canvas"),
        ({"target_width_px": 0.0}, "target_width_px"),
        ({"target_width_px": 300.0}, "target_width_px"),
        ({"ring_diameter_px": 2000.0}, "ring_diameter_px"),
        ({"n_targets": 9}, "n_targets"),
        ({"n_targets": 0}, "n_targets"),
        ({"trials": -1}, "trials"),
        ({"first_trial": -1}, "first_trial must be ≥ 0"),
    ],
)
def test_config_validation(kwargs: dict, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        Cursor2DConfig(**kwargs)


def test_the_task_logs_once_per_control_cycle_however_the_commands_arrive() -> None:
    """Commands bunched within a cycle (a delay line releasing what is due together) change nothing:
    the task logs the cycle, so the metrics equal those of one command per cycle."""
    rng = np.random.default_rng(5)
    single, bunched = Cursor2D(Cursor2DConfig(seed=1)), Cursor2D(Cursor2DConfig(seed=1))
    targets = single.task.targets.copy()
    position, clicks, cycle_s = np.array(single.state().position[:2]), 0, 0.0
    # each movement overshoots its goal by 10 % and comes back, so the OSD is not zero
    fractions = np.concatenate([np.linspace(0, 1.1, 25)[1:], np.linspace(1.1, 1.0, 6)[1:]])
    for k in range(10):
        goal = targets[k] + rng.normal(scale=4.0, size=2)
        previous = 0.0
        for f in fractions:
            cycle_s += 0.01
            clicks += f == fractions[-1]
            point = position + f * (goal - position)
            single.apply(Setpoint(position=(*point, 0.0), clicks=clicks), cycle_s - 0.004)
            burst = np.linspace(previous, f, 1 + int(rng.integers(1, 5)))[1:]  # ends at this cycle's point
            for j, g in enumerate(burst):
                clicked = clicks if j == len(burst) - 1 else clicks - (f == fractions[-1])  # the click last
                between = position + g * (goal - position)
                bunched.apply(Setpoint(position=(*between, 0.0), clicks=clicked), cycle_s - 0.005 + j * 1e-6)
            for backend in (single, bunched):
                backend.step(0.01, cycle_s)
            previous = f
        position = goal
    (one,), (other,) = (
        [e.metrics for e in b.take_events() if e.kind == "trial_end"] for b in (single, bunched)
    )
    assert one == other and one["osd"] > 0.0
