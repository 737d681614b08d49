"""Motion scaling with clutch, and the fixed, schedule and model scale policies."""

from __future__ import annotations

import itertools
import logging
import math

import numpy as np
import pytest

from modeling.fitting import fit_user_model
from modeling.model_file import ScaleModel
from teleop_core.rotations import matrix_to_quat, parse_rotation, quat_to_matrix
from teleop_core.scaling import FixedScale, ModelScale, MotionScaler, ScheduleScale, check_scale
from tests.modeling.modeling_synthetic import synthetic_trials


def _xy(cmd: np.ndarray) -> tuple[float, float, float]:
    return tuple(float(c) for c in cmd)  # type: ignore[return-value]


def test_command_is_anchor_plus_scaled_leader_motion() -> None:
    scaler = MotionScaler(0.5, start_position=(100.0, 200.0, 0.0))
    # the first engaged sample anchors: no motion yet, whatever the leader's absolute position
    assert _xy(scaler.update((10.0, 20.0, 30.0), clutch=False)) == (100.0, 200.0, 0.0)
    assert _xy(scaler.update((14.0, 12.0, 30.0), clutch=False)) == (102.0, 196.0, 0.0)
    assert _xy(scaler.update((30.0, 20.0, 32.0), clutch=False)) == (110.0, 200.0, 1.0)
    assert _xy(scaler.command) == (110.0, 200.0, 1.0)
    assert scaler.scale == 0.5


def test_command_property_is_a_copy() -> None:
    scaler = MotionScaler(1.0)
    scaler.command[0] = 99.0
    assert scaler.command[0] == 0.0
    out = scaler.update((1.0, 0.0, 0.0), clutch=False)
    out[0] = 42.0
    assert scaler.command[0] == 0.0


def test_clutch_freezes_the_command_and_release_re_anchors_without_a_jump() -> None:
    scaler = MotionScaler(2.0)
    scaler.update((0.0, 0.0, 0.0), clutch=False)
    scaler.update((1.0, 0.0, 0.0), clutch=False)
    assert _xy(scaler.command) == (2.0, 0.0, 0.0)
    # clutch held: the hand goes back to the start, the command stays
    for x in (0.5, -3.0, -10.0):
        assert _xy(scaler.update((x, 5.0, 0.0), clutch=True)) == (2.0, 0.0, 0.0)
    # release far away from where the clutch was pressed: no jump, then relative motion again
    assert _xy(scaler.update((-10.0, 5.0, 0.0), clutch=False)) == (2.0, 0.0, 0.0)
    assert _xy(scaler.update((-9.0, 4.0, 0.0), clutch=False)) == (4.0, -2.0, 0.0)


def test_scale_change_mid_motion_has_no_jump_and_applies_to_later_motion() -> None:
    scaler = MotionScaler(1.0)
    scaler.update((0.0, 0.0, 0.0), clutch=False)
    scaler.update((10.0, 0.0, 0.0), clutch=False)
    assert _xy(scaler.command) == (10.0, 0.0, 0.0)
    scaler.set_scale(0.1)
    assert scaler.scale == 0.1
    assert _xy(scaler.command) == (10.0, 0.0, 0.0)  # a scale change alone never moves it
    # the next 10 units of leader motion (including the step right after the change) count at 0.1
    assert scaler.update((15.0, 0.0, 0.0), clutch=False)[0] == pytest.approx(10.5)
    assert scaler.update((20.0, 0.0, 0.0), clutch=False)[0] == pytest.approx(11.0)


def test_setting_the_same_scale_changes_nothing() -> None:
    scaler = MotionScaler(0.4)
    scaler.update((0.0, 0.0, 0.0), clutch=False)
    scaler.update((5.0, 0.0, 0.0), clutch=False)
    scaler.set_scale(0.4)
    assert scaler.update((10.0, 0.0, 0.0), clutch=False)[0] == pytest.approx(4.0)


def test_scale_change_while_clutched() -> None:
    scaler = MotionScaler(1.0)
    scaler.update((0.0, 0.0, 0.0), clutch=False)
    scaler.update((3.0, 0.0, 0.0), clutch=False)
    scaler.update((50.0, 0.0, 0.0), clutch=True)
    scaler.set_scale(0.5)
    assert scaler.update((60.0, 0.0, 0.0), clutch=False)[0] == 3.0
    assert scaler.update((64.0, 0.0, 0.0), clutch=False)[0] == 5.0


def test_restart_follows_from_a_new_position() -> None:
    scaler = MotionScaler(0.5)
    scaler.update((0.0, 0.0, 0.0), clutch=False)
    scaler.update((4.0, 0.0, 0.0), clutch=False)
    scaler.restart((1280.0, 540.0, 0.0))
    assert _xy(scaler.command) == (1280.0, 540.0, 0.0)
    assert _xy(scaler.update((100.0, 100.0, 0.0), clutch=False)) == (1280.0, 540.0, 0.0)
    assert _xy(scaler.update((102.0, 96.0, 0.0), clutch=False)) == (1281.0, 538.0, 0.0)


def test_restart_while_clutched_holds_at_the_new_position() -> None:
    scaler = MotionScaler(1.0)
    scaler.restart((7.0, 8.0, 9.0))
    assert _xy(scaler.update((1.0, 1.0, 1.0), clutch=True)) == (7.0, 8.0, 9.0)


@pytest.mark.parametrize("seed", range(6))
def test_random_paths_never_jump_and_integrate_engaged_scaled_increments(seed: int) -> None:
    rng = np.random.default_rng(seed)
    scales = (0.1, 0.15, 0.2, 0.4, 0.7, 1.0, 2.5)
    s_max = max(scales)
    scaler = MotionScaler(1.0, start_position=(5.0, -3.0, 1.0))
    leader = rng.normal(size=3) * 100
    expected = np.array([5.0, -3.0, 1.0])
    previous_engaged = False
    previous_leader = leader.copy()
    previous_cmd = scaler.command
    clutch = False
    for _ in range(3000):
        if rng.random() < 0.02:
            scaler.set_scale(float(rng.choice(scales)))
        if rng.random() < 0.03:
            clutch = not clutch
        leader = leader + rng.normal(size=3) * rng.choice((0.01, 1.0, 20.0))
        cmd = scaler.update(leader, clutch=clutch)
        step = np.linalg.norm(cmd - previous_cmd)
        assert step <= s_max * np.linalg.norm(leader - previous_leader) + 1e-9
        if clutch:
            assert np.array_equal(cmd, previous_cmd)
        if previous_engaged and not clutch:
            expected = expected + scaler.scale * (leader - previous_leader)
        assert np.max(np.abs(cmd - expected)) <= 1e-7, (cmd, expected)
        previous_engaged, previous_leader, previous_cmd = not clutch, leader, cmd


@pytest.mark.parametrize("bad", [0.0, -1.0, 10.01, math.nan, math.inf])
def test_scale_must_be_in_range(bad: float) -> None:
    with pytest.raises(ValueError, match=r"scale must be in \(0, 10\]"):
        check_scale(bad)
    with pytest.raises(ValueError, match="scale"):
        MotionScaler(bad)
    scaler = MotionScaler(1.0)
    with pytest.raises(ValueError, match="scale"):
        scaler.set_scale(bad)
    assert scaler.scale == 1.0


def test_check_scale_accepts_the_bounds_and_returns_a_float() -> None:
    assert check_scale(10) == 10.0 and isinstance(check_scale(10), float)
    assert check_scale(1e-6) == 1e-6


# ---- policies ------------------------------------------------------------------------------------


def test_fixed_scale_policy() -> None:
    policy = FixedScale(0.4)
    assert policy.name == "fixed"
    for trial in (0, 1, 99):
        assert policy.scale_for(trial=trial, rtt_s=0.3, now_s=5.0) == 0.4
    assert policy.scale_for(trial=0, rtt_s=None, now_s=0.0) == 0.4
    with pytest.raises(ValueError, match="scale"):
        FixedScale(0.0)


def test_schedule_scale_policy_one_per_trial_then_the_last() -> None:
    policy = ScheduleScale((0.1, 0.7, 0.4))
    assert policy.name == "schedule"
    got = [policy.scale_for(trial=t, rtt_s=None, now_s=0.0) for t in range(6)]
    assert got == [0.1, 0.7, 0.4, 0.4, 0.4, 0.4]


@pytest.mark.parametrize(
    ("scales", "match"), [((), "at least one"), ((0.5, 11.0), "scale"), ((-1.0,), "scale")]
)
def test_schedule_validation(scales: tuple[float, ...], match: str) -> None:
    with pytest.raises(ValueError, match=match):
        ScheduleScale(scales)


# --- orientation and the leader -> follower frame rotation ----------------------------------------


def _quat(axis: tuple[float, float, float], angle_rad: float) -> tuple[float, float, float, float]:
    axis_unit = np.asarray(axis, dtype=float) / np.linalg.norm(axis)
    half = angle_rad / 2
    return (math.cos(half), *(float(c) * math.sin(half) for c in axis_unit))  # type: ignore[return-value]


def _angle_between(a: tuple[float, ...] | None, b: tuple[float, ...]) -> float:
    assert a is not None
    return 2 * math.acos(min(1.0, abs(float(np.dot(a, b)))))


def test_engaging_captures_the_alignment_so_the_follower_does_not_turn() -> None:
    follower0 = _quat((0, 1, 0), 0.7)
    scaler = MotionScaler(0.2, start_orientation=follower0)
    scaler.update((0.0, 0.0, 0.0), clutch=False, leader_orientation=_quat((1, 0, 0), 1.2))
    assert _angle_between(scaler.orientation, follower0) < 1e-12


def test_orientation_is_absolute_and_unscaled_after_engaging() -> None:
    follower0 = _quat((0, 0, 1), 0.3)
    leader0 = _quat((1, 1, 0), 0.5)
    scaler = MotionScaler(0.2, start_orientation=follower0)
    scaler.update((0.0, 0.0, 0.0), clutch=False, leader_orientation=leader0)
    # the leader turns by 0.4 rad about its own x: the follower turns by the same 0.4 rad (no scale)
    turned = quat_to_matrix(leader0) @ quat_to_matrix(_quat((1, 0, 0), 0.4))
    scaler.update((0.0, 0.0, 0.0), clutch=False, leader_orientation=matrix_to_quat(turned))
    assert abs(_angle_between(scaler.orientation, follower0) - 0.4) < 1e-9
    # the dVRK law: R_follower = R_leader · (R_leader0ᵀ · R_follower0)
    expected = turned @ quat_to_matrix(leader0).T @ quat_to_matrix(follower0)
    np.testing.assert_allclose(quat_to_matrix(scaler.orientation), expected, atol=1e-12)


def test_clutch_holds_the_orientation_and_release_realigns_without_a_turn() -> None:
    scaler = MotionScaler(1.0, start_orientation=(1.0, 0.0, 0.0, 0.0))
    scaler.update((0.0, 0.0, 0.0), clutch=False, leader_orientation=(1.0, 0.0, 0.0, 0.0))
    scaler.update((0.0, 0.0, 0.0), clutch=False, leader_orientation=_quat((0, 0, 1), 0.5))
    held = scaler.orientation
    # clutched, the operator turns the hand back: the follower stays where it was
    scaler.update((0.0, 0.0, 0.0), clutch=True, leader_orientation=_quat((0, 0, 1), -0.8))
    assert scaler.orientation == held
    scaler.update((0.0, 0.0, 0.0), clutch=False, leader_orientation=_quat((0, 0, 1), -0.8))
    assert _angle_between(scaler.orientation, held) < 1e-12  # no turn on release
    scaler.update((0.0, 0.0, 0.0), clutch=False, leader_orientation=_quat((0, 0, 1), -0.7))
    assert abs(_angle_between(scaler.orientation, held) - 0.1) < 1e-9


def test_frame_rotation_turns_leader_motion_into_the_follower_frame() -> None:
    quarter_turn_z = parse_rotation("rpy:0,0,90")
    scaler = MotionScaler(0.5, frame_rotation=quarter_turn_z)
    scaler.update((0.0, 0.0, 0.0), clutch=False)
    # leader +x is follower +y under a quarter turn about z
    np.testing.assert_allclose(scaler.update((0.1, 0.0, 0.0), clutch=False), (0.0, 0.05, 0.0), atol=1e-15)
    np.testing.assert_allclose(scaler.update((0.1, 0.0, 0.2), clutch=False), (0.0, 0.05, 0.1), atol=1e-15)


def test_frame_rotation_applies_to_orientation_increments() -> None:
    frame = parse_rotation("rpy:0,0,90")
    scaler = MotionScaler(1.0, start_orientation=(1.0, 0.0, 0.0, 0.0), frame_rotation=frame)
    scaler.update((0.0, 0.0, 0.0), clutch=False, leader_orientation=(1.0, 0.0, 0.0, 0.0))
    # a turn about the leader's x is a turn about the follower's y
    scaler.update((0.0, 0.0, 0.0), clutch=False, leader_orientation=_quat((1, 0, 0), 0.3))
    np.testing.assert_allclose(scaler.orientation, _quat((0, 1, 0), 0.3), atol=1e-12)


def test_no_leader_orientation_means_no_commanded_orientation() -> None:
    scaler = MotionScaler(1.0)
    scaler.update((1.0, 2.0, 0.0), clutch=False)
    assert scaler.orientation is None


@pytest.mark.parametrize(
    "matrix",
    [np.diag([1.0, 1.0, -1.0]), np.ones((3, 3)), np.eye(2)],
    ids=["reflection", "not-orthogonal", "wrong-shape"],
)
def test_frame_rotation_must_be_a_rotation(matrix: np.ndarray) -> None:
    with pytest.raises(ValueError, match="frame_rotation"):
        MotionScaler(1.0, frame_rotation=matrix)


# ---- the model policy ------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def scale_model() -> ScaleModel:
    """A real per-user model: s* 0.7 at short delays falling to 0.1 at long ones."""
    return fit_user_model(synthetic_trials(1), "u0", metric="wp", prior="noninformative")


def _boundary_s(model: ScaleModel, low: float, high: float) -> float:
    """The first delay in [low, high] where s* changes (a grid search at 1 ms)."""
    delays = np.arange(low, high, 0.001)
    scales = [model.optimal_scale(d).scale for d in delays]
    change = next(i for i in range(1, len(scales)) if scales[i] != scales[i - 1])
    return float(delays[change])


def _ticks(policy: ModelScale, rtts_s: list[float | None], *, start_s: float = 0.0, period_s: float = 0.1):
    """Ask the policy at status ticks; (time, scale, target) per tick."""
    out = []
    for i, rtt_s in enumerate(rtts_s):
        now_s = start_s + i * period_s
        out.append((now_s, policy.scale_for(trial=0, rtt_s=rtt_s, now_s=now_s), policy.target_scale))
    return out


def test_model_policy_starts_at_the_lowest_delays_optimum_or_the_given_scale(scale_model) -> None:
    policy = ModelScale(scale_model)
    assert policy.name == "model"
    assert policy.scale_for(trial=0, rtt_s=None, now_s=0.0) == scale_model.optimal_scale(0.0).scale == 0.7
    assert policy.target_scale == 0.7
    # no RTT yet: it stays there however long it waits
    assert {s for _, s, _ in _ticks(policy, [None] * 50)} == {0.7}
    started = ModelScale(scale_model, start_scale=0.2)
    assert started.scale_for(trial=0, rtt_s=None, now_s=0.0) == 0.2


def test_model_policy_takes_the_first_rtt_at_once_and_ramps_at_the_rate_bound(scale_model) -> None:
    policy = ModelScale(scale_model, max_rate_per_s=0.5)
    policy.scale_for(trial=0, rtt_s=None, now_s=0.0)
    ticks = _ticks(policy, [0.7] * 30, start_s=0.1)
    assert ticks[0][2] == scale_model.optimal_scale(0.7).scale == 0.1  # the target moves at once
    scales = [0.7] + [s for _, s, _ in ticks]
    assert np.diff(scales) == pytest.approx([-0.05] * 12 + [0.0] * 18)  # 0.5/s over 0.1 s ticks, then there
    assert scales[-1] == 0.1


def test_an_rtt_oscillating_inside_the_band_never_changes_the_target(scale_model) -> None:
    boundary_s = _boundary_s(scale_model, 0.05, 0.3)  # where s* falls from 0.7 to 0.4
    rng = np.random.default_rng(3)
    wobble = boundary_s + 0.02 * np.sin(np.arange(600) * 0.7) + rng.uniform(-0.005, 0.005, 600)
    rtts = [boundary_s - 0.02, *wobble.tolist()]  # a minute of status ticks across the boundary
    calm = ModelScale(scale_model, band_s=0.05, dwell_s=0.0)
    assert {target for *_, target in _ticks(calm, rtts)} == {0.7}
    assert calm.target_changes == 0
    # the same RTTs without hysteresis chatter between the two scales: the band is what holds them
    chattering = ModelScale(scale_model, band_s=0.0, dwell_s=0.0)
    _ticks(chattering, rtts)
    assert chattering.target_changes > 50


def test_a_delay_spike_shorter_than_the_dwell_time_changes_nothing(scale_model) -> None:
    policy = ModelScale(scale_model, band_s=0.05, dwell_s=1.0)
    spike = [0.1] * 10 + [0.7] * 9 + [0.1] * 30  # 0.9 s at 700 ms
    assert {target for *_, target in _ticks(policy, spike)} == {0.7}
    step = [0.1] * 10 + [0.7] * 30
    ticks = _ticks(policy, step, start_s=10.0)
    changed = next(i for i, (*_, target) in enumerate(ticks) if target != 0.7)
    assert ticks[changed][2] == 0.1
    assert ticks[changed][0] - ticks[10][0] == pytest.approx(1.0)  # after exactly the dwell time


@pytest.mark.parametrize("seed", range(4))
def test_the_scale_never_changes_faster_than_the_bound(scale_model, seed: int) -> None:
    rng = np.random.default_rng(seed)
    rate_per_s = 0.3
    policy = ModelScale(scale_model, band_s=0.02, dwell_s=0.2, max_rate_per_s=rate_per_s)
    now_s, last = 0.0, policy.scale_for(trial=0, rtt_s=None, now_s=0.0)
    rtt_s = 0.1
    for _ in range(2000):
        step_s = float(rng.choice([0.0, 0.001, 0.1, 0.1, 0.1, 0.35]))  # ticks, trial starts, a stall
        now_s += step_s
        if rng.random() < 0.02:
            rtt_s = float(rng.uniform(0.0, 0.9))  # delay steps, some beyond the trained range
        scale = policy.scale_for(trial=0, rtt_s=rtt_s + float(rng.normal(0, 0.01)), now_s=now_s)
        assert abs(scale - last) <= rate_per_s * step_s + 1e-12
        check_scale(scale)
        last = scale
    assert policy.target_changes > 5


def test_a_delay_outside_the_trained_range_uses_the_end_value_logged_once(scale_model, caplog) -> None:
    policy = ModelScale(scale_model)
    with caplog.at_level(logging.INFO, logger="teleop_core.scaling"):
        _ticks(policy, [1.5] * 5 + [0.3] * 30 + [2.0] * 30)
    assert policy.target_scale == scale_model.optimal_scale(0.75).scale == 0.1
    outside = [r for r in caplog.records if "outside the delays the model was trained on" in r.message]
    assert len(outside) == 1 and "1500 ms" in outside[0].message


def test_every_change_of_target_is_logged_with_old_new_rtt_and_reason(scale_model, caplog) -> None:
    policy = ModelScale(scale_model, dwell_s=0.5)
    rtts = [0.1] * 20 + [0.3] * 20 + [0.7] * 20 + [0.1] * 20
    with caplog.at_level(logging.INFO, logger="teleop_core.scaling"):
        targets = [target for *_, target in _ticks(policy, rtts)]
    changes = [(a, b) for a, b in itertools.pairwise([0.7, *targets]) if a != b]
    lines = [r.message for r in caplog.records if "target scale" in r.message]
    assert len(lines) == len(changes) == policy.target_changes == 3
    for (old, new), line in zip(changes, lines, strict=True):
        assert f"target scale {old:.3f} -> {new:.3f} at RTT" in line and "band" in line


@pytest.mark.parametrize(
    ("options", "match"),
    [
        ({"band_s": -0.01}, "band_s"),
        ({"dwell_s": math.nan}, "dwell_s"),
        ({"max_rate_per_s": 0.0}, "max_rate_per_s"),
        ({"start_scale": 0.0}, "scale"),
    ],
)
def test_model_policy_validation(scale_model, options: dict, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        ModelScale(scale_model, **options)
