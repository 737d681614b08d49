"""The gateway's logic on a simulated clock: delay lines, scaling and clutch, RTT, policy, status."""

from __future__ import annotations

import heapq
import itertools
import math

import msgspec
import numpy as np
import pytest

from modeling.fitting import fit_user_model
from teleop_core.delay_line import DelayLine, FixedDelay, JitterDelay, TraceDelay
from teleop_core.gateway_core import Feedback, GatewayCore
from teleop_core.messages import (
    FollowerCommand,
    FollowerState,
    GatewayStatus,
    LeaderSample,
    TaskEvent,
    decode,
    encode,
)
from teleop_core.rotations import parse_rotation, quat_to_matrix
from teleop_core.scaling import FixedScale, ModelScale, ScalePolicy, ScheduleScale
from tests.modeling.modeling_synthetic import synthetic_trials

FORWARD_S = 0.125
BACK_S = 0.0625
HOME = (1280.0, 540.0, 0.0)


def _core(
    *, policy: ScalePolicy | None = None, forward_s: float = FORWARD_S, back_s: float = BACK_S, **line
) -> GatewayCore:
    return GatewayCore(
        sender="gw",
        forward=DelayLine(FixedDelay(forward_s), **line),
        back=DelayLine(FixedDelay(back_s), **line),
        policy=policy or FixedScale(1.0),
        now_s=0.0,
    )


def _sample(seq: int, x: float, y: float = 0.0, *, clutch: bool = False, clicks: int = 0) -> LeaderSample:
    # the leader's clock is unrelated to the gateway's: it starts at 5000 s here
    return LeaderSample(
        sender="lead", seq=seq, t_s=5000.0 + seq / 100, position=(x, y, 0.0), clutch=clutch, clicks=clicks
    )


def _state(seq: int, position: tuple[float, float, float], command: FollowerCommand | None) -> FollowerState:
    return FollowerState(
        sender="fol",
        seq=seq,
        t_s=900.0 + seq,
        position=position,
        holding=command is None,
        engaged=command.engaged if command else False,
        scale=command.scale if command else 1.0,
        commands_applied=0 if command is None else command.seq,
        rejected=0,
        command_seq=command.seq if command else None,
        leader_seq=command.leader_seq if command else None,
        leader_t_s=command.leader_t_s if command else None,
        gateway_t_s=command.gateway_t_s if command else None,
    )


def _greet(core: GatewayCore, now_s: float = 0.0, position: tuple[float, float, float] = HOME) -> None:
    """The follower's first state reaches the gateway."""
    state = _state(0, position, None)
    core.on_state(state, encode(state), now_s)


def test_commands_leave_exactly_one_delay_after_arrival_with_their_echo_fields() -> None:
    core = _core()
    _greet(core)
    state = _state(0, HOME, None)
    assert core.release(0.5) == ([], [Feedback(state, encode(state))])
    arrivals = [1.0, 1.25, 1.5]
    for seq, arrived_s in enumerate(arrivals):
        assert core.on_sample(_sample(seq, 10.0 * seq), arrived_s) == arrived_s + FORWARD_S
    assert core.next_due_s() == 1.0 + FORWARD_S
    commands, feedback = core.release(1.0 + FORWARD_S - 1e-9)
    assert commands == [] and feedback == []
    for seq, arrived_s in enumerate(arrivals):
        due_s = core.next_due_s()
        assert due_s == arrived_s + FORWARD_S
        (command,), _ = core.release(due_s)
        assert command.sender == "gw"
        assert command.seq == seq + 1
        assert command.t_s == due_s
        assert command.gateway_t_s == arrived_s
        assert command.leader == "lead"
        assert command.leader_seq == seq
        assert command.leader_t_s == 5000.0 + seq / 100
        assert command.position == (HOME[0] + 10.0 * seq, HOME[1], 0.0)
        assert command.engaged and command.scale == 1.0
    assert core.next_due_s() is None
    assert core.forwarded == 3
    assert core.last_forward_delay_s == pytest.approx(FORWARD_S)


def test_release_returns_everything_due_at_once_in_order() -> None:
    core = _core()
    _greet(core)
    for seq in range(4):
        core.on_sample(_sample(seq, float(seq)), 1.0 + seq * 0.001)
    commands, _ = core.release(10.0)
    assert [c.leader_seq for c in commands] == [0, 1, 2, 3]
    assert [c.seq for c in commands] == [1, 2, 3, 4]
    assert all(c.t_s == 10.0 for c in commands)


def test_commands_carry_the_leaders_buttons() -> None:
    core = _core()
    _greet(core)
    sample = LeaderSample(
        sender="lead",
        seq=1,
        t_s=1.0,
        position=(0.0, 0.0, 0.0),
        orientation=(0.0, 1.0, 0.0, 0.0),
        grip=0.5,
        clicks=3,
    )
    core.on_sample(sample, 1.0)
    (command,), _ = core.release(2.0)
    assert command.orientation == (0.0, 1.0, 0.0, 0.0)
    assert command.grip == 0.5 and command.clicks == 3


def test_scaling_and_clutch() -> None:
    core = _core(policy=FixedScale(0.25))
    _greet(core)
    path = [  # (leader x, clutch) → expected command x − home
        (100.0, False, 0.0),  # anchors
        (140.0, False, 10.0),
        (180.0, True, 10.0),  # clutch: frozen, engaged False
        (20.0, True, 10.0),
        (24.0, False, 10.0),  # release: re-anchor, no jump
        (64.0, False, 20.0),
    ]
    for seq, (x, clutch, _) in enumerate(path):
        core.on_sample(_sample(seq, x, clutch=clutch), 1.0 + seq * 0.01)
    commands, _ = core.release(10.0)
    assert [c.position[0] - HOME[0] for c in commands] == pytest.approx([e for *_, e in path])
    assert [c.engaged for c in commands] == [not clutch for _, clutch, _ in path]
    assert all(c.scale == 0.25 for c in commands)


def test_first_follower_state_restarts_scaling_at_the_follower() -> None:
    core = _core(policy=FixedScale(0.5))
    _greet(core, position=(300.0, 400.0, 0.0))
    # a later state from elsewhere (e.g. the follower moved) does not restart it again
    _greet(core, now_s=0.5, position=(1.0, 2.0, 0.0))
    core.on_sample(_sample(0, 10.0, 10.0), 1.0)
    core.on_sample(_sample(1, 12.0, 14.0), 1.01)
    commands, _ = core.release(2.0)
    assert [c.position for c in commands] == [(300.0, 400.0, 0.0), (301.0, 402.0, 0.0)]


def test_a_follower_heard_after_commands_went_out_is_not_jumped() -> None:
    # the follower re-bases on the first command it applies, so the command stream must not jump
    # when the gateway hears of it late (it started after the leader and the gateway)
    core = _core()
    core.on_sample(_sample(0, 10.0), 1.0)
    core.on_sample(_sample(1, 11.0), 1.01)
    (first, second), _ = core.release(1.2)
    assert second.position[0] - first.position[0] == 1.0
    _greet(core, now_s=1.2)
    core.on_sample(_sample(2, 12.0), 1.3)
    (third,), _ = core.release(1.5)
    assert third.position[0] - second.position[0] == 1.0


def _round_trip(core: GatewayCore, *, follower_latency_s: float, ticks_per_command: int) -> list[float]:
    """An event-driven loop: leader samples every 20 ms; the follower reports ``ticks_per_command``
    states 1 ms apart, the first ``follower_latency_s`` after a command is released. Returns the
    gateway's last RTT sample after every release that returned feedback."""
    _greet(core)
    pending: list[tuple[float, int, object]] = []
    for seq in range(40):
        heapq.heappush(pending, (1.0 + 0.02 * seq, len(pending), _sample(seq, float(seq))))
    rtts: list[float] = []
    while True:
        due_s = core.next_due_s()
        if pending and (due_s is None or pending[0][0] < due_s):
            t_s, _, message = heapq.heappop(pending)
            if isinstance(message, LeaderSample):
                core.on_sample(message, t_s)
            else:
                core.on_state(message, encode(message), t_s)  # type: ignore[arg-type]
        elif due_s is not None:
            commands, feedback = core.release(due_s)
            for command in commands:
                for k in range(ticks_per_command):
                    state = _state(command.seq * 100 + k, HOME, command)
                    heapq.heappush(
                        pending, (due_s + follower_latency_s + 0.001 * k, len(pending) + 10**6, state)
                    )
            if feedback and core.rtt.last_s is not None:
                rtts.append(core.rtt.last_s)
        else:
            return rtts


def test_rtt_is_forward_plus_follower_latency_plus_return() -> None:
    core = _core()
    rtts = _round_trip(core, follower_latency_s=0.007, ticks_per_command=1)
    assert len(rtts) >= 30
    assert rtts == pytest.approx([FORWARD_S + 0.007 + BACK_S] * len(rtts))
    assert core.rtt.filtered_s == pytest.approx(FORWARD_S + 0.007 + BACK_S)
    assert core.last_return_delay_s == pytest.approx(BACK_S)
    status = core.status(3.0)
    assert status.rtt_s == pytest.approx(FORWARD_S + 0.007 + BACK_S)
    assert status.rtt_last_s == pytest.approx(FORWARD_S + 0.007 + BACK_S)


def test_repeated_echoes_of_one_command_do_not_inflate_the_rtt() -> None:
    # a follower ticking faster than the leader sends the same echo in several states
    core = _core()
    _round_trip(core, follower_latency_s=0.003, ticks_per_command=10)
    assert core.rtt.last_s == pytest.approx(FORWARD_S + 0.003 + BACK_S)
    assert core.rtt.filtered_s == pytest.approx(FORWARD_S + 0.003 + BACK_S)
    assert core.returned == 40 * 10 + 1  # every state still goes back to the leader, with the greeting


def test_feedback_is_the_payload_that_arrived_after_the_return_delay() -> None:
    core = _core()
    state = _state(7, HOME, None)
    payload = encode(state)
    assert core.on_state(state, payload, 2.0) == 2.0 + BACK_S
    assert core.release(2.0 + BACK_S - 1e-9) == ([], [])
    _, (feedback,) = core.release(2.0 + BACK_S)
    assert feedback.payload is payload and feedback.state is state
    assert core.rtt.last_s is None  # a state without an echo measures nothing


def test_schedule_policy_switches_on_trial_start_and_re_anchors() -> None:
    core = _core(policy=ScheduleScale((1.0, 0.5, 0.25)))
    _greet(core)
    assert core.scaler.scale == 1.0
    core.on_sample(_sample(0, 0.0), 1.0)
    core.on_sample(_sample(1, 8.0), 1.01)
    core.release(2.0)
    assert core.scaler.command[0] - HOME[0] == 8.0
    start = TaskEvent(sender="fol", seq=1, t_s=1.0, kind="trial_start", trial=1)
    core.on_task_event(start, 2.0)
    assert core.trial == 1 and core.scaler.scale == 0.5
    core.on_task_event(TaskEvent(sender="fol", seq=2, t_s=1.0, kind="click", trial=1), 2.0)
    core.on_task_event(TaskEvent(sender="fol", seq=3, t_s=1.0, kind="trial_end", trial=1), 2.0)
    assert core.trial == 1 and core.scaler.scale == 0.5
    core.on_sample(_sample(2, 16.0), 2.0)
    core.on_sample(_sample(3, 20.0), 2.01)
    commands, _ = core.release(3.0)
    assert [c.position[0] - HOME[0] for c in commands] == [12.0, 14.0]  # no jump; 0.5 from here on
    assert [c.scale for c in commands] == [0.5, 0.5]
    core.on_task_event(TaskEvent(sender="fol", seq=4, t_s=1.0, kind="trial_start", trial=5), 3.0)
    assert core.scaler.scale == 0.25
    assert core.status(3.0).scale == 0.25 and core.status(3.0).policy == "schedule"


def test_status_counters() -> None:
    n = 2000
    core = GatewayCore(
        sender="gw",
        forward=DelayLine(FixedDelay(0.1), loss=0.25, rng=np.random.default_rng(1)),
        back=DelayLine(FixedDelay(0.05), loss=0.25, rng=np.random.default_rng(2)),
        policy=FixedScale(0.7),
        now_s=0.0,
    )
    lost = sum(core.on_sample(_sample(k, float(k)), 0.001 * k) is None for k in range(n))
    state = _state(1, HOME, None)
    lost_back = sum(core.on_state(state, encode(state), 0.001 * k) is None for k in range(n))
    core.rejects.reject("leader_sample", "schema", "bad")
    core.rejects.reject("leader_sample", "schema", "bad again")
    core.rejects.reject("follower_state", "range", "too far")
    commands, feedback = core.release(10.0)
    status = core.status(2.5)
    assert status.forwarded == len(commands) == n - lost
    assert status.returned == len(feedback) == n - lost_back
    assert status.dropped_forward == lost and status.dropped_return == lost_back
    assert lost == pytest.approx(n / 4, abs=4 * math.sqrt(n * 0.25 * 0.75))
    assert status.rejected == {"leader_sample:schema": 2, "follower_state:range": 1}
    assert status.nominal_rtt_s == pytest.approx(0.15)
    assert status.scale == 0.7 and status.policy == "fixed"
    assert status.sender == "gw" and status.seq == 1 and status.t_s == 2.5
    assert status.following  # both heard from within the last second (at 2.0 − 0.001)
    assert not core.status(3.1).following
    assert core.status(3.2).seq == 3
    assert decode(encode(status), GatewayStatus) == status


def test_status_before_anything_arrives() -> None:
    status = _core().status(0.1)
    assert status.rtt_s is None and status.rtt_last_s is None
    assert status.forward_delay_s is None and status.return_delay_s is None
    assert not status.engaged and not status.following
    assert status.forwarded == status.returned == status.dropped_forward == status.dropped_return == 0
    assert status.rejected == {}
    assert status.nominal_rtt_s == pytest.approx(FORWARD_S + BACK_S)


def test_status_engaged_follows_the_last_released_sample() -> None:
    core = _core()
    _greet(core)
    core.on_sample(_sample(0, 0.0), 1.0)
    core.release(2.0)
    assert core.status(2.0).engaged
    core.on_sample(_sample(1, 0.0, clutch=True), 2.0)
    assert core.status(2.0).engaged  # not released yet
    core.release(3.0)
    assert not core.status(3.0).engaged


def test_nominal_rtt_is_each_models_delay_now_from_its_lines_origin() -> None:
    start_s = 100.0
    core = GatewayCore(
        sender="gw",
        forward=DelayLine(JitterDelay(0.2, 0.05, "pareto"), origin_s=start_s),
        back=DelayLine(TraceDelay((0.0, 1.0), (0.1, 0.3)), origin_s=start_s),
        policy=FixedScale(1.0),
        now_s=start_s,
    )
    # jitter's mean, plus the trace's row at the time since the line's origin (not its whole-trace mean)
    assert core.status(start_s).nominal_rtt_s == 0.2 + 0.1
    assert core.status(start_s + 0.999).nominal_rtt_s == 0.2 + 0.1
    assert core.status(start_s + 1.0).nominal_rtt_s == 0.2 + 0.3
    assert core.status(start_s + 50.0).nominal_rtt_s == 0.2 + 0.3


def test_policy_sees_the_filtered_rtt_on_status() -> None:
    seen: list[tuple[int, float | None]] = []

    class Recording:
        name = "recording"

        def scale_for(self, *, trial: int, rtt_s: float | None, now_s: float) -> float:
            seen.append((trial, rtt_s))
            return 0.5 if rtt_s is None else 0.2

    core = _core(policy=Recording())
    assert core.scaler.scale == 0.5
    _round_trip(core, follower_latency_s=0.0, ticks_per_command=1)
    status = core.status(5.0)
    assert seen[0] == (0, None)
    assert seen[-1] == (0, pytest.approx(FORWARD_S + BACK_S))
    assert status.scale == 0.2 and core.scaler.scale == 0.2


def test_echoes_stamped_before_this_gateway_started_are_ignored() -> None:
    # a restarted gateway hears the follower still echoing the previous gateway's stamps
    core = GatewayCore(
        sender="gw",
        forward=DelayLine(FixedDelay(0.0)),
        back=DelayLine(FixedDelay(0.0)),
        policy=FixedScale(1.0),
        now_s=50.0,
    )
    stale = FollowerCommand(
        sender="old-gw", seq=9, t_s=40.0, position=HOME, engaged=True, scale=1.0,
        leader="lead", leader_seq=9, leader_t_s=5000.0, gateway_t_s=40.0,
    )  # fmt: skip
    state = _state(1, HOME, stale)
    core.on_state(state, encode(state), 50.1)
    core.release(50.1)
    assert core.rtt.last_s is None


def test_an_impossible_echo_is_skipped_and_the_gateway_keeps_going() -> None:
    core = _core(forward_s=0.0, back_s=0.0)
    core.on_sample(_sample(1, 0.0), 1.0)
    (command,), _ = core.release(1.0)
    # a follower state claiming it held the echo for 100 s: passes decoding, cannot be a round trip
    state = msgspec.structs.replace(_state(1, HOME, command), t_s=1000.0, applied_t_s=900.0)
    core.on_state(state, encode(state), 1.2)
    _, feedback = core.release(1.2)
    assert feedback == [Feedback(state, encode(state))] and core.rtt.last_s is None and core.rtt.skipped == 1


def test_commands_carry_the_aligned_orientation_in_the_follower_frame() -> None:
    # a PSM-like follower pointing down, a leader held level and mounted a quarter turn about z
    follower_down = (0.0, 1.0, 0.0, 0.0)  # half turn about x
    core = GatewayCore(
        sender="gw",
        forward=DelayLine(FixedDelay(0.0)),
        back=DelayLine(FixedDelay(0.0)),
        policy=FixedScale(0.2),
        frame_rotation=parse_rotation("rpy:0,0,90"),
        now_s=0.0,
    )
    state = msgspec.structs.replace(_state(0, (0.0, 0.0, -0.15), None), orientation=follower_down)
    core.on_state(state, encode(state), 0.0)
    level = (1.0, 0.0, 0.0, 0.0)
    tilted = (math.cos(0.15), math.sin(0.15), 0.0, 0.0)  # 0.3 rad about the leader's x
    for seq, (x, orientation) in enumerate([(0.0, level), (0.1, tilted)], start=1):
        sample = msgspec.structs.replace(_sample(seq, x), orientation=orientation)
        core.on_sample(sample, now_s=seq * 0.01)
    first, second = core.release(1.0)[0]
    assert first.orientation == pytest.approx(follower_down, abs=1e-12)  # engaging does not turn it
    assert first.position == pytest.approx((0.0, 0.0, -0.15))
    # leader +x (0.1 m) is follower +y, scaled by 0.2; the 0.3 rad tilt is about the follower's y
    assert second.position == pytest.approx((0.0, 0.02, -0.15), abs=1e-12)
    expected = quat_to_matrix((math.cos(0.15), 0.0, math.sin(0.15), 0.0)) @ quat_to_matrix(follower_down)
    np.testing.assert_allclose(quat_to_matrix(second.orientation), expected, atol=1e-12)


def test_a_leader_without_orientation_commands_none() -> None:
    core = _core()
    _greet(core)
    core.on_sample(_sample(1, 10.0), now_s=0.0)
    assert core.release(1.0)[0][0].orientation is None


def test_model_policy_follows_a_delay_step_and_the_follower_never_jumps() -> None:
    model = fit_user_model(synthetic_trials(1), "u0", metric="wp", prior="noninformative")
    policy = ModelScale(model, band_s=0.05, dwell_s=0.5, max_rate_per_s=0.5)
    one_way = TraceDelay((0.0, 5.0), (0.05, 0.35))  # round trip 100 ms, then 700 ms from t = 5 s
    core = GatewayCore(
        sender="gw", forward=DelayLine(one_way), back=DelayLine(one_way), policy=policy, now_s=0.0
    )
    _greet(core)
    sent: list[tuple[float, FollowerCommand]] = []  # (leader x, command)
    statuses: list[GatewayStatus] = []
    seq = 0
    for step in range(1500):  # 15 s at 100 Hz; the leader moves +1 px per sample, always engaged
        now_s = step / 100
        core.on_sample(_sample(step, float(step)), now_s)
        commands, _ = core.release(now_s)
        for command in commands:
            seq += 1
            sent.append((command.position[0], command))
            state = _state(seq, command.position, command)  # the follower echoes each command at once
            core.on_state(state, encode(state), now_s)
        if step % 10 == 0:
            statuses.append(core.status(now_s))
    scales = [command.scale for _, command in sent]
    assert scales[0] == 0.7 and scales[-1] == 0.1 and len(set(scales)) > 5  # ramped, in many steps
    for (x0, _), (x1, c1) in itertools.pairwise(sent):
        # each command moves by its own scale times the leader's step: no jump at any scale change
        assert x1 - x0 == pytest.approx(c1.scale * 1.0, abs=1e-9)
    assert statuses[0].scale_target == 0.7 and statuses[-1].scale_target == 0.1
    ramping = [s for s in statuses if s.scale != s.scale_target]
    assert ramping and all(s.scale_target == 0.1 for s in ramping)
    assert all(s.policy == "model" for s in statuses)
    assert _core().status(0.0).scale_target is None  # a fixed scale has no target to report
