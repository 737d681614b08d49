"""Trial metrics on constructed trials whose values are derived by hand."""

from __future__ import annotations

import math
import re

import numpy as np
import pytest

from modeling.metrics import SIMPSON_RULES, TrialMetrics, _simpson_avg, trial_metrics
from modeling.trials import METRIC_COLUMNS


def _legs(values: np.ndarray, samples: int) -> np.ndarray:
    """Each leg values[i] → values[i + 1] at `samples` even steps (its first row is the start), then
    the last value."""
    fraction = (np.arange(samples) / samples).reshape(1, samples, *([1] * (values.ndim - 1)))
    legs = values[:-1, None] + fraction * (values[1:] - values[:-1])[:, None]
    return np.concatenate([legs.reshape(-1, *values.shape[1:]), values[-1:]])


def _straight_trial(
    click_px: list[tuple[float, float]], click_s: list[float], samples: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(time_s, position, click, clutch) of straight constant-speed moves between click points."""
    time_s = _legs(np.asarray(click_s, float), samples)
    click = np.arange(time_s.size) % samples == 0
    return time_s, _legs(np.asarray(click_px, float), samples), click, np.ones_like(click)


def _alternating_trial(
    offset_px: float, samples: int = 20
) -> tuple[tuple[np.ndarray, ...], dict[str, float]]:
    """Back and forth between x = 0 and x = D, every end click `offset_px` to the +x side of its goal.

    End points in the goal frame (x' along start → goal) are +δ, −δ, +δ, −δ (the x = 0 ends sit at
    +δ, i.e. short of the goal), so σx' = δ and σy' = 0 and every quantity has a closed form.
    """
    reach_px, delta = 200.0, offset_px
    targets = np.array([(0, 0), (reach_px, 0)] * 2 + [(0, 0)], float)
    ends = [(0, 0)] + [(reach_px + delta, 0), (delta, 0)] * 2
    log = _straight_trial(ends, [0.0, 1.0, 2.0, 3.0, 4.0], samples)
    distance = np.array([reach_px + delta, reach_px, reach_px, reach_px])
    start_to_goal = np.array([reach_px, reach_px + delta, reach_px - delta, reach_px + delta])
    effective_distance = reach_px + delta / 4
    expected = {
        "movement_time_s": 1.0,
        "target_error": delta,
        "effective_distance": effective_distance,
        "effective_width": 4.133 * delta,
        "throughput": math.log2(effective_distance / (4.133 * delta) + 1),
        "throughput_nominal": math.log2(reach_px / 40 + 1),
        "movement_speed": effective_distance,
        # the path is summed over the segment rows only, which stop one step short of the end
        "translation_efficiency": float(np.mean(start_to_goal / (distance * (samples - 1) / samples))),
    }
    return (*log, targets), expected


@pytest.mark.parametrize("simpson", SIMPSON_RULES)
def test_constructed_end_points_give_closed_form_metrics(simpson: str) -> None:
    log, expected = _alternating_trial(offset_px=10.0)
    metrics = trial_metrics(*log, simpson=simpson).as_row()
    assert {name: metrics[name] for name in expected} == pytest.approx(expected, rel=1e-12)
    assert metrics["effective_difficulty"] == pytest.approx(expected["throughput"], rel=1e-12)
    assert metrics["target_error_rate"] == 0.0


def test_nominal_throughput_ignores_the_end_point_scatter() -> None:
    tight, loose = (trial_metrics(*_alternating_trial(offset_px)[0]) for offset_px in (2.0, 15.0))
    assert tight.throughput_nominal == loose.throughput_nominal
    assert tight.throughput > loose.throughput  # a tighter scatter means a smaller We


@pytest.mark.parametrize(("offset_px", "rate"), [(20.0, 0.0), (20.5, 100.0)])
def test_error_rate_counts_end_points_beyond_the_target_radius(offset_px: float, rate: float) -> None:
    metrics = trial_metrics(*_alternating_trial(offset_px)[0], target_width=40.0)
    assert metrics.target_error_rate == rate  # exactly on the rim (20 px) still hits


def test_metrics_do_not_depend_on_where_or_in_which_direction_the_task_is() -> None:
    rng = np.random.default_rng(7)
    angles = np.arange(8) * 3 * np.pi / 8
    targets = 300 + 150 * np.column_stack([np.cos(angles), np.sin(angles)])
    ends = targets + rng.normal(0, 8, targets.shape)
    time_s, position, click, clutch = _straight_trial(list(ends), list(np.cumsum(rng.uniform(0.5, 1, 8))), 30)
    position += rng.normal(0, 2, position.shape)  # wobble, so OSD and efficiency are non-trivial
    rotation = np.array([[np.cos(0.7), -np.sin(0.7)], [np.sin(0.7), np.cos(0.7)]])

    def moved(points: np.ndarray) -> np.ndarray:
        return points @ rotation.T + (-1000.0, 40.0)

    original = trial_metrics(time_s, position, click, clutch, targets).as_row()
    rotated = trial_metrics(time_s, moved(position), click, clutch, moved(targets)).as_row()
    assert rotated == pytest.approx(original, rel=1e-9)


def _osd(distance_px: np.ndarray, time_s: np.ndarray, simpson: str) -> float:
    """OSD of one movement whose segment runs along the x-axis with the goal at the origin."""
    position = np.column_stack([np.append(distance_px, 0.0), np.zeros(distance_px.size + 1)])
    click = np.zeros(distance_px.size + 1, bool)
    click[[0, -1]] = True
    time_s = np.append(time_s, time_s[-1] + 0.01)
    return trial_metrics(time_s, position, click, np.ones_like(click), np.zeros((2, 2)), simpson=simpson).osd


@pytest.mark.parametrize("simpson", SIMPSON_RULES)
@pytest.mark.parametrize("samples", [40, 41])
def test_osd_of_a_retreat_is_the_distance_added(simpson: str, samples: int) -> None:
    # r grows linearly in t: the gradient is exact (even one-sided) and Simpson integrates the
    # constant rate exactly, on an irregular grid and for either parity.
    time_s = np.cumsum(np.random.default_rng(samples).uniform(0.005, 0.015, samples))
    distance_px = 50.0 + 120.0 * (time_s - time_s[0])
    assert _osd(distance_px, time_s, simpson) == pytest.approx(distance_px[-1] - distance_px[0], rel=1e-12)
    assert _osd(distance_px[::-1].copy(), time_s, simpson) == 0.0  # approaching never adds


@pytest.mark.parametrize("simpson", SIMPSON_RULES)
def test_osd_of_an_overshoot_and_return_counts_the_overshoot_once(simpson: str) -> None:
    # Approach at v, pass the goal by o, come back to it. Only the outward leg moves away from the
    # goal, so OSD = o, not 2o. Sampled at step h, the central difference smears each of the two
    # kinks in r(t) over one sample; a Simpson weight is at most 4h/3, so |OSD − o| ≤ 8vh/3.
    speed_px_s, step_s, overshoot_px = 100.0, 0.01, 30.0
    x_px = np.concatenate([np.arange(-100, 0, 1.0), np.arange(0, 30, 1.0), np.arange(30, 0, -1.0)])
    time_s = np.arange(x_px.size) * step_s  # 1 px per 10 ms = 100 px/s
    assert abs(_osd(np.abs(x_px), time_s, simpson) - overshoot_px) <= 8 / 3 * speed_px_s * step_s


@pytest.mark.parametrize("samples", [6, 7, 50, 51])
def test_old_avg_simpson_on_a_parabola(samples: int) -> None:
    # Simpson is exact for x²; for an even count the old rule averages in two trapezoids of unit
    # width, each overestimating ∫x² by h³/6 = 1/6.
    x = np.arange(samples, dtype=float)
    exact = (samples - 1) ** 3 / 3
    assert _simpson_avg(x**2, x) == pytest.approx(exact + (samples % 2 == 0) / 6, rel=1e-13)


def test_old_avg_simpson_is_exact_for_a_line_on_an_irregular_grid() -> None:
    x = np.cumsum(np.random.default_rng(1).uniform(0.5, 1.5, 12))
    assert _simpson_avg(3 * x + 2, x) == pytest.approx(1.5 * (x[-1] ** 2 - x[0] ** 2) + 2 * (x[-1] - x[0]))


@pytest.mark.parametrize(
    ("engaged", "clutches"),
    [
        ([1, 1, 0, 0, 1, 0, 1, 1, 0], 3),  # a release on the last row counts
        ([0, 1, 1, 1, 1, 1, 1, 1, 1], 0),  # starting disengaged is no transition
        ([1, 1, 1, 1, 1, 1, 1, 1, 1], 0),
    ],
)
def test_clutches_count_engaged_to_disengaged_transitions(engaged: list[int], clutches: int) -> None:
    time_s, position, click, _ = _straight_trial([(0, 0), (100, 0)], [0.0, 1.0], samples=8)
    metrics = trial_metrics(time_s, position, click, np.array(engaged, bool), np.array([(0, 0), (100, 0)]))
    assert metrics.clutches == clutches


def test_row_has_the_table_columns_as_plain_python_numbers() -> None:
    row = trial_metrics(*_alternating_trial(offset_px=10.0)[0]).as_row()
    assert list(row) == [field for field in TrialMetrics.__dataclass_fields__]
    assert set(METRIC_COLUMNS) <= set(row)
    # numpy scalars would be written as "np.float64(…)" by the trials table
    assert {name: type(value) for name, value in row.items()} == {
        name: int if name == "clutches" else float for name in row
    }
    assert row["total_error"] == row["osd"] + row["target_error"]


def _valid_log() -> dict[str, np.ndarray]:
    time_s, position, click, clutch = _straight_trial([(0, 0), (100, 0), (100, 100)], [0.0, 1.0, 2.0], 4)
    return {"time_s": time_s, "position": position, "click": click, "clutch": clutch, "targets": np.eye(3, 2)}


@pytest.mark.parametrize(
    ("name", "broken", "message"),
    [
        ("time_s", lambda a: a[:, None], "time_s: expected a 1-D array of the N row times, got shape (9, 1)"),
        ("position", lambda a: np.hstack([a, a[:, :1]]), "position: expected shape (9, 2), got (9, 3)"),
        ("clutch", lambda a: a[:-1], "clutch: expected shape (9,), got (8,)"),
        ("click", lambda a: a.astype(int), "click: expected a bool array, got dtype int64"),
        ("click", lambda a: a & (np.arange(9) < 4), "expected at least 2 click rows (one movement), got 1"),
        ("targets", lambda a: a[:2], "targets: expected at least 3 rows (one per click), got 2"),
        ("targets", lambda a: a[:, 0], "targets: expected shape (K, 2), got (3,)"),
        ("position", lambda a: np.where(np.arange(9)[:, None] == 2, np.nan, a), "got [nan nan] in row 2"),
        (
            "time_s",
            lambda a: np.where(np.arange(9) == 3, a[2], a),
            "strictly increasing; row 3 has 0.5 after 0.5",
        ),
    ],
)
def test_bad_input_names_the_argument_and_the_values(name: str, broken, message: str) -> None:
    log = _valid_log()
    log[name] = broken(log[name])
    with pytest.raises(ValueError, match=re.escape(message)):
        trial_metrics(**log)


@pytest.mark.parametrize(
    ("options", "message"),
    [
        ({"simpson": "trapezoid"}, "simpson must be one of ('cartwright', 'avg'), got 'trapezoid'"),
        ({"target_width": 0.0}, "target_width must be a finite length > 0, got 0.0"),
    ],
)
def test_bad_options_are_rejected(options: dict, message: str) -> None:
    with pytest.raises(ValueError, match=re.escape(message)):
        trial_metrics(**_valid_log(), **options)
