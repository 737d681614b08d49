"""The loop as real processes: bad input on every key, a gateway killed mid-trial, start order, a router.

Each test starts real ``telescale`` roles (``python -m teleop_core``) over loopback Zenoh with a
unique session, explicit endpoints and multicast scouting off. The test process opens its own
Zenoh session (the probe) to watch states and status and to publish bad messages. The leader is
the ``scripted`` device playing a smooth closed trajectory in a loop, so the follower's motion is
known exactly: follower position = constant + scale × leader position, between re-bases.
"""

from __future__ import annotations

import itertools
import json
import logging
import math
import re
import time
from collections import Counter
from datetime import datetime
from pathlib import Path

import numpy as np
import pytest

from teleop_core import keys
from teleop_core.demo import free_tcp_port, loopback_role_args, telescale_command
from teleop_core.messages import (
    FollowerCommand,
    FollowerState,
    GatewayStatus,
    LeaderSample,
    Message,
    TaskEvent,
    encode,
)

log = logging.getLogger(__name__)
pytestmark = pytest.mark.timeout(120)

WATCHDOG_S = 0.1  # the follower's default --watchdog-ms 100
PERIOD_S = 40.0  # the trajectory: x = 1280 + 200 sin(2πt/40), y = 540 + 50 sin(2πt/5), closed after 40 s
STARTUP_LINE = {
    "leader": "leader leader: device",
    "gateway": "gateway gateway:",
    "follower": "follower follower: backend",
    "router": "router up",
}


class Trajectory:
    """A smooth closed trajectory for the scripted leader; ``v_max`` bounds the leader's speed."""

    def __init__(self, path: Path) -> None:
        t = np.linspace(0.0, PERIOD_S, 2001)
        x = 1280.0 + 200.0 * np.sin(2 * math.pi * t / PERIOD_S)
        y = 540.0 + 50.0 * np.sin(2 * math.pi * t / 5.0)
        x[-1], y[-1] = x[0], y[0]  # exactly closed, so looping never jumps
        rows = "\n".join(
            f"{a!r},{b!r},{c!r}" for a, b, c in zip(t.tolist(), x.tolist(), y.tolist(), strict=True)
        )
        path.write_text("t_s,x,y\n" + rows + "\n")
        self.path = path
        # playback interpolates linearly between rows, so the fastest segment bounds the speed
        self.v_max = float(np.max(np.hypot(np.diff(x), np.diff(y)) / np.diff(t)))


@pytest.fixture
def trajectory(tmp_path: Path) -> Trajectory:
    return Trajectory(tmp_path / "trajectory.csv")


def role_command(role: str, bus_args: list[str], trajectory: Trajectory, *, scale: float = 1.0) -> list[str]:
    if role == "leader":
        extra = ["--device", "scripted", "-o", f"path={trajectory.path}", "-o", "loop=true"]
    elif role == "gateway":
        extra = ["--scale", str(scale), "--seed", "0"]
    elif role == "follower":
        extra = ["--backend", "cursor2d", "-o", "trials=0"]
    else:
        extra = []
    return telescale_command(role, *extra, *bus_args)


def start_loop(roles, session: str, endpoint: str, trajectory: Trajectory, *, scale: float = 1.0) -> None:
    """Follower, gateway and leader as peers connecting to ``endpoint`` (the probe listens there)."""
    bus_args = loopback_role_args(session, endpoint)
    for role in ("follower", "gateway", "leader"):
        roles.start(role, role_command(role, bus_args, trajectory, scale=scale))
    for role in ("follower", "gateway", "leader"):
        roles.wait_log(role, STARTUP_LINE[role])


def position(state: FollowerState) -> np.ndarray:
    return np.array(state.position[:2])


def following(min_applied: int = 0):
    return lambda s: not s.holding and s.commands_applied > min_applied


# --- 1. bad input on every key ---------------------------------------------------------------------

_SENTINEL = "__bad__"


def bad_payloads(valid: Message) -> list[tuple[str, bytes]]:
    """(kind it must be counted as, payload): malformed, wrong-schema, non-finite, out-of-range."""
    body = json.loads(encode(valid))
    field = "position" if body.get("position") is not None else "t_s"
    too_big = "1e7" if field == "position" else "1e11"  # position is bounded by ±1e6, t_s by 1e10

    def with_value(token: str) -> bytes:
        bad = dict(body, **{field: [_SENTINEL, 0.0, 0.0] if field == "position" else _SENTINEL})
        return json.dumps(bad).replace(f'"{_SENTINEL}"', token).encode()

    return [
        ("malformed", encode(valid)[:-5]),  # truncated JSON
        ("schema", json.dumps(dict(body, type="gateway_status")).encode()),  # wrong type tag
        ("schema", json.dumps({k: v for k, v in body.items() if k != "seq"}).encode()),  # missing field
        ("non_finite", with_value("null")),  # how the encoder writes NaN
        ("non_finite", with_value("1e999")),  # parses to infinity
        ("range", with_value(too_big)),
    ]


def logged_rejections(text: str) -> Counter[str]:
    """``topic:kind`` -> number of rejection warnings in a process log."""
    return Counter(f"{t}:{k}" for t, k in re.findall(r"rejected a (\w+) message \((\w+)\)", text))


def test_bad_input_on_every_key_is_rejected_counted_and_logged_once(
    roles, open_probe, session_name, trajectory
):
    session = session_name
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    probe = open_probe(session=session, listen=(endpoint,))
    states = probe.watch(keys.follower_state(session, "follower"), FollowerState)
    statuses = probe.watch(keys.gateway_status(session), GatewayStatus)
    start_loop(roles, session, endpoint, trajectory)
    states.wait(following(100), timeout_s=30, what="the loop to run")

    at = (1280.0, 540.0, 0.0)
    state = FollowerState(
        sender="probe", seq=1, t_s=1.0, position=at, holding=False, engaged=True, scale=1.0,
        commands_applied=1, rejected=0,
    )  # fmt: skip
    targets = [  # key, message type its subscriber expects, topic in the counts, process that counts
        (keys.leader_feedback(session, "leader"), state, "leader_feedback", "leader"),
        (keys.leader_sample(session, "leader"), LeaderSample(sender="probe", seq=1, t_s=1.0, position=at),
         "leader_sample", "gateway"),
        (keys.follower_command(session, "follower"), FollowerCommand(
            sender="probe", seq=1, t_s=1.0, position=at, engaged=True, scale=1.0, leader="leader",
            leader_seq=1, leader_t_s=1.0, gateway_t_s=1.0), "follower_command", "follower"),
        (keys.follower_state(session, "follower"), state, "follower_state", "gateway"),
        (keys.task_events(session), TaskEvent(sender="probe", seq=1, t_s=1.0, kind="click", trial=0),
         "task_event", "gateway"),
    ]  # fmt: skip
    copies = 3
    expected: dict[str, Counter[str]] = {"leader": Counter(), "gateway": Counter(), "follower": Counter()}
    for key, valid, topic, process in targets:
        bad = bad_payloads(valid)
        for kind, _ in bad:
            expected[process][f"{topic}:{kind}"] += copies
        probe.publish_raw(key, [payload for _, payload in bad] * copies)
    log.info("expected rejection counts: %s", dict(expected))

    # every rejection is counted: the gateway in its status, the follower in its state
    statuses.wait(
        lambda s: Counter(s.rejected) == expected["gateway"],
        timeout_s=20,
        what=f"gateway status rejected == {dict(expected['gateway'])}",
    )
    states.wait(
        lambda s: s.rejected == expected["follower"].total(),
        timeout_s=20,
        what=f"follower state rejected == {expected['follower'].total()}",
    )
    for process in ("leader", "gateway", "follower"):  # the leader only logs (it publishes no status)
        for label in expected[process]:
            topic, kind = label.split(":")
            roles.wait_log(process, f"rejected a {topic} message ({kind})", timeout_s=20)

    # the loop still works: the follower keeps following valid commands from the gateway
    before = states.latest()
    since = len(states.items)
    _, after = states.wait(
        lambda s: not s.holding and s.commands_applied >= before.commands_applied + 250,
        since=since,
        timeout_s=20,
        what="250 more commands applied after the bad input",
    )
    assert np.linalg.norm(position(after) - position(before)) > 0, "the follower stopped moving"
    assert after.rejected == expected["follower"].total(), "a valid command was rejected"
    roles.assert_alive()

    # each kind logged exactly once per process, however many arrived
    for process, counts in expected.items():
        logged = logged_rejections(roles.log(process))
        assert logged == Counter(dict.fromkeys(counts, 1)), f"{process} logged {dict(logged)}"


# --- 2. killing the gateway mid-trial --------------------------------------------------------------


def test_gateway_killed_mid_trial_holds_then_resumes_without_a_jump(
    roles, open_probe, session_name, trajectory
):
    session, scale = session_name, 0.5
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    probe = open_probe(session=session, listen=(endpoint,))
    states = probe.watch(keys.follower_state(session, "follower"), FollowerState)
    start_loop(roles, session, endpoint, trajectory, scale=scale)
    _, first = states.wait(following(250), timeout_s=30, what="the loop to run (250 commands applied)")
    start_index = next(i for i, (_, s) in enumerate(states.items) if not s.holding)

    since = len(states.items)
    roles.kill("gateway")  # SIGKILL: no goodbye on the bus
    killed_s = time.monotonic()
    held_at_s, held = states.wait(lambda s: s.holding, since=since, timeout_s=10, what="the follower to hold")
    hold_after_s = held.t_s - held.applied_t_s  # on the follower's own clock
    log.info(
        "follower held %.0f ms after its last command (watchdog %.0f ms); seen %.0f ms after the kill",
        hold_after_s * 1e3,
        WATCHDOG_S * 1e3,
        (held_at_s - killed_s) * 1e3,
    )
    assert hold_after_s >= WATCHDOG_S, "the follower held before its watchdog limit"
    assert hold_after_s < WATCHDOG_S + 2.0, "the follower's watchdog did not act"
    time.sleep(1.5)  # a real outage: the leader keeps moving while the follower holds
    resume_since = len(states.items)
    held_index = next(i for i in range(since, resume_since) if states.items[i][1] is held)
    outage = [s for _, s in states.items[held_index:resume_since]]
    assert all(s.holding and s.position == held.position for s in outage), "it moved without a gateway"

    roles.start(
        "gateway-restarted",
        role_command("gateway", loopback_role_args(session, endpoint), trajectory, scale=scale),
    )
    _, resumed = states.wait(
        lambda s: not s.holding, since=resume_since, timeout_s=30, what="the follower to resume"
    )
    _, last = states.wait(
        lambda s: not s.holding and s.commands_applied >= resumed.commands_applied + 250,
        since=resume_since,
        timeout_s=20,
        what="the trial to continue (250 commands after the restart)",
    )
    roles.assert_alive()
    assert last.task is not None and first.task is not None
    assert (last.task.trial, last.task.clicks) == (first.task.trial, first.task.clicks), "the trial restarted"

    # continuity. Between re-bases the follower is constant + scale × leader position, and the leader
    # moves at most v_max per second of its own clock (states echo the leader time of the command
    # they applied), so no step between two received states may exceed scale·v_max·Δleader_t. A
    # re-base only ever shrinks a step (the follower stays where it is).
    trace = [s for _, s in states.items[start_index:] if s.leader_t_s is not None]
    for a, b in itertools.pairwise(trace):
        step = float(np.linalg.norm(position(b) - position(a)))
        allowed = scale * trajectory.v_max * abs(b.leader_t_s - a.leader_t_s) + 1e-6
        assert step <= allowed, (
            f"follower step {step:.3f} px > {allowed:.3f} px between seq {a.seq} and {b.seq}"
        )
    # Across the restart the follower re-bases on the first new command, so it continues from where
    # it held: the step is at most the leader's motion over a few samples. Allow 0.1 s of it
    # (25 samples at 250 Hz, room for a scheduler stall): scale·v_max·0.1 s ≈ 3.5 px, against the
    # scale × (leader motion during the ≥ 1.5 s outage) a missing re-base would show.
    index = next(i for i, s in enumerate(trace) if s is resumed)
    before, after = trace[index - 1], trace[index]
    step = float(np.linalg.norm(position(after) - position(before)))
    bound = scale * trajectory.v_max * 0.1
    log.info(
        "step across the restart %.3f px (bound %.2f px); the leader moved for %.2f s meanwhile",
        step,
        bound,
        after.leader_t_s - before.leader_t_s,
    )
    assert before.holding and not after.holding
    assert step <= bound, f"the follower jumped {step:.2f} px across the gateway restart (bound {bound:.2f})"


# --- 3. start order does not matter ----------------------------------------------------------------


def logged_at_s(text: str, line: str) -> float:
    """Wall-clock time (s since the epoch) of the first log record containing ``line``."""
    record = next(r for r in text.splitlines() if line in r)
    return datetime.strptime(record[:23], "%Y-%m-%d %H:%M:%S,%f").timestamp()


@pytest.mark.parametrize(
    "order", [("follower", "gateway", "leader"), ("leader", "follower", "gateway")], ids="-then-".join
)
def test_start_order_does_not_matter(roles, open_probe, session_name, trajectory, order):
    """The gateway listens; the others connect to it, also when they start before it exists."""
    session = session_name
    gateway_endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    peer = ["--session", session, "--no-multicast-scouting", "--listen", "tcp/127.0.0.1:0"]
    bus_args = {
        "gateway": [*peer[:3], "--listen", gateway_endpoint],
        "leader": [*peer, "--connect", gateway_endpoint],
        "follower": [*peer, "--connect", gateway_endpoint],
    }
    probe = open_probe(session=session, connect=(gateway_endpoint,), listen=("tcp/127.0.0.1:0",))
    states = probe.watch(keys.follower_state(session, "follower"), FollowerState)
    for i, role in enumerate(order):
        roles.start(role, role_command(role, bus_args[role], trajectory))
        roles.wait_log(role, STARTUP_LINE[role])  # up: its session is open and declared
        if i < len(order) - 1:
            time.sleep(1.0)  # let the early ones fail to connect and back off
    first_s, first = states.wait(
        lambda s: s.commands_applied > 0, timeout_s=15, what="the first applied command"
    )
    # the last process was up when it logged its start-up line (after opening its session and
    # declaring everything); the log's wall-clock stamp and the arrival here share this machine's clock
    first_wall_s = time.time() - (time.monotonic() - first_s)
    up_wall_s = logged_at_s(roles.log(order[-1]), STARTUP_LINE[order[-1]])
    log.info(
        "start order %s: first command applied %.0f ms after the last process (%s) was up, "
        "%.0f ms after it was started",
        " -> ".join(order),
        (first_wall_s - up_wall_s) * 1e3,
        order[-1],
        (first_s - roles.started_s[order[-1]]) * 1e3,
    )
    states.wait(following(first.commands_applied + 250), timeout_s=20, what="250 more commands applied")
    roles.assert_alive()


# --- 4. through a router, clients started before it ------------------------------------------------


def test_router_with_clients_started_before_it(roles, open_probe, session_name, trajectory):
    session = session_name
    router_endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    client = [
        "--session",
        session,
        "--no-multicast-scouting",
        "--mode",
        "client",
        "--connect",
        router_endpoint,
    ]
    roles.start("follower", role_command("follower", client, trajectory))
    roles.wait_log("follower", "waiting for a router")  # open_bus retries for a client
    router_args = ["--session", session, "--no-multicast-scouting", "--listen", router_endpoint]
    roles.start("router", telescale_command("router", *router_args))
    roles.wait_log("router", STARTUP_LINE["router"])
    probe = open_probe(session=session, mode="client", connect=(router_endpoint,))
    states = probe.watch(keys.follower_state(session, "follower"), FollowerState)
    for role in ("gateway", "leader"):
        roles.start(role, role_command(role, client, trajectory))
    _, first = states.wait(following(0), timeout_s=30, what="commands through the router")
    states.wait(following(first.commands_applied + 250), timeout_s=20, what="250 more commands applied")
    roles.assert_alive()
    assert "zenoh router session" in roles.log("router")
    for role in ("follower", "gateway", "leader"):
        assert "zenoh client session" in roles.log(role), f"{role} did not run as a client"


# --- 5. a follower that exits when its task is done ------------------------------------------------


def test_a_follower_exiting_when_done_lets_its_last_events_reach_the_bus(roles, open_probe, session_name):
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    probe = open_probe(session=session_name, listen=(endpoint,))
    events = probe.watch(keys.task_events(session_name), TaskEvent)
    bus_args = loopback_role_args(session_name, endpoint)
    follower = roles.start(
        "follower",
        telescale_command(
            "follower", "--backend", "cursor2d", "-o", "trials=1", "-o", "n_targets=2", "--exit-when-done",
            *bus_args,
        ),
    )  # fmt: skip
    roles.start("gateway", telescale_command("gateway", "--scale", "1.0", *bus_args))
    roles.start("leader", telescale_command("leader", "--device", "sim-operator", "--seed", "1", *bus_args))
    assert follower.wait(90) == 0
    kinds = [event.kind for _, event in events.items]
    # the process is gone: everything it published last must have left before its session closed
    assert kinds.count("click") == 2 and kinds[-2:] == ["trial_end", "task_done"], kinds
