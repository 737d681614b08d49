"""The simulated operator: its users, its strokes, and whole trials in an offline closed loop."""

from __future__ import annotations

import dataclasses
import functools
import math
from dataclasses import dataclass

import numpy as np
import pytest

from robots.base import DeviceSample, Setpoint
from robots.cursor2d.backend import Cursor2D
from robots.cursor2d.config import Cursor2DConfig
from robots.sim_operator.config import SimOperatorConfig
from robots.sim_operator.device import SimOperatorDevice
from robots.sim_operator.model import (
    MIN_JERK_PEAK,
    Observation,
    OperatorParams,
    SimOperator,
    minimum_jerk,
)
from teleop_core.delay_line import DelayLine, FixedDelay
from teleop_core.messages import FollowerState, TaskView
from teleop_core.scaling import MotionScaler

RATE_HZ = 250.0
SEEDS = range(8)


# ---- the offline closed loop -------------------------------------------------------------------


Call = tuple[str, DeviceSample | FollowerState, float]  # ("observe" | "sample", message, now_s)


@dataclass
class LoopRun:
    metrics: dict[str, float] | None  # from the trial_end event, None if the trial did not finish
    end_s: float  # simulated time when the loop stopped
    clicks: int
    calls: list[Call]  # everything the device was given and gave back, in order


def run_trial(*, seed: int, delay_s: float, scale: float, limit_s: float = 150.0) -> LoopRun:
    """One trial on a simulated clock: device → forward delay d/2 → scaler → Cursor2D → back d/2.

    The device receives only what comes out of the return delay line, through ``observe``.
    """
    device = SimOperatorDevice(SimOperatorConfig(seed=seed, rate_hz=RATE_HZ))
    backend = Cursor2D(Cursor2DConfig(trials=1, seed=seed))
    scaler = MotionScaler(scale, start_position=backend.state().position)
    forward: DelayLine[DeviceSample] = DelayLine(FixedDelay(delay_s / 2))
    back: DelayLine[FollowerState] = DelayLine(FixedDelay(delay_s / 2))
    calls: list[Call] = []
    applied = 0
    engaged = True  # the follower starts engaged, before any command has arrived
    metrics = None
    for tick in range(int(limit_s * RATE_HZ)):
        now_s = tick / RATE_HZ
        for released in back.pop_due(now_s):
            device.observe(released.item, rtt_s=delay_s, now_s=now_s)
            calls.append(("observe", released.item, now_s))
        sample = device.sample(now_s)
        calls.append(("sample", sample, now_s))
        forward.push(sample, now_s)
        for released in forward.pop_due(now_s):
            leader = released.item
            command = scaler.update(leader.position, clutch=leader.clutch)
            engaged = not leader.clutch
            backend.apply(Setpoint(tuple(command), clicks=leader.clicks, engaged=engaged, scale=scale), now_s)
            applied += 1
        state = backend.state()
        feedback = FollowerState(
            sender="follower",
            seq=tick,
            t_s=now_s,
            position=state.position,
            holding=False,
            engaged=engaged,
            scale=scale,
            commands_applied=applied,
            rejected=0,
            task=state.task,
        )
        back.push(feedback, now_s)
        for event in backend.take_events():
            if event.kind == "trial_end":
                metrics = event.metrics
        if metrics is not None:
            break
    return LoopRun(metrics, now_s, backend.task.clicks_total, calls)


@functools.cache
def trial_row(seed: int, delay_s: float, scale: float) -> dict[str, float]:
    run = run_trial(seed=seed, delay_s=delay_s, scale=scale)
    assert run.metrics is not None, f"seed {seed}, d={delay_s}, s={scale}: no trial_end by {run.end_s} s"
    return run.metrics


def mean_over_seeds(delay_s: float, scale: float, key: str) -> float:
    return float(np.mean([trial_row(seed, delay_s, scale)[key] for seed in SEEDS]))


# ---- simulated users ---------------------------------------------------------------------------


def test_default_params_are_the_centres_of_the_spec_distributions() -> None:
    params = OperatorParams()
    assert (params.visuomotor_delay_s, params.min_stroke_s, params.peak_speed_px_s) == (0.15, 0.28, 2500.0)
    assert params.compensation == pytest.approx(6 / 8)  # Beta(6, 2) mean
    assert params.wait_fraction == pytest.approx(4 / 6)  # Beta(4, 2) mean
    assert params.clutch_wait_fraction == pytest.approx(0.5)


@pytest.mark.parametrize(
    ("field", "value"),
    [("compensation", 1.5), ("min_stroke_s", 0.0), ("accept_fraction", -0.1), ("key_s", math.nan)],
)
def test_params_reject_values_out_of_range_naming_the_field(field: str, value: float) -> None:
    with pytest.raises(ValueError, match=rf"OperatorParams\.{field} must be in .*got"):
        OperatorParams(**{field: value})


def test_sampled_users_follow_the_between_user_distribution() -> None:
    users = [OperatorParams.sample(seed) for seed in range(3000)]

    def column(name: str) -> np.ndarray:
        return np.array([getattr(user, name) for user in users])

    for name, low, high in [
        ("visuomotor_delay_s", 0.10, 0.22),
        ("min_stroke_s", 0.18, 0.45),
        ("accept_fraction", 0.3, 1.0),
        ("key_s", 0.05, 0.40),
    ]:
        values = column(name)
        assert low <= values.min() and values.max() <= high, name
    # N(0.8, 0.12) exceeds 1.0 with probability 4.8 %: those users are clipped to exactly 1.0
    assert np.mean(column("accept_fraction") == 1.0) == pytest.approx(0.048, abs=0.012)
    assert np.mean(column("min_stroke_s") == 0.18) == pytest.approx(0.006, abs=0.004)
    assert np.mean(column("visuomotor_delay_s")) == pytest.approx(0.15, abs=0.002)
    assert np.mean(column("compensation")) == pytest.approx(0.75, abs=0.01)
    assert np.mean(column("wait_fraction")) == pytest.approx(2 / 3, abs=0.01)
    assert np.mean(column("clutch_wait_fraction")) == pytest.approx(0.5, abs=0.01)
    for name, median in [("peak_speed_px_s", 2500.0), ("noise_along_s", 0.03)]:
        log_values = np.log(column(name) / median)
        assert np.mean(log_values) == pytest.approx(0.0, abs=0.02), name
        assert np.std(log_values) == pytest.approx(0.25, abs=0.015), name
    # the parameters the spec fixes stay fixed
    fixed = {"refractory_s", "noise_across_s", "noise_floor_px", "perception_noise_px", "stroke_gain"}
    fixed |= {"click_s", "click_to_move_s", "clutch_fraction"}
    for name in fixed:
        assert set(column(name)) == {getattr(OperatorParams(), name)}, name


def test_a_seed_is_one_user_and_users_differ() -> None:
    assert OperatorParams.sample(7) == OperatorParams.sample(7)
    assert OperatorParams.sample(7) != OperatorParams.sample(8)
    assert SimOperator.from_seed(7).params == OperatorParams.sample(7)
    assert SimOperatorDevice(SimOperatorConfig(seed=7)).params == OperatorParams.sample(7)


def test_config_rejects_values_out_of_range_naming_the_field() -> None:
    with pytest.raises(ValueError, match=r"SimOperatorConfig\.rate_hz must be in \[1, 10000\] Hz, got 0"):
        SimOperatorConfig(rate_hz=0.0)
    with pytest.raises(ValueError, match=r"SimOperatorConfig\.screen_height_px"):
        SimOperatorConfig(screen_height_px=-1.0)
    with pytest.raises(ValueError, match=r"SimOperatorConfig\.seed"):
        SimOperatorConfig(seed=-1)


# ---- strokes and decisions, on the model directly -----------------------------------------------

QUIET = dataclasses.replace(
    OperatorParams(), perception_noise_px=0.0, noise_floor_px=0.0, noise_along_s=0.0, noise_across_s=0.0
)
CENTRE_PX = (1280.0, 540.0)


def screen(
    instrument_px: tuple[float, float],
    target_px: tuple[float, float],
    *,
    next_target_px: tuple[float, float] | None = None,
    clicks: int = 0,
    scale: float = 1.0,
) -> Observation:
    return Observation(instrument_px, target_px, next_target_px, 20.0, clicks, True, scale)


def drive(operator: SimOperator, observation: Observation, *, seconds: float, rate_hz: float = 1000.0):
    """Show the operator the same screen every tick (no delay); returns times, hand, clutch, clicks."""
    times = np.arange(int(seconds * rate_hz)) / rate_hz
    outputs = []
    for now_s in times:
        operator.observe(observation, rtt_s=None, now_s=now_s)
        outputs.append(operator.step(now_s))
    hand = np.array([out.position_px for out in outputs])
    return times, hand, np.array([out.clutch for out in outputs]), np.array([out.clicks for out in outputs])


def test_minimum_jerk_stroke_has_its_textbook_shape() -> None:
    start, end, duration_s = np.array([10.0, 20.0]), np.array([310.0, -380.0]), 0.5
    times = np.linspace(0.0, duration_s, 5001)
    path = np.array([minimum_jerk(start, end, duration_s, t) for t in times])
    np.testing.assert_allclose(path[0], start)
    np.testing.assert_allclose(path[-1], end)
    np.testing.assert_allclose(path[2500], (start + end) / 2)  # symmetric: half way at half time
    speed = np.hypot(*np.gradient(path, times, axis=0).T)
    amplitude = float(np.hypot(*(end - start)))
    assert speed[0] < 1e-3 * amplitude and speed[-1] < 1e-3 * amplitude  # starts and ends at rest
    assert np.argmax(speed) == 2500
    assert speed.max() == pytest.approx(MIN_JERK_PEAK * amplitude / duration_s, rel=1e-4)
    np.testing.assert_allclose(minimum_jerk(start, end, duration_s, 2 * duration_s), end)  # then it stays


def test_a_stroke_is_capped_in_speed_and_aims_short_by_the_gain() -> None:
    operator = SimOperator(QUIET, np.random.default_rng(0))
    # 200 px to go at scale 0.2: the hand must travel μ·200/0.2 = 950 px, too far for T_min
    times, hand, clutch, _ = drive(operator, screen(CENTRE_PX, (1480.0, 540.0), scale=0.2), seconds=1.0)
    moving = np.flatnonzero(np.hypot(*np.diff(hand, axis=0).T) > 0)
    duration_s = times[moving[-1] + 1] - times[moving[0]]
    expected_s = MIN_JERK_PEAK * 950.0 / QUIET.peak_speed_px_s
    assert duration_s == pytest.approx(expected_s, abs=2e-3)
    speed = np.hypot(*np.diff(hand, axis=0).T) / np.diff(times)
    assert speed.max() == pytest.approx(QUIET.peak_speed_px_s, rel=1e-3)
    np.testing.assert_allclose(hand[-1], (1280.0 + 950.0, 540.0), atol=1e-6)
    assert not clutch.any()


def test_a_click_aims_at_the_next_target_until_it_registers() -> None:
    operator = SimOperator(QUIET, np.random.default_rng(0))
    on_target = screen(CENTRE_PX, CENTRE_PX, next_target_px=(1280.0, 740.0))
    times, hand, _, clicks = drive(operator, on_target, seconds=1.0)
    assert clicks[-1] == 1  # clicked once, not again while the click is on its way
    first_click_s = times[np.argmax(clicks == 1)]
    assert first_click_s == pytest.approx(QUIET.visuomotor_delay_s + QUIET.click_s, abs=2e-3)
    assert hand[-1, 1] > 540.0 + 100.0  # moving towards the next (yellow) target meanwhile

    waiting = SimOperator(QUIET, np.random.default_rng(0))
    _, hand, _, clicks = drive(waiting, screen(CENTRE_PX, CENTRE_PX), seconds=1.0)  # no next target
    assert clicks[-1] == 1
    np.testing.assert_allclose(hand, np.broadcast_to(CENTRE_PX, hand.shape))  # waits for the screen


def test_a_stroke_that_does_not_fit_is_made_with_a_clutch() -> None:
    operator = SimOperator(QUIET, np.random.default_rng(0))
    # 111 px up at scale 0.1: 1054 px of hand, from the middle of a 1080 px high screen
    times, hand, clutch, _ = drive(operator, screen(CENTRE_PX, (1280.0, 429.0), scale=0.1), seconds=2.0)
    pressed = int(np.argmax(clutch))
    released = pressed + int(np.argmin(clutch[pressed:]))
    assert times[pressed] == pytest.approx(QUIET.visuomotor_delay_s + QUIET.key_s, abs=2e-3)
    assert hand[released, 1] == pytest.approx(540.0 + 1054.0 / 2, abs=1.0)  # back down, disengaged
    assert hand[released:, 1].min() == pytest.approx(1067.0 - 1054.0, abs=1.0)  # then up, engaged
    assert not clutch[released:].any()
    assert np.all(hand >= 0.0) and np.all(hand[:, 1] <= 1080.0)


def test_it_gives_up_on_a_target_after_40_strokes() -> None:
    operator = SimOperator(QUIET, np.random.default_rng(0))
    frozen = screen(CENTRE_PX, (1380.0, 540.0))  # the screen never shows the instrument move
    times, _, _, clicks = drive(operator, frozen, seconds=40.0, rate_hz=250.0)
    assert clicks[-1] == 1
    cycle_s = QUIET.min_stroke_s + QUIET.refractory_s  # one stroke and its wait, at least
    assert times[np.argmax(clicks == 1)] > 40 * cycle_s


def test_the_device_holds_still_without_a_task() -> None:
    assert (SimOperatorDevice.name, SimOperatorDevice(SimOperatorConfig()).rate_hz) == ("sim-operator", 250.0)
    for task in (
        None,
        TaskView(
            trial=1,
            target_index=0,
            target=(1500.0, 540.0, 0.0),
            next_target=None,
            target_radius=20.0,
            clicks=10,
            done=True,
        ),
    ):
        device = SimOperatorDevice(SimOperatorConfig(seed=3))
        feedback = follower_state(task)
        samples = []
        for tick in range(250):
            device.observe(feedback, rtt_s=None, now_s=tick / 250)
            samples.append(device.sample(tick / 250))
        assert {sample.position for sample in samples} == {(1280.0, 540.0, 0.0)}
        assert not any(sample.clutch or sample.clicks for sample in samples)


def follower_state(task: TaskView | None) -> FollowerState:
    return FollowerState(
        sender="follower",
        seq=0,
        t_s=0.0,
        position=(1280.0, 540.0, 0.0),
        holding=False,
        engaged=True,
        scale=1.0,
        commands_applied=0,
        rejected=0,
        task=task,
    )


# ---- whole trials in the closed loop ------------------------------------------------------------


@pytest.mark.parametrize("delay_s", [0.0, 0.25])
def test_a_trial_completes_under_delay(delay_s: float) -> None:
    run = run_trial(seed=1, delay_s=delay_s, scale=0.4, limit_s=60.0)
    assert run.metrics is not None, f"no trial_end within 60 s simulated (clicks: {run.clicks})"
    assert run.clicks == 10
    assert {"throughput", "osd", "target_error", "total_error", "movement_time_s"} <= run.metrics.keys()
    assert 0.3 < run.metrics["movement_time_s"] < 5.0


def test_the_operator_sees_only_the_delayed_feedback() -> None:
    delay_s = 0.25
    run = run_trial(seed=2, delay_s=delay_s, scale=0.4)
    observed = [(item, now_s) for kind, item, now_s in run.calls if kind == "observe"]
    assert observed and all(now_s - item.t_s >= delay_s / 2 - 1e-9 for item, now_s in observed)
    # and nothing else: a fresh device shown the same feedback at the same times moves the same way
    replay = SimOperatorDevice(SimOperatorConfig(seed=2, rate_hz=RATE_HZ))
    for kind, item, now_s in run.calls:
        if kind == "observe":
            replay.observe(item, rtt_s=delay_s, now_s=now_s)
        else:
            assert replay.sample(now_s) == item


def test_delay_slows_the_movements() -> None:
    assert mean_over_seeds(0.5, 1.0, "movement_time_s") > 1.5 * mean_over_seeds(0.0, 1.0, "movement_time_s")


def test_under_delay_a_lower_scale_makes_less_error() -> None:
    assert mean_over_seeds(0.5, 0.4, "total_error") < mean_over_seeds(0.5, 1.0, "total_error")


def test_the_clutch_is_used_at_scale_0_1_and_not_at_1_0() -> None:
    assert all(trial_row(seed, 0.0, 0.1)["clutches"] >= 3 for seed in SEEDS)
    assert all(trial_row(seed, delay_s, 1.0)["clutches"] == 0 for seed in SEEDS for delay_s in (0.0, 0.5))
