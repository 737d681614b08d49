"""The simulated operator: its users, its strokes, and whole trials in an offline closed loop, in 2D
(the paper's game) and in 3D (a hand-held master driving the PSM's reach task)."""

from __future__ import annotations

import dataclasses
import functools
import math
from dataclasses import dataclass

import msgspec
import numpy as np
import pytest

from robots.base import BackendState, DeviceSample, FollowerBackend, Setpoint, TaskOccurrence
from robots.cursor2d.backend import Cursor2D
from robots.cursor2d.config import Cursor2DConfig
from robots.psm.backend import PsmMujoco
from robots.psm.config import PsmMujocoConfig
from robots.psm.scene import TaskScene
from robots.psm.task import ReachTask, ReachTaskConfig
from robots.sim_operator.config import SimOperatorConfig
from robots.sim_operator.device import DimensionMismatchError, SimOperatorDevice
from robots.sim_operator.model import (
    MIN_JERK_PEAK,
    Observation,
    OperatorParams,
    SimOperator,
    Workspace,
    across_directions,
    minimum_jerk,
)
from teleop_core import plugins
from teleop_core.delay_line import DelayLine, FixedDelay
from teleop_core.messages import FollowerState, TaskView
from teleop_core.rotations import quat_to_matrix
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
    """One trial of the 2D game."""
    device = SimOperatorDevice(SimOperatorConfig(seed=seed, rate_hz=RATE_HZ))
    backend = Cursor2D(Cursor2DConfig(trials=1, seed=seed))
    return run_loop(device, backend, delay_s=delay_s, scale=scale, limit_s=limit_s)


def run_loop(
    device: SimOperatorDevice,
    backend: FollowerBackend,
    *,
    delay_s: float,
    scale: float,
    limit_s: float = 150.0,
    frame_rotation: np.ndarray | None = None,
) -> LoopRun:
    """One trial on a simulated clock: device → forward delay d/2 → scaler → backend → back d/2.

    The device receives only what comes out of the return delay line, through ``observe``; the
    scaler turns leader motion into the follower's frame by ``frame_rotation``, as the gateway does.
    """
    scaler = MotionScaler(scale, start_position=backend.state().position, frame_rotation=frame_rotation)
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
        backend.step(1.0 / RATE_HZ, now_s)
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
    task = backend.state().task
    return LoopRun(metrics, now_s, 0 if task is None else task.clicks, calls)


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


# ---- 3D on the model directly --------------------------------------------------------------------

BOX_PX = Workspace((-750.0, -500.0, -500.0), (750.0, 500.0, 500.0))  # the default MTM box, 0.2 mm px-eq
ORIGIN = (0.0, 0.0, 0.0)


def view(instrument_px: tuple[float, ...], target_px: tuple[float, ...], *, scale: float) -> Observation:
    return Observation(instrument_px, target_px, None, 25.0, 0, True, scale)


def test_a_3d_stroke_is_straight_capped_in_speed_and_aims_short_by_the_gain() -> None:
    operator = SimOperator(QUIET, np.random.default_rng(0), workspace=BOX_PX)
    direction = np.array([2.0, -1.0, 2.0]) / 3.0
    # 200 px-eq to go at scale 0.4: μ·200/0.4 = 475 px-eq of hand; one stroke and its wait fit in 0.6 s
    times, hand, clutch, _ = drive(operator, view(ORIGIN, tuple(200.0 * direction), scale=0.4), seconds=0.6)
    np.testing.assert_allclose(np.cross(hand, direction), 0.0, atol=1e-9)  # on the line, all the way
    np.testing.assert_allclose(hand[-1], 475.0 * direction, atol=1e-6)
    speed = np.linalg.norm(np.diff(hand, axis=0), axis=1) / np.diff(times)
    assert speed.max() == pytest.approx(QUIET.peak_speed_px_s, rel=1e-3)
    assert not clutch.any()


def test_a_3d_stroke_that_does_not_fit_in_the_box_is_made_with_a_clutch() -> None:
    operator = SimOperator(QUIET, np.random.default_rng(0), workspace=BOX_PX)
    # 200 px-eq down at scale 0.2: 950 px-eq of hand from the centre of a box 1000 px-eq deep
    times, hand, clutch, _ = drive(operator, view(ORIGIN, (0.0, 0.0, -200.0), scale=0.2), seconds=1.8)
    pressed = int(np.argmax(clutch))
    released = pressed + int(np.argmin(clutch[pressed:]))
    assert times[pressed] == pytest.approx(QUIET.visuomotor_delay_s + QUIET.key_s, abs=2e-3)
    np.testing.assert_allclose(hand[released], (0.0, 0.0, 475.0), atol=1.0)  # back up, disengaged
    assert hand[released:, 2].min() == pytest.approx(-475.0, abs=1.0)  # then down, engaged
    assert np.all(hand >= BOX_PX.lower_px) and np.all(hand <= BOX_PX.upper_px)


def test_the_hand_moves_in_the_leader_frame_for_an_error_seen_in_the_follower_frame() -> None:
    quarter_turn_z = quat_to_matrix((math.sqrt(0.5), 0.0, 0.0, math.sqrt(0.5)))  # hand x → follower y
    operator = SimOperator(QUIET, np.random.default_rng(0), workspace=BOX_PX, frame_rotation=quarter_turn_z)
    _, hand, _, _ = drive(operator, view(ORIGIN, (0.0, 200.0, 0.0), scale=0.4), seconds=0.6)
    np.testing.assert_allclose(hand[-1], (475.0, 0.0, 0.0), atol=1e-6)


@pytest.mark.parametrize("dims", [2, 3])
def test_across_directions_complete_an_orthonormal_basis(dims: int) -> None:
    rng = np.random.default_rng(dims)
    for along in [*np.eye(dims), *rng.normal(size=(100, dims))]:
        along = along / np.linalg.norm(along)
        basis = np.array([along, *across_directions(along)])
        np.testing.assert_allclose(basis @ basis.T, np.eye(dims), atol=1e-12)
    np.testing.assert_array_equal(across_directions(np.array([0.6, 0.8]))[0], (-0.8, 0.6))  # as in 2D


def test_3d_inputs_are_checked() -> None:
    with pytest.raises(ValueError, match="2 or 3 coordinates"):
        Workspace((0.0,), (1.0,))
    with pytest.raises(ValueError, match="lower_px < upper_px"):
        Workspace((0.0, 0.0, 5.0), (1.0, 1.0, 5.0))
    with pytest.raises(ValueError, match="2 or 3 coordinates"):
        Observation((0.0, 0.0, 0.0), (1.0, 1.0), None, 25.0, 0, True, 1.0)
    rng = np.random.default_rng(0)
    with pytest.raises(ValueError, match=r"frame_rotation must be a 3×3 rotation matrix"):
        SimOperator(QUIET, rng, workspace=BOX_PX, frame_rotation=np.diag([1.0, 1.0, -1.0]))
    with pytest.raises(ValueError, match=r"frame_rotation must be a 2×2 rotation matrix"):
        SimOperator(QUIET, rng, frame_rotation=np.eye(3))
    with pytest.raises(ValueError, match="a 3D operator cannot use a 2D observation"):
        SimOperator(QUIET, rng, workspace=BOX_PX).observe(screen(CENTRE_PX, CENTRE_PX), rtt_s=None, now_s=0.0)


# ---- 3D through the device ------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("options", "match"),
    [
        ({"dims": 4}, r"dims must be 2 or 3, got 4"),
        ({"workspace_lower_m": (-0.1, -0.1, -0.1)}, r"workspace_lower_m applies only with dims=3"),
        ({"frame_rotation": "0,0,0,1"}, r"frame_rotation applies only with dims=3"),
        ({"dims": 3, "screen_width_px": 1920.0}, r"screen_width_px applies only with dims=2"),
        (
            {"dims": 3, "frame_rotation": "1,1,0,0"},
            r"frame_rotation: a rotation is 'w,x,y,z' .* got '1,1,0,0'",
        ),
        ({"dims": 3, "frame_rotation": 90.0}, r"frame_rotation: .*has no attribute"),
        ({"dims": 3, "workspace_upper_m": (0.15, 0.1, "x")}, r"workspace_upper_m must be 3 finite numbers"),
        (
            {"dims": 3, "workspace_upper_m": (0.15, 0.1, -0.095)},
            r"workspace_upper_m − workspace_lower_m must be in \[0.01, 5\] m .* 0.005 m on axis z",
        ),
        ({"dims": 3, "length_unit_m": 0.0}, r"length_unit_m must be in \[1e-6, 0.01\] m, got 0.0"),
    ],
)
def test_3d_config_rejects_bad_options_naming_the_field(options: dict[str, object], match: str) -> None:
    with pytest.raises(ValueError, match=rf"SimOperatorConfig\.{match}"):
        SimOperatorConfig(**options)  # type: ignore[arg-type]


def test_the_frame_rotation_is_written_as_the_gateway_takes_it() -> None:
    as_rpy = SimOperatorConfig(dims=3, frame_rotation="rpy:0,0,90")
    as_quaternion = SimOperatorConfig(dims=3, frame_rotation="0.7071068,0,0,0.7071068")
    np.testing.assert_allclose(as_rpy.rotation_matrix(), as_quaternion.rotation_matrix(), atol=1e-7)
    assert SimOperatorConfig(frame_rotation="1.0, 0, 0, 0").dims == 2  # the identity is no 3D option


def test_3d_options_come_as_strings_or_toml_lists() -> None:
    device = plugins.make_leader(
        "sim-operator", {"dims": "3", "frame_rotation": "rpy:0,0,90", "workspace_upper_m": "0.2,0.1,0.1"}
    )
    assert device.config.workspace_upper_m == (0.2, 0.1, 0.1)
    toml_box = {"workspace_lower_m": [-0.2, 0.0, -0.1], "workspace_upper_m": [0.2, 0.3, 0.1]}
    from_toml = plugins.make_leader("sim-operator", {"dims": 3, **toml_box})
    assert from_toml.config.workspace_lower_m == (-0.2, 0.0, -0.1)
    assert from_toml.sample(0.0).position == pytest.approx((0.0, 0.15, 0.0))  # starts at the box centre


def test_the_3d_device_is_the_model_in_px_equivalents_of_length_unit_m() -> None:
    config = SimOperatorConfig(seed=5, dims=3, length_unit_m=0.0004, frame_rotation="0.6,0,0.8,0")
    device = SimOperatorDevice(config)
    unit = config.length_unit_m

    def px(point_m: tuple[float, ...]) -> tuple[float, ...]:
        return tuple(c / unit for c in point_m)

    model = SimOperator.from_seed(
        5,
        workspace=Workspace(px(config.workspace_lower_m), px(config.workspace_upper_m)),
        frame_rotation=quat_to_matrix((0.6, 0.0, 0.8, 0.0)),
    )
    tip_m, target_m, next_m = (0.0, 0.0, -0.15), (0.03, -0.02, -0.175), (0.0, 0.04, -0.15)
    task = TaskView(
        trial=0, target_index=0, target=target_m, next_target=next_m, target_radius=0.005, clicks=0
    )
    feedback = msgspec.structs.replace(follower_state(task), position=tip_m, scale=0.5)
    seen = Observation(px(tip_m), px(target_m), px(next_m), 0.005 / unit, 0, True, 0.5)
    moved = False
    for tick in range(500):
        now_s = tick / RATE_HZ
        device.observe(feedback, rtt_s=0.1, now_s=now_s)
        model.observe(seen, rtt_s=0.1, now_s=now_s)
        sample, hand = device.sample(now_s), model.step(now_s)
        np.testing.assert_allclose(sample.position, np.array(hand.position_px) * unit, rtol=1e-12, atol=1e-15)
        assert sample.orientation is None  # the PSM keeps its orientation
        moved |= np.linalg.norm(sample.position) > 0.01
    assert moved


# ---- the operator's dims against the follower's task ----------------------------------------------


def feedback_from(state: BackendState) -> FollowerState:
    """The follower state a runner publishes for a backend state, joints included."""
    return msgspec.structs.replace(
        follower_state(state.task), position=state.position, joint_positions=state.joint_positions
    )


@functools.cache
def psm_state() -> BackendState:
    backend = PsmMujoco(PsmMujocoConfig(seed=0, camera_hz=0.0))
    try:
        return backend.state()
    finally:
        backend.close()


PLANAR_TASK = TaskView(
    trial=0,
    target_index=0,
    target=(1500.0, 540.0, 0.0),
    next_target=(1060.0, 540.0, 0.0),
    target_radius=20.0,
    clicks=0,
)


def test_a_2d_operator_refuses_the_psm_task_naming_the_fix() -> None:
    device = SimOperatorDevice(SimOperatorConfig())
    with pytest.raises(
        DimensionMismatchError,
        match=r"^sim-operator SimOperatorDevice: the follower's task is 3D \(it reports 6 joint positions\) "
        r"but this operator has dims=2: run the leader with -o dims=3$",
    ):
        device.observe(feedback_from(psm_state()), rtt_s=None, now_s=0.0)
    assert issubclass(DimensionMismatchError, ValueError)  # what the leader turns into a one-line error


@pytest.mark.parametrize(
    ("change", "what"),
    [
        ({"position": (1280.0, 540.0, -0.1)}, "instrument is at z = -0.1"),
        (
            {"task": msgspec.structs.replace(PLANAR_TASK, target=(0.03, 0.02, 0.004))},
            "target is at z = 0.004",
        ),
        (
            {"task": msgspec.structs.replace(PLANAR_TASK, next_target=(0.0, 0.0, 1e-9))},
            "next target is at z = 1e-09",
        ),
    ],
)
def test_a_2d_operator_takes_a_point_off_the_plane_for_a_3d_task(
    change: dict[str, object], what: str
) -> None:
    # a 3D follower without joints (a point tool, a kinematic model) gives itself away by its heights
    feedback = msgspec.structs.replace(follower_state(PLANAR_TASK), **change)
    with pytest.raises(DimensionMismatchError, match=rf"task is 3D \(its {what}, off .*-o dims=3$"):
        SimOperatorDevice(SimOperatorConfig()).observe(feedback, rtt_s=None, now_s=0.0)


def test_a_3d_operator_refuses_the_2d_task_naming_the_fix() -> None:
    device = SimOperatorDevice(SimOperatorConfig(dims=3))
    feedback = feedback_from(Cursor2D(Cursor2DConfig(seed=0)).state())
    with pytest.raises(
        DimensionMismatchError,
        match=r"^sim-operator SimOperatorDevice: the follower's task is 2D \(no joints; instrument at "
        r"\(1280, 540\) and target at \(.+\), both on z = 0\) but this operator has dims=3: run the "
        r"leader with -o dims=2 and without the 3D options$",
    ):
        device.observe(feedback, rtt_s=None, now_s=0.0)


def test_each_operator_accepts_its_own_task() -> None:
    flat = SimOperatorDevice(SimOperatorConfig())
    flat.observe(feedback_from(Cursor2D(Cursor2DConfig(seed=0)).state()), rtt_s=None, now_s=0.0)
    master = SimOperatorDevice(SimOperatorConfig(dims=3))
    master.observe(feedback_from(psm_state()), rtt_s=None, now_s=0.0)
    assert master.sample(0.0) is not None


def test_a_3d_operator_judges_z_0_only_until_the_follower_has_shown_it_is_3d() -> None:
    device = SimOperatorDevice(SimOperatorConfig(dims=3))
    at_origin = msgspec.structs.replace(follower_state(None), position=(0.0, 0.0, 0.0))
    device.observe(at_origin, rtt_s=None, now_s=0.0)  # no task: a 3D tool may rest at z = 0
    tip_up = msgspec.structs.replace(at_origin, position=(0.0, 0.0, 0.01))
    device.observe(tip_up, rtt_s=None, now_s=0.1)
    planar = msgspec.structs.replace(at_origin, task=PLANAR_TASK)
    device.observe(planar, rtt_s=None, now_s=0.2)  # a 3D task that reaches z = 0: still the 3D task
    device.reset(0.3)  # a new run may face another follower: judge again
    with pytest.raises(DimensionMismatchError, match="task is 2D"):
        device.observe(planar, rtt_s=None, now_s=0.3)


# ---- 3D: a hand-held master driving the PSM's reach task ------------------------------------------

SCENE = TaskScene()
MASTER = SimOperatorConfig(dims=3)  # the default hand workspace
BIG_BOX_M = {"workspace_lower_m": (-2.0, -2.0, -2.0), "workspace_upper_m": (2.0, 2.0, 2.0)}  # never reached


class KinematicPsm(FollowerBackend):
    """The PSM's reach task (``robots.psm.task``) on a massless tool tip, for fast closed-loop trials.

    The tip goes where it is commanded, clamped to the task box as ``psm-mujoco`` clamps it, but stops
    on the board as MuJoCo's contact stops it. No force is modelled (0 N is recorded): what the
    PSM's servo would turn into contact force is how far the command went below the board, kept in
    ``max_press_m``.
    """

    name = "kinematic-psm"
    config_class = ReachTaskConfig

    def __init__(self, config: ReachTaskConfig) -> None:
        super().__init__(config)
        self.reset(0.0)

    def reset(self, now_s: float) -> None:
        self.task = ReachTask(self.config, SCENE)
        self.tip_m = np.array(SCENE.box_center_m)
        self.path_m: list[np.ndarray] = [self.tip_m]  # one tip position per applied command
        self.max_press_m = 0.0
        self._clicks_seen: int | None = None

    def apply(self, setpoint: Setpoint, now_s: float) -> Setpoint:
        commanded = SCENE.clamp_to_box(np.array(setpoint.position))
        self.max_press_m = max(self.max_press_m, SCENE.board_top_z_m - commanded[2])
        self.tip_m = np.array([commanded[0], commanded[1], max(commanded[2], SCENE.board_top_z_m)])
        self.path_m.append(self.tip_m)
        clicks = 0 if self._clicks_seen is None else max(setpoint.clicks - self._clicks_seen, 0)
        self._clicks_seen = setpoint.clicks
        self.task.record(
            now_s,
            self.tip_m,
            engaged=setpoint.engaged,
            clicks=clicks,
            scale=setpoint.scale,
            contact_force_n=0.0,
        )
        return setpoint

    def step(self, dt_s: float, now_s: float) -> None:
        return None

    def state(self) -> BackendState:
        return BackendState(position=tuple(self.tip_m), task=self.task.view())

    def take_events(self) -> list[TaskOccurrence]:
        return self.task.take_events()


@dataclass
class Trial3D:
    run: LoopRun
    device: SimOperatorDevice
    backend: KinematicPsm

    @property
    def metrics(self) -> dict[str, float]:
        """The reach task's trial metrics: lengths in mm."""
        assert self.run.metrics is not None, f"no trial_end by {self.run.end_s} s (clicks: {self.run.clicks})"
        return self.run.metrics


def run_trial_3d(*, seed: int, delay_s: float, scale: float, **options: object) -> Trial3D:
    """One 3D trial; ``options`` go to the device's config (e.g. ``frame_rotation``)."""
    device = SimOperatorDevice(SimOperatorConfig(seed=seed, rate_hz=RATE_HZ, dims=3, **options))  # type: ignore[arg-type]
    backend = KinematicPsm(ReachTaskConfig(seed=seed))
    rotation = device.config.rotation_matrix()
    run = run_loop(device, backend, delay_s=delay_s, scale=scale, frame_rotation=rotation)
    return Trial3D(run, device, backend)


@functools.cache
def trial_3d(seed: int, delay_s: float, scale: float) -> Trial3D:
    return run_trial_3d(seed=seed, delay_s=delay_s, scale=scale)


def mean_3d(delay_s: float, scale: float, key: str) -> float:
    return float(np.mean([trial_3d(seed, delay_s, scale).metrics[key] for seed in SEEDS]))


def hand_path_m(trial: Trial3D) -> np.ndarray:
    return np.array([item.position for kind, item, _ in trial.run.calls if kind == "sample"])


@pytest.mark.parametrize("delay_s", [0.0, 0.25, 0.5, 0.75])
@pytest.mark.parametrize("scale", [0.2, 0.5, 1.0])
def test_3d_targets_are_reached_within_the_give_up_limits(delay_s: float, scale: float) -> None:
    for seed in (0, 1):
        trial = trial_3d(seed, delay_s, scale)
        assert trial.run.clicks == 10, f"seed {seed}: {trial.run.clicks} of 10 targets"
        assert trial.device.operator.give_ups == 0, f"seed {seed} gave up on a target"
        # without delay every click is in the target; under delay a user who accounts for little of
        # its in-flight command (seed 0: κ = 0.53) clicks past some, as people do, but not far
        allowed_miss_percent = 0.0 if delay_s == 0 else 50.0
        assert trial.metrics["target_error_rate"] <= allowed_miss_percent, f"seed {seed}"
        assert trial.metrics["target_error"] < 10.0, f"seed {seed}"  # mm, two target radii
        hand = hand_path_m(trial)  # leader m: it stayed in the master's workspace
        assert np.all(hand >= MASTER.workspace_lower_m) and np.all(hand <= MASTER.workspace_upper_m)


def test_3d_error_and_overshoot_grow_with_delay() -> None:
    for key in ("osd", "target_error", "movement_time_s"):
        assert mean_3d(0.75, 0.5, key) > mean_3d(0.0, 0.5, key), key


def test_3d_strokes_that_end_below_the_board_press_into_it_more_under_delay() -> None:
    # the operator knows no surface: the uncompensated tail of its strokes under delay carries the
    # command below the board at the targets resting on it, which the PSM's servo turns into force
    presses_m = {
        d: np.array([trial_3d(seed, d, 0.5).backend.max_press_m for seed in SEEDS]) for d in (0.0, 0.75)
    }
    assert presses_m[0.75].mean() > presses_m[0.0].mean()
    assert np.count_nonzero(presses_m[0.75]) >= 2


def test_3d_clutches_when_the_workspace_is_small_and_not_otherwise() -> None:
    small_box = {"workspace_lower_m": (-0.04, -0.04, -0.04), "workspace_upper_m": (0.04, 0.04, 0.04)}
    for seed in (0, 1, 2):
        small = run_trial_3d(seed=seed, delay_s=0.25, scale=0.5, **small_box)
        assert small.run.clicks == 10 and small.device.operator.give_ups == 0
        assert small.metrics["clutches"] >= 3, f"seed {seed}"
        assert np.all(np.abs(hand_path_m(small)) <= 0.04 + 1e-12)  # the hand stops at the box faces
        assert trial_3d(seed, 0.25, 1.0).metrics["clutches"] == 0


def test_3d_frame_rotation_is_honoured() -> None:
    # a rotation about a skew axis; the workspace is made too big to reach, so that nothing but
    # the rotation differs between the two runs
    wxyz = np.array([0.8, 0.2, -0.4, 0.4]) / np.linalg.norm([0.8, 0.2, -0.4, 0.4])
    rotation_text = ",".join(repr(float(c)) for c in wxyz)
    plain = run_trial_3d(seed=4, delay_s=0.5, scale=0.5, **BIG_BOX_M)
    turned = run_trial_3d(seed=4, delay_s=0.5, scale=0.5, frame_rotation=rotation_text, **BIG_BOX_M)
    assert plain.run.clicks == turned.run.clicks == 10
    assert turned.device.operator.strokes == plain.device.operator.strokes
    # the same instrument path, made with a hand that moved Rᵀ times as much
    np.testing.assert_allclose(np.array(turned.backend.path_m), np.array(plain.backend.path_m), atol=1e-9)
    plain_hand, turned_hand = hand_path_m(plain), hand_path_m(turned)
    rotation = quat_to_matrix(tuple(wxyz))
    np.testing.assert_allclose(
        turned_hand - turned_hand[0], (plain_hand - plain_hand[0]) @ rotation, atol=1e-9
    )
    assert np.abs(turned_hand - plain_hand).max() > 0.05  # and the hand really moved differently


def test_the_3d_operator_does_the_reach_task_on_the_mujoco_psm() -> None:
    # the real follower: IK, joint speed limits, physics at 1 kHz (stepped 4 ms at a time here) and
    # the board's contact, which turns the operator's overshoot into the force penalty
    device = SimOperatorDevice(SimOperatorConfig(seed=1, rate_hz=RATE_HZ, dims=3))
    backend = PsmMujoco(PsmMujocoConfig(seed=1, camera_hz=0.0))
    run = run_loop(device, backend, delay_s=0.25, scale=0.5)
    backend.close()
    assert run.metrics is not None, f"no trial_end by {run.end_s} s (clicks: {run.clicks})"
    assert device.operator.give_ups == 0
    assert run.metrics["target_error_rate"] <= 20.0
    # a user who overshoots under a long delay presses into the board: the force penalty sees it
    device = SimOperatorDevice(SimOperatorConfig(seed=0, rate_hz=RATE_HZ, dims=3))
    backend = PsmMujoco(PsmMujocoConfig(seed=0, camera_hz=0.0))
    run = run_loop(device, backend, delay_s=0.75, scale=1.0)
    backend.close()
    assert run.metrics is not None and device.operator.give_ups == 0
    assert run.metrics["force_penalty"] > 1.0  # N, time-averaged over the trial
