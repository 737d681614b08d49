"""The follower runner's logic around the real cursor2d backend, on a simulated clock; and its shell
(``run_follower``) on a real Zenoh session, where the behaviour needs the threads."""

from __future__ import annotations

import math
import threading
from collections.abc import Callable
from typing import Any

import numpy as np
import pytest

from robots.base import CameraFrame
from robots.cursor2d.backend import Cursor2D
from robots.cursor2d.config import Cursor2DConfig
from robots.cursor2d.task import FittsTask
from teleop_core import keys
from teleop_core.bus import BusConfig
from teleop_core.follower_core import FollowerCore
from teleop_core.messages import FollowerCommand, FollowerState, TaskEvent, decode, encode
from teleop_core.roles.follower import FollowerConfig, run_follower

CENTRE = (1280.0, 540.0, 0.0)
WATCHDOG_S = 0.1
DT_S = 0.001


def _core(*, max_speed: float | None = None, trials: int = 1) -> FollowerCore:
    backend = Cursor2D(Cursor2DConfig(trials=trials))
    return FollowerCore(backend, sender="fol", watchdog_s=WATCHDOG_S, max_speed=max_speed, now_s=0.0)


def _command(
    seq: int, x: float, y: float = 0.0, *, engaged: bool = True, clicks: int = 0, scale: float = 0.5
) -> FollowerCommand:
    """A command ``(x, y)`` px from the ring centre."""
    return FollowerCommand(
        sender="gw",
        seq=seq,
        t_s=100.0 + seq,
        position=(CENTRE[0] + x, CENTRE[1] + y, 0.0),
        engaged=engaged,
        scale=scale,
        clicks=clicks,
        leader="lead",
        leader_seq=1000 + seq,
        leader_t_s=5000.0 + seq,
        gateway_t_s=200.0 + seq,
    )


def _cycle(core: FollowerCore, now_s: float) -> FollowerState:
    core.tick(DT_S, now_s)
    return core.state(now_s)


def _offset(state: FollowerState) -> tuple[float, float]:
    return (state.position[0] - CENTRE[0], state.position[1] - CENTRE[1])


def test_holds_at_the_ring_centre_until_the_first_command() -> None:
    core = _core()
    state = _cycle(core, 0.5)
    assert state.holding and core.holding
    assert state.position == CENTRE
    assert state.command_seq is None and state.leader_seq is None
    assert state.leader_t_s is None and state.gateway_t_s is None and state.applied_t_s is None
    assert not state.engaged and state.scale == 1.0 and state.commands_applied == 0
    assert decode(encode(state), FollowerState) == state


def test_state_echoes_the_last_applied_command() -> None:
    core = _core()
    core.on_command(_command(1, 0.0), 0.010)
    core.on_command(_command(2, 5.0, engaged=False, scale=0.25), 0.020)
    state = _cycle(core, 0.021)
    assert (state.sender, state.seq, state.t_s) == ("fol", 1, 0.021)
    assert not state.holding
    assert state.command_seq == 2 and state.leader_seq == 1002
    assert state.leader_t_s == 5002.0 and state.gateway_t_s == 202.0
    assert state.applied_t_s == 0.020
    assert not state.engaged and state.scale == 0.25
    assert state.commands_applied == 2 and core.commands_applied == 2
    assert _offset(state) == (5.0, 0.0)
    assert state.task is not None and state.task.trial == 0
    assert _cycle(core, 0.022).seq == 2
    assert decode(encode(state), FollowerState) == state


def test_the_first_command_is_taken_as_relative_to_where_the_follower_is() -> None:
    core = _core()
    core.on_command(_command(1, -300.0, 100.0), 0.0)  # the gateway's frame is off by (-300, 100)
    assert _offset(_cycle(core, 0.001)) == (0.0, 0.0)
    core.on_command(_command(2, -290.0, 95.0), 0.01)
    assert _offset(_cycle(core, 0.011)) == (10.0, -5.0)


def _stream(core: FollowerCore, commands: list[tuple[float, float]], *, tick: bool = True) -> FollowerState:
    """Commands (t_s, x) every given time, ticking at 1 kHz between them; returns the last state."""
    state = None
    for seq, (t_s, x) in enumerate(commands, start=1):
        core.on_command(_command(seq, x), t_s)
        if tick:
            state = _cycle(core, t_s)
    assert state is not None or not tick
    return state  # type: ignore[return-value]


def test_watchdog_holds_and_resume_re_bases_without_a_jump() -> None:
    core = _core()
    state = _stream(core, [(k * 0.01, float(k)) for k in range(11)])  # to +10 px at t = 0.1
    assert _offset(state) == (10.0, 0.0) and not state.holding
    assert not _cycle(core, 0.1 + WATCHDOG_S).holding  # exactly the limit: still fresh
    state = _cycle(core, 0.1 + WATCHDOG_S + 0.001)
    assert state.holding
    assert _offset(state) == (10.0, 0.0)
    for k in range(300):  # no commands for 0.3 s: it stays held where it was
        state = _cycle(core, 0.202 + k * DT_S)
    assert state.holding and _offset(state) == (10.0, 0.0)
    # the stream comes back having moved on to +150 px: the follower re-bases instead of jumping
    core.on_command(_command(50, 150.0), 0.6)
    state = _cycle(core, 0.6)
    assert not state.holding
    assert _offset(state) == (10.0, 0.0)
    assert state.command_seq == 50
    core.on_command(_command(51, 153.0, -2.0), 0.61)
    state = _cycle(core, 0.61)
    assert _offset(state) == pytest.approx((13.0, -2.0))
    # the state says what is added to the commands, so a viewer can line them up with the follower
    assert state.rebase_offset == (-140.0, 0.0, 0.0)  # at +13 px while commanded +153 px


def test_a_stall_without_ticks_still_ends_in_a_re_base() -> None:
    core = _core()
    core.on_command(_command(1, 0.0), 0.0)
    core.on_command(_command(2, 4.0), 0.01)
    # the follower's own loop stalls for 0.5 s; meanwhile the command stream moved by 300 px
    core.on_command(_command(3, 304.0), 0.51)
    state = _cycle(core, 0.51)
    assert _offset(state) == (4.0, 0.0)
    assert not state.holding


def test_speed_limit_clamps_the_step_and_flags_it() -> None:
    core = _core(max_speed=200.0)  # px/s
    core.on_command(_command(1, 0.0), 1.0)  # the first command is never limited
    state = _cycle(core, 1.0)
    assert "speed_limited" not in state.flags
    core.on_command(_command(2, 50.0), 1.05)  # 50 px in 0.05 s: only 10 px allowed
    state = _cycle(core, 1.05)
    assert _offset(state) == pytest.approx((10.0, 0.0))
    assert "speed_limited" in state.flags
    core.on_command(_command(3, 50.0), 1.1)  # still behind: 10 px more
    state = _cycle(core, 1.1)
    assert _offset(state) == pytest.approx((20.0, 0.0)) and "speed_limited" in state.flags
    core.on_command(_command(4, 25.0), 1.15)  # 5 px away: reached, flag cleared
    state = _cycle(core, 1.15)
    assert _offset(state) == pytest.approx((25.0, 0.0)) and "speed_limited" not in state.flags


def test_speed_limit_keeps_the_direction() -> None:
    core = _core(max_speed=200.0)
    core.on_command(_command(1, 0.0), 0.0)
    core.on_command(_command(2, 30.0, 40.0), 0.05)  # 50 px away, 10 px allowed
    assert _offset(_cycle(core, 0.05)) == pytest.approx((6.0, 8.0))


def test_speed_limit_of_a_repeated_command_at_the_same_instant_allows_nothing() -> None:
    core = _core(max_speed=100.0)
    core.on_command(_command(1, 0.0), 1.0)
    core.on_command(_command(2, 10.0), 1.0)
    assert _offset(_cycle(core, 1.0)) == (0.0, 0.0)


def test_backend_clamping_is_reported_in_the_flags() -> None:
    core = _core()
    core.on_command(_command(1, 0.0), 0.0)
    core.on_command(_command(2, 5000.0, -5000.0), 0.01)
    state = _cycle(core, 0.01)
    assert state.position == (2560.0, 0.0, 0.0)
    assert state.flags == ("clamped",)
    core.on_command(_command(3, 0.0), 0.02)
    assert _cycle(core, 0.02).flags == ()


def _built(core: FollowerCore, now_s: float) -> list[TaskEvent]:
    return [pending.build() for pending in core.take_events(now_s)]


def test_events_are_stamped_with_sender_and_sequence() -> None:
    core = _core()
    (start,) = _built(core, 0.5)
    assert (start.sender, start.seq, start.t_s, start.kind, start.trial) == ("fol", 1, 0.5, "trial_start", 0)
    assert len(start.targets) == 10
    assert core.take_events(0.6) == []
    core.on_command(_command(1, 0.0, clicks=4), 1.0)  # the first count seen is the baseline
    assert core.take_events(1.0) == []
    core.on_command(_command(2, 1.0, clicks=5), 1.05)
    core.on_command(_command(3, 2.0, clicks=7), 1.06)
    assert core.take_events(1.06) == []  # clicks take effect in the next control cycle
    core.tick(0.01, 1.07)
    events = _built(core, 1.3)
    assert [(e.kind, e.seq, e.t_s, e.sender) for e in events] == [("click", k, 1.3, "fol") for k in (2, 3, 4)]
    assert events[0].position == (CENTRE[0] + 1.0, CENTRE[1], 0.0)
    assert events[2].position == (CENTRE[0] + 2.0, CENTRE[1], 0.0)


class _CountingTask(FittsTask):
    """The real Fitts task, counting how often a trial's metrics are computed."""

    computed = 0

    def _extra_metrics(self, time_s: np.ndarray, extras: np.ndarray) -> dict[str, float]:
        self.computed += 1
        return {}


def _counting_core_after_a_trial() -> tuple[FollowerCore, _CountingTask]:
    """A core whose backend has just ended trial 0 of 2 (ten clicks along a line), events not taken."""
    core = _core(trials=2)
    assert isinstance(core.backend, Cursor2D)
    core.backend.task = task = _CountingTask(core.backend.config)
    core.on_command(_command(1, 0.0), 0.01)  # the click baseline
    for k in range(10):
        core.on_command(_command(2 * k + 2, 30.0 * k + 10.0, 5.0, clicks=k), 0.05 + 0.1 * k)
        core.tick(0.01, 0.06 + 0.1 * k)
        core.on_command(_command(2 * k + 3, 30.0 * k + 20.0, clicks=k + 1), 0.1 + 0.1 * k)
        core.tick(0.01, 0.11 + 0.1 * k)
    return core, task


def test_a_trial_end_is_numbered_in_order_and_its_metrics_computed_only_when_built() -> None:
    core, task = _counting_core_after_a_trial()
    pending = core.take_events(1.2)  # what the runner does under its lock: no metrics yet
    kinds = [p.occurrence.kind for p in pending]
    assert kinds == ["trial_start"] + ["click"] * 10 + ["trial_end", "trial_start"]
    assert [p.seq for p in pending] == list(range(1, 14))
    assert task.computed == 0
    # the next trial goes on before they are built: the finished trial's metrics are its own
    core.on_command(_command(30, 500.0, clicks=11), 1.3)
    core.tick(0.01, 1.31)
    core.on_command(_command(31, 900.0, -300.0), 1.4)
    core.tick(0.01, 1.41)
    events = [p.build() for p in pending]  # after the lock
    assert task.computed == 1
    end = events[11]
    assert (end.kind, end.trial, end.seq, end.t_s) == ("trial_end", 0, 12, 1.2)
    _, untouched = _counting_core_after_a_trial()
    expected = untouched.take_events()[-2].metrics
    assert end.metrics == expected and math.isfinite(expected["throughput"]) and expected["scale"] == 0.5
    assert pending[11].build() == end and task.computed == 1  # computed once
    (click,) = _built(core, 1.5)
    assert (click.kind, click.trial, click.seq) == ("click", 1, 14)


@pytest.mark.parametrize(
    ("kwargs", "match"), [({"watchdog_s": 0.0}, "watchdog_s"), ({"max_speed": -1.0}, "max_speed")]
)
def test_validation(kwargs: dict, match: str) -> None:
    options = {"sender": "fol", "watchdog_s": 0.1, "now_s": 0.0} | kwargs
    with pytest.raises(ValueError, match=match):
        FollowerCore(Cursor2D(Cursor2DConfig()), **options)


@pytest.mark.parametrize("seed", range(3))
def test_position_is_continuous_across_random_stalls(seed: int) -> None:
    """Whatever the gaps in the stream, the follower moves at most the commanded step per command."""
    rng = np.random.default_rng(seed)
    core = _core()
    t_s, x, previous = 0.0, 0.0, None
    for seq in range(1, 400):
        step = float(rng.normal() * 3)
        gap_s = float(rng.choice((0.01, 0.01, 0.01, 0.15, 0.5)))
        t_s += gap_s
        x += step + (float(rng.normal() * 200) if gap_s > WATCHDOG_S else 0.0)  # the stream moved on
        if rng.random() < 0.5:
            _cycle(core, t_s - gap_s / 2)
        core.on_command(_command(seq, x), t_s)
        state = _cycle(core, t_s)
        if previous is not None:
            moved = abs(state.position[0] - previous[0])
            assert moved <= abs(step) + 1e-9
        previous = state.position


def test_a_duplicate_or_reordered_command_is_rejected_not_applied() -> None:
    core = _core()
    core.on_command(_command(1, 0.0), 0.001)
    core.on_command(_command(3, 10.0), 0.002)
    core.on_command(_command(2, 5.0), 0.003)  # arrived late: older than one already applied
    core.on_command(_command(3, 10.0), 0.004)  # a duplicate
    state = _cycle(core, 0.005)
    assert _offset(state) == (10.0, 0.0) and state.command_seq == 3
    assert core.rejects.counts == {"follower_command:out_of_order": 2}


def test_after_a_hold_a_restarted_gateway_numbering_from_one_is_followed() -> None:
    core = _core()
    core.on_command(_command(50, 0.0), 0.001)
    _cycle(core, 0.001 + WATCHDOG_S + 0.01)  # the gateway died: hold
    core.on_command(_command(1, 0.0), 1.0)
    assert _cycle(core, 1.001).command_seq == 1 and not core.rejects.counts


class _FailingCamera(Cursor2D):
    """The cursor2d backend with a camera that fails at one ``stage`` of a frame."""

    def __init__(self, config: Cursor2DConfig, stage: str) -> None:
        super().__init__(config)
        self.stage = stage
        self.failing = threading.Event()  # set just before the failure

    @property
    def camera_rate_hz(self) -> float:
        return 50.0

    def camera_snapshot(self) -> tuple[float, float, float]:
        if self.stage == "the snapshot":
            self.failing.set()
            raise RuntimeError("no scene")
        return self._position

    def render(self, snapshot: tuple[float, float, float]) -> CameraFrame:
        self.failing.set()
        if self.stage == "rendering":
            raise RuntimeError("no GL context")
        unencodable: Any = object()  # "publishing": a frame whose data the message cannot encode
        return CameraFrame(camera="endoscope", format="png", width_px=1, height_px=1, data=unencodable)


@pytest.mark.filterwarnings("error::pytest.PytestUnhandledThreadExceptionWarning")
@pytest.mark.parametrize("stage", ["the snapshot", "rendering", "publishing"])
def test_a_failing_camera_is_turned_off_with_one_line_and_the_follower_carries_on(
    stage: str, session_name: str, open_probe: Callable[..., Any], caplog: pytest.LogCaptureFixture
) -> None:
    probe = open_probe(session=session_name)
    states = probe.watch(keys.follower_state(session_name, "follower"), FollowerState)
    backend = _FailingCamera(Cursor2DConfig(), stage)
    config = FollowerConfig(bus=BusConfig(session=session_name, multicast_scouting=False))
    stop = threading.Event()
    runner = threading.Thread(target=run_follower, args=(config, probe.bus, backend, stop))
    runner.start()
    try:
        assert backend.failing.wait(10.0), "the camera never ran"
        since = len(states.items)
        states.wait(lambda m: True, since=since + 20, timeout_s=10.0, what="20 states after the failure")
        assert runner.is_alive()
    finally:
        stop.set()
        runner.join()
    lines = [
        r.getMessage()
        for r in caplog.records
        if r.name == "teleop_core.roles.follower" and r.levelname == "ERROR"
    ]
    assert len(lines) == 1 and lines[0].startswith(f"follower follower: camera off, {stage} failed: "), lines
