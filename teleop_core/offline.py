"""The whole loop in one process on a simulated clock: the live cores, without the bus or sleeping.

A discrete-event simulation of the three processes. It runs the classes the live processes run
(``LeaderCore`` around the device, ``GatewayCore`` with its delay lines, scaler, RTT filter and
scale policy, ``FollowerCore`` around the backend) and passes them the same messages, each at the
simulated time it would arrive, the transport itself taking no time. Four clocks say what happens
next: the device's sample ticks, the follower's control ticks (with the state going out at its
own rate on them), the gateway's status ticks, and the earliest due time in its delay lines. At
each step the earliest of them runs; at equal times a release goes first (what is due arrives
before the cycle that reads it), then the follower, the leader, and the status.

Between the cores it does what the live shells and the demo do: the leader keeps only the newest
feedback and reads it at its next sample (here the state the follower made: no bytes travel, so
none are encoded or decoded); task events go to the gateway's ``on_task_event`` and, with the
status, to a ``TrialCollector``, whose rows are those of the live demo. As live, the follower and
the gateway run before the leader starts (here: from the follower's first state on, so the gateway
starts following from where the follower is). The run ends when the task is done, when the device
has nothing more to send, or at ``limit_s``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from modeling.plans import Cell
from robots.base import FollowerBackend, LeaderDevice
from robots.cursor2d.backend import Cursor2D
from robots.cursor2d.config import Cursor2DConfig
from robots.sim_operator.config import SimOperatorConfig
from robots.sim_operator.device import SimOperatorDevice
from teleop_core.clock import Deadlines
from teleop_core.delay_line import DelayLine, DelayModel, FixedDelay
from teleop_core.follower_core import FollowerCore
from teleop_core.gateway_core import GatewayCore
from teleop_core.leader_core import LeaderCore
from teleop_core.messages import FollowerState, GatewayStatus, TaskEvent
from teleop_core.scaling import FixedScale, ScalePolicy
from teleop_core.session import Row, TrialCollector

# the ids the live roles use by default
LEADER_ID, GATEWAY_ID, FOLLOWER_ID = "leader", "gateway", "follower"
NO_PAYLOAD = b""  # what the gateway would forward as it arrived; offline the state itself travels


class OfflineError(RuntimeError):
    """A simulated trial did not produce its row; the message says how far it got."""


@dataclass
class OfflineRun:
    rows: list[Row]  # the trials-table rows (``TrialCollector``), one per finished trial
    end_s: float  # simulated time when the run stopped
    finished: bool  # the task reported task_done (False: stopped by limit_s or by the device)
    statuses: list[GatewayStatus] = field(default_factory=list)
    events: list[TaskEvent] = field(default_factory=list)
    leader_rtt_s: float | None = None  # the leader's filtered round trip at the end


def run_offline(
    device: LeaderDevice,
    backend: FollowerBackend,
    *,
    forward: DelayModel,
    back: DelayModel,
    policy: ScalePolicy,
    loss: float = 0.0,
    seed: int = 0,
    user: str = "sim",
    state_rate_hz: float = 100.0,
    status_hz: float = 10.0,
    watchdog_s: float = 0.1,
    limit_s: float = 600.0,
) -> OfflineRun:
    """Run ``device`` → gateway → ``backend`` and back on a simulated clock from 0 to at most ``limit_s``.

    ``forward``/``back`` are the one-way delays, ``loss`` the share of messages each line loses,
    ``seed`` seeds their draws (one generator for both lines, as the gateway's ``--seed``). The
    follower steps at the backend's control rate and sends its state at ``state_rate_hz`` (at most
    once a cycle), and holds after ``watchdog_s`` without a command, as ``telescale follower``.
    """
    if not (math.isfinite(limit_s) and limit_s > 0):
        raise ValueError(f"limit_s must be a finite number of seconds > 0, got {limit_s}")
    if device.event_driven:  # its samples come with a person's input, which a simulation has not
        raise ValueError(f"{device} is event-driven: the offline loop samples a device at its rate")
    start_s = 0.0
    rng = np.random.default_rng(seed)
    follower = FollowerCore(backend, sender=FOLLOWER_ID, watchdog_s=watchdog_s, now_s=start_s)
    gateway = GatewayCore(
        sender=GATEWAY_ID,
        forward=DelayLine(forward, loss=loss, origin_s=start_s, rng=rng),
        back=DelayLine(back, loss=loss, origin_s=start_s, rng=rng),
        policy=policy,
        now_s=start_s,
    )
    collector = TrialCollector(user)
    run = OfflineRun(rows=collector.rows, end_s=start_s, finished=False)

    cycles = Deadlines(backend.control_rate_hz, start_s)
    state_ticks = Deadlines(min(state_rate_hz, backend.control_rate_hz), start_s)
    status_ticks = Deadlines(status_hz, start_s)
    leader = LeaderCore(device, sender=LEADER_ID, now_s=state_ticks.next_s)
    sample_ticks = Deadlines(device.rate_hz, leader.start_s)
    # the next time of each clock, kept here: this loop runs ~700 times per simulated second
    next_sample_s = leader.start_s  # the leader samples as it starts, then at its rate
    next_cycle_s, next_state_s, next_status_s = cycles.next_s, state_ticks.next_s, status_ticks.next_s
    due_s = math.inf  # the gateway's next release; only an arrival or a release changes it
    feedback: FollowerState | None = None  # the newest feedback the leader has not read yet

    while True:
        now_s = min(due_s, next_cycle_s, next_sample_s, next_status_s)
        if now_s > limit_s:
            break
        run.end_s = now_s
        if due_s <= now_s:
            commands, returned = gateway.release(now_s)
            due_s = _due(gateway)
            for command in commands:
                follower.on_command(command, now_s)
            if returned:
                feedback = returned[-1].state  # the leader keeps only the newest
        elif next_cycle_s <= now_s:
            follower.tick(cycles.period_s, now_s)
            cycles.advance(now_s)
            next_cycle_s = cycles.next_s
            if now_s >= next_state_s:
                state = follower.state(now_s)
                state_ticks.advance(now_s)
                next_state_s = state_ticks.next_s
                due_s = _earliest(due_s, gateway.on_state(state, NO_PAYLOAD, now_s))
            for pending in follower.take_events(now_s):
                event = pending.build()
                run.events.append(event)
                gateway.on_task_event(event, now_s)
                collector.on_event(event)
            if collector.done:
                run.finished = True
                break
        elif next_sample_s <= now_s:
            if feedback is not None:
                leader.on_feedback(feedback, now_s)
                feedback = None
            sample = leader.sample(now_s)
            if sample is None:
                break
            due_s = _earliest(due_s, gateway.on_sample(sample, now_s))
            next_sample_s = sample_ticks.next_s
            sample_ticks.advance(now_s)
        else:
            status = gateway.status(now_s)
            status_ticks.advance(now_s)
            next_status_s = status_ticks.next_s
            run.statuses.append(status)
            collector.on_status(status)
    run.leader_rtt_s = leader.rtt.filtered_s
    return run


def _due(gateway: GatewayCore) -> float:
    due_s = gateway.next_due_s()
    return math.inf if due_s is None else due_s


def _earliest(due_s: float, pushed_due_s: float | None) -> float:
    """The next release after a push: the pushed message's due time if it is earlier (None: lost)."""
    return due_s if pushed_due_s is None else min(due_s, pushed_due_s)


def simulate_cell(
    user_seed: int,
    cell: Cell,
    *,
    trial_seed: int,
    user: str,
    trial_index: int = 0,
    policy: ScalePolicy | None = None,
    operator_rate_hz: float | None = None,
) -> Row:
    """One trial of the 2D task at ``cell``: simulated user ``user_seed``, targets from ``trial_seed``.

    The round-trip delay ``cell.latency_s`` is split evenly between the two directions; the scale
    is ``cell.scale`` unless ``policy`` chooses it. The task numbers the trial ``trial_index`` (its
    row's ``trial``: its place in a session, 0-based). ``operator_rate_hz`` samples the operator at
    another rate than its default (250 Hz). Raises ``OfflineError`` if the trial does not finish.
    """
    config = SimOperatorConfig(seed=user_seed)
    if operator_rate_hz is not None:
        config = SimOperatorConfig(seed=user_seed, rate_hz=operator_rate_hz)
    one_way = FixedDelay(cell.latency_s / 2)
    run = run_offline(
        SimOperatorDevice(config),
        Cursor2D(Cursor2DConfig(trials=1, seed=trial_seed, first_trial=trial_index)),
        forward=one_way,
        back=one_way,
        policy=FixedScale(cell.scale) if policy is None else policy,
        seed=trial_seed,
        user=user,
    )
    if not run.rows:
        raise OfflineError(
            f"user {user} (seed {user_seed}), cell {cell.label()}, trial seed {trial_seed}: the trial did "
            f"not finish in {run.end_s:.0f} simulated s"
        )
    return run.rows[0]
