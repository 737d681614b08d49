"""The offline loop: the live cores on a simulated clock, and how it compares with the live loop."""

from __future__ import annotations

import math

import numpy as np
import pytest

from modeling.plans import Cell
from modeling.trials import METRIC_COLUMNS, TRIAL_COLUMNS
from robots.cursor2d.backend import Cursor2D
from robots.cursor2d.config import Cursor2DConfig
from robots.sim_operator.config import SimOperatorConfig
from robots.sim_operator.device import SimOperatorDevice
from teleop_core import keys
from teleop_core.delay_line import DelayModel, FixedDelay, TraceDelay
from teleop_core.demo import free_tcp_port, loopback_role_args, telescale_command
from teleop_core.messages import GatewayStatus, TaskEvent
from teleop_core.offline import OfflineRun, run_offline, simulate_cell
from teleop_core.scaling import FixedScale, ScalePolicy, ScheduleScale
from teleop_core.session import TrialCollector


def run(
    *,
    seed: int = 0,
    trials: int = 1,
    delay: DelayModel | None = None,
    policy: ScalePolicy | None = None,
    limit_s: float = 600.0,
    operator_rate_hz: float = 250.0,
) -> OfflineRun:
    """The live demo's loop offline: sim operator ``seed``, the 2D task with targets from ``seed``."""
    one_way = delay or FixedDelay(0.125)
    return run_offline(
        SimOperatorDevice(SimOperatorConfig(seed=seed, rate_hz=operator_rate_hz)),
        Cursor2D(Cursor2DConfig(trials=trials, seed=seed)),
        forward=one_way,
        back=one_way,
        policy=policy or FixedScale(0.4),
        seed=seed,
        user=f"sim{seed}",
        limit_s=limit_s,
    )


@pytest.fixture(scope="module")
def one_trial() -> OfflineRun:
    return run()


def trial_ends(result: OfflineRun) -> list[TaskEvent]:
    return [event for event in result.events if event.kind == "trial_end"]


def test_one_2d_trial_finishes_with_a_row_of_the_live_demos_columns(one_trial: OfflineRun) -> None:
    assert one_trial.finished and len(one_trial.rows) == 1
    row = one_trial.rows[0]
    # the demo's row: the standard columns, the measured RTT, then the rest of the task's metrics
    metrics = trial_ends(one_trial)[0].metrics
    assert list(row)[: len(TRIAL_COLUMNS) + 1] == [*TRIAL_COLUMNS, "rtt_measured_s"]
    assert set(row) == {*TRIAL_COLUMNS, "rtt_measured_s", *metrics}
    assert (row["user"], row["trial"], row["latency_s"], row["scale"]) == ("sim0", 0, 0.25, 0.4)
    assert row["throughput"] > 0 and row["movement_time_s"] > 0
    clicks = [event for event in one_trial.events if event.kind == "click"]
    assert len(clicks) == 10 and one_trial.events[-1].kind == "task_done"
    # the simulated clock ran as long as the trial took (9 movements from the first click), and
    # the status kept its 10 Hz
    assert one_trial.end_s > 9 * row["movement_time_s"]
    assert len(one_trial.statuses) == pytest.approx(one_trial.end_s * 10, abs=1)


def test_the_same_inputs_give_identical_rows_and_statuses(one_trial: OfflineRun) -> None:
    again = run()
    assert again.rows == one_trial.rows
    assert again.statuses == one_trial.statuses
    other_user = run(seed=1)
    assert other_user.rows[0]["throughput"] != one_trial.rows[0]["throughput"]


def test_the_set_delay_shows_in_the_measured_rtt(one_trial: OfflineRun) -> None:
    # the gateway's echo RTT leaves out the follower's hold, so on a simulated clock it is exact
    assert one_trial.rows[0]["rtt_measured_s"] == pytest.approx(0.25, abs=1e-9)
    assert {status.nominal_rtt_s for status in one_trial.statuses} == {0.25}
    # the leader reads its feedback at its next sample: up to one sample period more
    assert one_trial.leader_rtt_s is not None and 0.25 <= one_trial.leader_rtt_s <= 0.25 + 1 / 250
    no_delay = run(delay=FixedDelay(0.0))
    assert no_delay.rows[0]["rtt_measured_s"] == pytest.approx(0.0, abs=1e-9)
    assert no_delay.rows[0]["movement_time_s"] < one_trial.rows[0]["movement_time_s"]


def test_a_scale_policy_reaches_the_follower_trial_by_trial() -> None:
    result = run(trials=3, policy=ScheduleScale((1.0, 0.2, 0.7)))
    assert result.finished
    assert [row["trial"] for row in result.rows] == [0, 1, 2]
    assert [row["scale"] for row in result.rows] == [1.0, 0.2, 0.7]  # the scale the backend logged
    assert {status.scale for status in result.statuses} == {1.0, 0.2, 0.7}


def test_a_trace_delay_changes_the_measured_rtt_over_time() -> None:
    # one-way 50 ms for the first 8 s, then 250 ms: the round trip goes from 0.1 to 0.5 s
    trace = TraceDelay((0.0, 8.0), (0.05, 0.25))
    result = run(trials=0, delay=trace, limit_s=16.0)
    assert not result.finished and result.end_s == pytest.approx(16.0, abs=0.01)
    rtt = {round(status.t_s, 1): status.rtt_s for status in result.statuses}
    assert rtt[7.5] == pytest.approx(0.1, abs=1e-6)
    assert rtt[15.0] == pytest.approx(0.5, abs=0.01)  # filtered, 0.5 s time constant: settled by then
    nominal = {round(status.t_s, 1): status.nominal_rtt_s for status in result.statuses}
    assert (nominal[7.5], nominal[15.0]) == (0.1, 0.5)  # the trace's row at that time, both ways


def test_the_rows_metrics_are_the_backends_own_trial_end() -> None:
    result = run(trials=2)
    for row, event in zip(result.rows, trial_ends(result), strict=True):
        metrics = event.metrics
        assert row["trial"] == event.trial
        for column in METRIC_COLUMNS:
            assert row[column] == metrics[column], column
        assert row["scale"] == metrics["scale"]


def test_a_lossy_link_still_finishes_its_trial() -> None:
    lossy = run_offline(
        SimOperatorDevice(SimOperatorConfig(seed=2)),
        Cursor2D(Cursor2DConfig(trials=1, seed=2)),
        forward=FixedDelay(0.05),
        back=FixedDelay(0.05),
        policy=FixedScale(0.7),
        loss=0.2,
        seed=2,
    )
    assert lossy.finished
    assert lossy.statuses[-1].dropped_forward > 0 and lossy.statuses[-1].dropped_return > 0


def test_limit_s_stops_an_endless_task() -> None:
    result = run(trials=0, limit_s=3.0)
    assert not result.finished and result.end_s <= 3.0
    with pytest.raises(ValueError, match="limit_s must be"):
        run(limit_s=math.inf)


def test_simulate_cell_runs_one_trial_of_the_cell() -> None:
    row = simulate_cell(0, Cell(0.25, 0.4), trial_seed=0, user="sim0")
    assert row == run().rows[0]  # the demo's trial: user and targets from seed 0, 0.25 s, scale 0.4
    slow = simulate_cell(3, Cell(0.5, 0.15), trial_seed=7, user="u3", trial_index=6, operator_rate_hz=100.0)
    # numbered by the task itself, as a live session's follower numbers its trials
    assert (slow["user"], slow["trial"], slow["latency_s"], slow["scale"]) == ("u3", 6, 0.5, 0.15)


# ---- the same trial, live ------------------------------------------------------------------------


@pytest.mark.timeout(150)
def test_offline_and_live_demo_run_the_same_trial(roles, open_probe, session_name) -> None:
    """``telescale demo --delay 0.25 --scale 0.4 --seed 0``'s three processes against ``run()``.

    The live loop's timing differs (process start-up, wake-ups, the bus's latency), so the
    operator's noise falls differently and the metrics differ; the targets, the delay the loop
    measures and the number of clicks do not, and the performance is of the same user.
    """
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    probe = open_probe(session=session_name, listen=(endpoint,))
    events = probe.watch(keys.task_events(session_name), TaskEvent)
    statuses = probe.watch(keys.gateway_status(session_name), GatewayStatus)
    bus = loopback_role_args(session_name, endpoint)
    roles.start("follower", telescale_command("follower", "-o", "trials=1", "-o", "seed=0", *bus))
    roles.start(
        "gateway", telescale_command("gateway", "--delay", "0.25", "--scale", "0.4", "--seed", "0", *bus)
    )
    roles.start("leader", telescale_command("leader", "--device", "sim-operator", "--seed", "0", *bus))
    _, live_end = events.wait(lambda e: e.kind == "trial_end", timeout_s=120, what="the live trial_end")

    live_rows = _live_rows(events.items, statuses.items)
    offline = run()
    live_start = next(e for _, e in events.items if e.kind == "trial_start")
    offline_start = next(e for e in offline.events if e.kind == "trial_start")
    assert live_start.targets == offline_start.targets
    assert live_end.trial == 0 and len(live_rows) == 1
    live, simulated = live_rows[0], offline.rows[0]
    assert list(live) == list(simulated)
    assert (live["latency_s"], live["scale"]) == (simulated["latency_s"], simulated["scale"])
    assert sum(e.kind == "click" for _, e in events.items) == 10
    # the live echo RTT adds the bus's sub-millisecond hops and the release's wake-up
    assert 0.25 <= live["rtt_measured_s"] < 0.27
    ratio = live["movement_time_s"] / simulated["movement_time_s"]
    assert 0.5 < ratio < 2.0, (live, simulated)


def _live_rows(
    events: list[tuple[float, TaskEvent]], statuses: list[tuple[float, GatewayStatus]]
) -> list[dict[str, object]]:
    """The demo's rows: a ``TrialCollector`` fed the messages in the order they arrived."""
    collector = TrialCollector("sim0")
    merged = sorted([*events, *statuses], key=lambda item: item[0])
    for _, message in merged:
        if isinstance(message, GatewayStatus):
            collector.on_status(message)
        else:
            collector.on_event(message)
    return [dict(row) for row in collector.rows]


def test_offline_targets_follow_the_follower_seed() -> None:
    first = [e.targets for e in run(seed=0, trials=1, limit_s=1.0).events if e.kind == "trial_start"]
    again = [e.targets for e in run(seed=0, trials=1, limit_s=1.0).events if e.kind == "trial_start"]
    other = [e.targets for e in run(seed=5, trials=1, limit_s=1.0).events if e.kind == "trial_start"]
    assert first == again and first != other
    assert np.asarray(first[0]).shape == (10, 3)
