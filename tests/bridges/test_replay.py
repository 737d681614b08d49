"""``telescale replay``: a recording republished verbatim, re-keyed into another session, filtered."""

from __future__ import annotations

import threading
from pathlib import Path

import pytest

from bridges.recording import RecordingWriter
from bridges.replay import ReplayConfig, is_leader_sample
from teleop_core import keys
from teleop_core.bus import BusConfig
from teleop_core.demo import free_tcp_port, loopback_role_args, telescale_command
from teleop_core.messages import FollowerState, LeaderSample, encode

pytestmark = pytest.mark.timeout(120)

T0_NS = 1_800_000_000_000_000_000
OLD = "recorded"


def test_a_replay_moves_telescale_keys_into_the_new_session_and_keeps_others() -> None:
    assert (
        keys.in_session("telescale/old/leader/leader/sample", "new") == "telescale/new/leader/leader/sample"
    )
    assert keys.in_session("telescale/old/gateway/status", "new") == "telescale/new/gateway/status"
    assert keys.in_session("elsewhere/a/b", "new") == "elsewhere/a/b"
    with pytest.raises(ValueError, match="session must be"):
        keys.in_session("telescale/old/task/events", "Bad Session")
    assert is_leader_sample("telescale/old/leader/l2/sample")
    assert not is_leader_sample("telescale/old/leader/l2/feedback")
    assert not is_leader_sample("telescale/old/follower/f/command")


@pytest.mark.parametrize(
    ("field", "value", "message"),
    [
        ("speed", 0.0, "speed must be in"),
        ("speed", -1.0, "speed must be in"),
        ("wait_for", frozenset({"gateway"}), "id in wait-for 'gateway'"),
        ("wait_timeout_s", 0.0, "wait_timeout_s must be > 0"),
    ],
)
def test_replay_config_names_the_bad_field(field: str, value: object, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        ReplayConfig(path=Path("r.mcap"), bus=BusConfig(session="s"), **{field: value})


@pytest.fixture
def recording(tmp_path: Path) -> tuple[Path, list[tuple[str, bytes]]]:
    """200 ms of a session: samples, states, a bad payload and an unknown binary channel."""
    sent: list[tuple[str, bytes]] = []
    path = tmp_path / "r.mcap"
    with RecordingWriter(path) as writer:
        for seq in range(1, 101):
            messages = [
                (keys.leader_sample(OLD, "leader"),
                 encode(LeaderSample(sender="leader", seq=seq, t_s=seq, position=(seq, 0.0, 0.0)))),
                (keys.follower_state(OLD, "follower"),
                 encode(FollowerState(sender="follower", seq=seq, t_s=seq, position=(seq, 0.0, 0.0), holding=False,
                                      engaged=True, scale=1.0, commands_applied=seq, rejected=0))),
            ]  # fmt: skip
            if seq % 25 == 0:
                messages += [
                    (keys.leader_sample(OLD, "leader"), b"not json"),
                    (f"telescale/{OLD}/lab/raw", bytes([seq])),
                ]
            for index, (topic, payload) in enumerate(messages):
                writer.add(topic, T0_NS + seq * 2_000_000 + index, payload)
            sent += messages
    return path, sent


def _replay_into_probe(roles, open_probe, session: str, path: Path, *extra: str) -> list[tuple[str, bytes]]:
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    probe = open_probe(session=session, listen=(endpoint,))
    received: list[tuple[str, bytes]] = []
    lock = threading.Lock()

    def collect(key: str, payload: bytes) -> None:
        with lock:
            received.append((key, payload))

    probe.bus.subscribe(keys.session_all(session), collect)
    probe.bus.declare_alive("tester", "probe")
    replay = roles.start(
        "replay",
        telescale_command(
            "replay", str(path), "--wait-for", "tester/probe", *extra, *loopback_role_args(session, endpoint)
        ),
    )
    assert replay.wait(60) == 0, roles.log("replay")
    return received


def _by_topic(messages: list[tuple[str, bytes]]) -> dict[str, list[bytes]]:
    topics: dict[str, list[bytes]] = {}
    for topic, payload in messages:
        topics.setdefault(topic, []).append(payload)
    return topics


def test_every_channel_is_republished_verbatim_in_order_into_the_new_session(
    roles, open_probe, session_name: str, recording: tuple[Path, list[tuple[str, bytes]]]
) -> None:
    path, sent = recording
    received = _replay_into_probe(
        roles, open_probe, session_name, path, "--session", session_name, "--speed", "4"
    )
    expected = _by_topic([(keys.in_session(topic, session_name), payload) for topic, payload in sent])
    assert _by_topic(received) == expected  # each topic complete, unchanged, in its order
    assert f"replayed {len(sent)} messages on 3 topics into session {session_name}" in roles.log("replay")


def test_only_leader_replays_just_the_leader_samples_into_the_recorded_session_by_default(
    roles, open_probe, recording: tuple[Path, list[tuple[str, bytes]]]
) -> None:
    path, sent = recording  # a file without session metadata: the session of its keys
    received = _replay_into_probe(roles, open_probe, OLD, path, "--only", "leader")
    sample_key = keys.leader_sample(OLD, "leader")
    assert _by_topic(received) == {sample_key: [p for t, p in sent if t == sample_key]}
