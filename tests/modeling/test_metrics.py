"""Trial metrics (2-D and 3-D) and the force penalty on constructed trials whose values are derived by hand."""

from __future__ import annotations

import itertools
import math
import re

import numpy as np
import pytest

from modeling.metrics import SIMPSON_RULES, TrialMetrics, _simpson_avg, force_penalty, trial_metrics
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
        (
            "position",
            lambda a: np.hstack([a, a]),
            "position: expected shape (9, 2) or (9, 3), got (9, 4)",
        ),
        ("position", lambda a: np.hstack([a, a[:, :1]]), "targets: expected shape (K, 3), got (3, 2)"),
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
        (
            {"normal": (0, 0, 0)},
            "normal: expected a finite nonzero 3-vector (the task surface's normal), got [0",
        ),
        ({"normal": (0, 1)}, "nonzero 3-vector (the task surface's normal), got [0.0, 1.0]"),
        ({"normal": (0, np.nan, 1)}, "nonzero 3-vector (the task surface's normal), got [0.0, nan, 1.0]"),
    ],
)
def test_bad_options_are_rejected(options: dict, message: str) -> None:
    with pytest.raises(ValueError, match=re.escape(message)):
        trial_metrics(**_valid_log(), **options)


# ---- 3-D trials ------------------------------------------------------------------------------------


def _rotation_3d(seed: int) -> np.ndarray:
    q, r = np.linalg.qr(np.random.default_rng(seed).normal(size=(3, 3)))
    q *= np.sign(np.diag(r))  # a uniformly random orthogonal matrix...
    return q * np.linalg.det(q)  # ...made proper (det +1)


def _wobbly_trial(dims: int, seed: int = 7) -> tuple[np.ndarray, ...]:
    """Eight moves between scattered targets with noisy end points and a wobbly path (OSD > 0)."""
    rng = np.random.default_rng(seed)
    targets = rng.uniform(-60, 60, (8, dims))
    ends = targets + rng.normal(0, 4, targets.shape)
    time_s, position, click, clutch = _straight_trial(list(ends), list(np.cumsum(rng.uniform(0.5, 1, 8))), 30)
    position += rng.normal(0, 1, position.shape)
    clutch[rng.choice(clutch.size, 5, replace=False)] = False
    return time_s, position, click, clutch, targets


def test_a_planar_trial_turned_anywhere_in_3d_gives_its_2d_metrics() -> None:
    time_s, position, click, clutch, targets = _wobbly_trial(dims=2)
    planar = trial_metrics(time_s, position, click, clutch, targets).as_row()
    assert planar["osd"] > 0 and planar["clutches"] > 0  # every metric is exercised
    # on the surface z = 0 with the default normal +z, the 3-D frame is the published one, bit for bit
    flat = trial_metrics(time_s, _in_plane(position), click, clutch, _in_plane(targets)).as_row()
    assert flat == planar
    for seed in range(3):
        rotation = _rotation_3d(seed)
        turned = trial_metrics(
            time_s,
            _turned(position, rotation),
            click,
            clutch,
            _turned(targets, rotation),
            normal=rotation[:, 2],  # the plane's normal turns with it
        ).as_row()
        assert turned == pytest.approx(planar, rel=1e-9)


def _in_plane(points_2d: np.ndarray) -> np.ndarray:
    return np.pad(points_2d, ((0, 0), (0, 1)))


def _turned(points_2d: np.ndarray, rotation: np.ndarray) -> np.ndarray:
    """2-D points as the plane z = 0 of 3-D space, turned by ``rotation`` and moved off the origin."""
    return _in_plane(points_2d) @ rotation.T + (10.0, -250.0, 75.0)


@pytest.mark.parametrize("mirror", [False, True])
def test_3d_metrics_depend_on_no_axis_position_or_handedness_when_the_normal_moves_along(
    mirror: bool,
) -> None:
    time_s, position, click, clutch, targets = _wobbly_trial(dims=3)
    original = trial_metrics(time_s, position, click, clutch, targets).as_row()
    transform = _rotation_3d(11) @ np.diag([1.0, 1.0, -1.0 if mirror else 1.0])
    moved = trial_metrics(
        time_s,
        position @ transform.T - 30.0,
        click,
        clutch,
        targets @ transform.T - 30.0,
        normal=transform[:, 2],  # the image of +z (mirrored: −n, which gives the same frame up to signs)
    )
    assert moved.as_row() == pytest.approx(original, rel=1e-9)


@pytest.mark.parametrize("angle", [0.4, 2.0, -2.9])
def test_3d_metrics_do_not_change_when_the_trial_turns_about_the_normal(angle: float) -> None:
    time_s, position, click, clutch, targets = _wobbly_trial(dims=3)
    original = trial_metrics(time_s, position, click, clutch, targets).as_row()
    c, s = math.cos(angle), math.sin(angle)
    about_z = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    turned = trial_metrics(time_s, position @ about_z.T + 5.0, click, clutch, targets @ about_z.T + 5.0)
    assert turned.as_row() == pytest.approx(original, rel=1e-9)
    # only the normal's direction counts, not its length or sense
    other_normal = trial_metrics(time_s, position, click, clutch, targets, normal=(0.0, 0.0, -2.5))
    assert other_normal.as_row() == pytest.approx(original, rel=1e-9)


def _ring_trial_with_a_constant_miss(
    miss: str, rotation: np.ndarray, delta: float = 6.0
) -> tuple[tuple[np.ndarray, ...], np.ndarray]:
    """Nine targets on a ring in ISO order (every movement a 160° chord) on the surface through the
    origin with normal n = rotation·z, each end point δ from its goal: straight up (δ·n) or to the left
    of its movement (δ·(n × u)/|n × u|, u from the previous end point to the goal). The first
    click ends no movement; for "up" it is δ up too, so that every movement is alike."""
    angles = np.deg2rad(40.0 * ((5 * np.arange(9)) % 9))
    goals = 75.0 * np.column_stack([np.cos(angles), np.sin(angles), np.zeros(9)]) @ rotation.T
    normal = rotation[:, 2]
    ends = [goals[0] + (delta * normal if miss == "up" else 0.0)]
    for goal in goals[1:]:
        if miss == "up":
            ends.append(goal + delta * normal)
        else:
            left = np.cross(normal, goal - ends[-1])
            ends.append(goal + delta * left / np.linalg.norm(left))
    return (*_straight_trial(list(np.array(ends)), list(np.arange(9) * 0.7), 10), goals), normal


@pytest.mark.parametrize("tilt", [None, 4])
def test_a_constant_miss_above_the_targets_counts_as_no_spread_like_one_to_their_left(
    tilt: int | None,
) -> None:
    # The review's case: with the miss vector u × Δ pooled, δ = 6 straight up gave We = 4.133·6 =
    # 24.8 on this ring, the same miss to the left gave 0. Both are the same systematic offset
    # across the movement, so neither spreads the end points: We = 0 for both.
    rotation = np.eye(3) if tilt is None else _rotation_3d(tilt)
    for miss in ("up", "left"):
        log, normal = _ring_trial_with_a_constant_miss(miss, rotation)
        metrics = trial_metrics(*log, target_width=10.0, normal=normal)
        assert metrics.target_error == pytest.approx(6.0, rel=1e-12)  # the miss is there...
        assert metrics.effective_width == pytest.approx(0.0, abs=1e-9)  # ...and is no spread
        assert metrics.target_error_rate == 100.0
    if tilt is not None:  # the frame follows the normal given: with the default +z it is another miss
        log, _ = _ring_trial_with_a_constant_miss("up", rotation)
        assert trial_metrics(*log, target_width=10.0).effective_width > 1.0


@pytest.mark.parametrize(
    ("axis", "side"),
    [
        ((1.0, 0.0), (0.0, 1.0)),  # 2-D: the published frame's y'
        ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0)),  # 3-D, on the surface (normal +z)
        ((1.0, 1.0, 1.0), (1.0, -1.0, 0.0)),  # 3-D, along no coordinate axis
    ],
)
def test_a_miss_to_one_side_of_back_and_forth_moves_spreads_across_them(
    axis: tuple[float, ...], side: tuple[float, ...]
) -> None:
    # Every end point sits δ to the same side w of its goal, so each movement starts δ·w off the
    # line and heads for the goal tilted: u = (±L·a − δ·w)/√(L² + δ²). Then x' = u·δw is the same
    # for all movements (no spread) and the rest of δw, of length Lδ/√(L² + δ²), changes sign
    # between the two directions: left of the movement one way, right of it the other, as in the
    # published frame. (Here w·n = 0 and (n × a)·(n × w) = 0, so it splits into y' and z' alike
    # both ways. A miss straight up does not change sides: see the ring test below.)
    reach, delta = 120.0, 6.0
    a, w = (np.array(v) / np.linalg.norm(v) for v in (axis, side))
    goals = np.array([np.zeros_like(a), reach * a] * 2 + [np.zeros_like(a)])
    log = _straight_trial(list(goals + delta * w), [0.0, 1.0, 2.0, 3.0, 4.0], 10)
    metrics = trial_metrics(*log, goals, target_width=20.0)
    spread = reach * delta / math.hypot(reach, delta)
    assert metrics.effective_width == pytest.approx(4.133 * spread, rel=1e-12)
    assert metrics.target_error == pytest.approx(delta, rel=1e-12)


def test_straight_3d_moves_that_stop_on_the_goal_are_fully_efficient() -> None:
    # each leg runs straight to its goal, rests there one sample, then clicks: the segment's path is
    # the start-to-goal distance, nothing moves away from the goal, and every end point is exact
    goals = np.random.default_rng(3).uniform(-50, 50, (6, 3))
    samples, step_s = 25, 0.01
    fractions = np.linspace(0.0, 1.0, samples + 1)[:, None]
    legs = [a + fractions * (b - a) for a, b in itertools.pairwise(goals)]
    position = np.concatenate([*legs, goals[-1:]])
    click = np.zeros(len(position), bool)
    click[:: samples + 1] = True
    click[-1] = True
    time_s = np.arange(len(position)) * step_s
    metrics = trial_metrics(time_s, position, click, np.ones_like(click), goals, target_width=5.0)
    spacing = np.linalg.norm(np.diff(goals, axis=0), axis=1)
    movement_time_s = (samples + 1) * step_s
    assert metrics.translation_efficiency == pytest.approx(1.0, rel=1e-12)
    assert metrics.osd == 0.0 and metrics.target_error_rate == 0.0
    assert metrics.target_error == pytest.approx(0.0, abs=1e-12)
    assert metrics.effective_distance == pytest.approx(spacing.mean(), rel=1e-12)
    assert metrics.movement_time_s == pytest.approx(movement_time_s, rel=1e-12)
    assert metrics.movement_speed == pytest.approx(spacing.mean() / movement_time_s, rel=1e-12)
    assert metrics.throughput_nominal == pytest.approx(math.log2(spacing.mean() / 5.0 + 1) / movement_time_s)


def _3d_trial_missing_along_the_movement(
    delta: float, samples: int = 20
) -> tuple[tuple[np.ndarray, ...], dict]:
    """Nine scattered 3-D goals; each end point misses its goal by δ along the movement, alternately
    past it and short of it, so x' = ±δ, y' = z' = 0 and We = 4.133·δ over the 8 movements."""
    goals = np.random.default_rng(5).uniform(-60, 60, (9, 3))
    ends = [goals[0]]
    for i, goal in enumerate(goals[1:], start=1):
        toward = goal - ends[-1]
        ends.append(goal + (-1) ** i * delta * toward / np.linalg.norm(toward))
    ends_arr = np.array(ends)
    log = _straight_trial(list(ends_arr), list(np.arange(9) * 0.8), samples)
    start_to_goal = np.linalg.norm(goals[1:] - ends_arr[:-1], axis=1)
    distance = np.linalg.norm(np.diff(ends_arr, axis=0), axis=1)
    effective_distance = float(distance.mean())
    expected = {
        "movement_time_s": 0.8,
        "target_error": delta,
        "effective_width": 4.133 * delta,
        "effective_distance": effective_distance,
        "throughput": math.log2(effective_distance / (4.133 * delta) + 1) / 0.8,
        "movement_speed": effective_distance / 0.8,
        "translation_efficiency": float(np.mean(start_to_goal / (distance * (samples - 1) / samples))),
    }
    return (*log, goals), expected


def test_3d_end_points_give_closed_form_metrics() -> None:
    log, expected = _3d_trial_missing_along_the_movement(delta=2.0)
    metrics = trial_metrics(*log, target_width=5.0).as_row()
    assert {name: metrics[name] for name in expected} == pytest.approx(expected, rel=1e-12)
    assert metrics["target_error_rate"] == 0.0  # δ = 2 is inside the 2.5 radius


def test_lengths_follow_the_units_and_rates_do_not() -> None:
    time_s, position_m, click, clutch, targets_m = _wobbly_trial(dims=3)
    position_m, targets_m = position_m / 1000, targets_m / 1000
    in_m = trial_metrics(time_s, position_m, click, clutch, targets_m, target_width=0.005).as_row()
    in_mm = trial_metrics(
        time_s, position_m * 1000, click, clutch, targets_m * 1000, target_width=5.0
    ).as_row()
    lengths = {
        "osd",
        "target_error",
        "total_error",
        "effective_width",
        "effective_distance",
        "movement_speed",
    }
    assert {k: in_mm[k] for k in lengths} == pytest.approx({k: 1000 * in_m[k] for k in lengths}, rel=1e-12)
    assert {k: in_mm[k] for k in in_m.keys() - lengths} == pytest.approx(
        {k: in_m[k] for k in in_m.keys() - lengths}, rel=1e-12
    )
    assert in_mm["throughput"] > 0 and in_mm["target_error_rate"] > 0  # the rates are not trivially 0


# ---- force penalty ---------------------------------------------------------------------------------


def _irregular_times(samples: int = 200) -> np.ndarray:
    return 3.0 + 10.0 * np.linspace(0.0, 1.0, samples) ** 3  # dense at the start, sparse at the end


def test_a_constant_force_averages_to_itself_and_no_contact_to_zero() -> None:
    time_s = _irregular_times()
    assert force_penalty(time_s, np.full(time_s.size, 1.7)) == pytest.approx(1.7, rel=1e-12)
    assert force_penalty(time_s, np.zeros(time_s.size)) == 0.0


def test_the_average_is_over_time_not_over_samples() -> None:
    # F = 2 + 3·(t − t0) over 10 s averages to 2 + 3·5 = 17 N (the trapezoid rule is exact for a
    # line); the mean of the samples, crowded at the start, would be far lower
    time_s = _irregular_times()
    force_n = 2.0 + 3.0 * (time_s - time_s[0])
    assert force_penalty(time_s, force_n) == pytest.approx(17.0, rel=1e-12)
    assert force_n.mean() < 10.0


def test_a_touch_counts_for_its_duration() -> None:
    # 4 N for 1 s of a 10 s trial, sampled at 1 kHz: 0.4 N, up to the one sample period of ramp
    # at each edge that a sampled step has
    time_s = np.arange(10_001) * 1e-3
    force_n = np.where((time_s >= 2.0) & (time_s < 3.0), 4.0, 0.0)
    assert force_penalty(time_s, force_n) == pytest.approx(0.4, abs=4.0 * 1e-3 / 10.0)


@pytest.mark.parametrize(
    ("time_s", "force_n", "message"),
    [
        ([0.0, 1.0, 2.0], [1.0, -0.5, 1.0], "force_n: expected magnitudes ≥ 0 N, got -0.5 in row 1"),
        ([0.0, 1.0, 2.0], [1.0, np.nan, 1.0], "force_n: expected finite values, got nan in row 1"),
        ([0.0, 1.0, 2.0], [1.0, 1.0], "force_n: expected shape (3,), got (2,)"),
        ([0.0, 1.0, 2.0], [[1.0, 0.0, 0.0]] * 3, "force_n: expected shape (3,), got (3, 3)"),
        ([0.0, 1.0, 1.0], [1.0, 1.0, 1.0], "time_s must be strictly increasing; row 2 has 1.0 after 1.0"),
        ([0.0], [1.0], "time_s: expected at least 2 rows (a trial spans time), got 1"),
    ],
)
def test_force_penalty_rejects_bad_input(time_s: list, force_n: list, message: str) -> None:
    with pytest.raises(ValueError, match=re.escape(message)):
        force_penalty(np.array(time_s), np.array(force_n))
