"""``telescale record`` as a process on a real Zenoh session: a clean stop, and a SIGKILL and recover."""

from __future__ import annotations

import logging
import signal
import subprocess
import threading
import time
from collections.abc import Callable
from pathlib import Path

import pytest
from mcap.reader import make_reader

from bridges.recording import (
    RecorderConfig,
    RecordingError,
    _ConfigWatcher,
    read_messages,
    read_metadata,
    run_recorder,
)
from teleop_core import keys
from teleop_core.clock import Deadlines
from teleop_core.demo import free_tcp_port, loopback_role_args, telescale_command
from teleop_core.messages import LeaderSample, decode

pytestmark = pytest.mark.timeout(120)


def start_recorder(roles, open_probe: Callable, session: str, out: Path, *extra: str):
    """A recorder process connected to the test's probe, recording once this returns."""
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    probe = open_probe(session=session, listen=(endpoint,))
    roles.start(
        "recorder",
        telescale_command("record", "--out", str(out), *extra, *loopback_role_args(session, endpoint)),
    )
    missing = probe.bus.wait_alive({"recorder/recorder"}, timeout_s=60.0)
    roles.assert_alive()
    assert not missing, "the recorder did not declare its token"
    return probe


def publish_samples(
    probe, session: str, count: int, rate_hz: float, *, then: Callable[[], None] | None = None
):
    """``count`` leader samples at ``rate_hz`` (seq 1..count), calling ``then`` right after the last."""
    publisher = probe.bus.publisher(keys.leader_sample(session, "leader"), "control")
    deadlines = Deadlines(rate_hz, time.monotonic())
    for seq in range(1, count + 1):
        publisher.put(LeaderSample(sender="leader", seq=seq, t_s=time.monotonic(), position=(seq, 0.0, 0.0)))
        if seq == count and then is not None:
            then()
        deadlines.sleep_until_next()


def sample_seqs(path: Path) -> list[int]:
    return [
        decode(m.payload, LeaderSample).seq for m in read_messages(path) if m.message_type is LeaderSample
    ]


def test_sigterm_finishes_a_complete_file_with_every_message_and_the_configurations(
    roles, open_probe, session_name: str, tmp_path: Path
) -> None:
    out = tmp_path / "session.mcap"
    probe = start_recorder(roles, open_probe, session_name, out, "--meta", "user=ann", "--meta", "trials=3")
    # a process appearing on the bus: the recorder asks for its configuration
    probe.bus.serve_config("tester", "probe", {"config": {"delay_s": 0.25, "policy": {"name": "fixed"}}})
    probe.bus.declare_alive("tester", "probe")
    before_ns = time.time_ns()
    publish_samples(probe, session_name, 1500, 1000.0)
    after_ns = time.time_ns()
    unknown = f"telescale/{session_name}/lab/raw"
    probe.publish_raw(unknown, [b"\x00\x01", b"\x02"])
    probe.publish_raw(keys.task_events(session_name), [b'{"not": "an event"}'])
    deadline_s = time.monotonic() + 30.0  # the recorder asks after the token appears: wait for it
    while "configuration of tester/probe" not in roles.log("recorder") and time.monotonic() < deadline_s:
        time.sleep(0.2)
    time.sleep(1.0)  # let the last messages arrive before the stop
    roles.processes["recorder"].send_signal(signal.SIGTERM)
    assert roles.processes["recorder"].wait(30) == 0, roles.log("recorder")

    assert sample_seqs(out) == list(range(1, 1501))  # nothing lost, nothing reordered
    messages = list(read_messages(out))
    # log times are receive times on the wall clock (epoch ns), as MCAP expects
    samples = [m for m in messages if m.message_type is LeaderSample]
    assert before_ns <= samples[0].log_time_ns and samples[-1].log_time_ns <= after_ns + 1_000_000_000
    assert [m.payload for m in messages if m.topic == unknown] == [b"\x00\x01", b"\x02"]
    assert [m.schema_name for m in messages if m.topic == keys.task_events(session_name)] == [None]
    meta = read_metadata(out)
    assert meta["session"]["session"] == session_name
    assert (meta["session"]["user"], meta["session"]["trials"]) == ("ann", "3")
    assert meta["config/tester/probe"] == {"config.delay_s": "0.25", "config.policy.name": "fixed"}
    assert meta["config/recorder/recorder"]["role"] == "recorder"
    assert f"1500  {keys.leader_sample(session_name, 'leader')}" in roles.log("recorder")


def test_after_a_sigkill_recover_rescues_all_but_at_most_the_last_second(
    roles, open_probe, session_name: str, tmp_path: Path
) -> None:
    rate_hz, count = 500.0, 2000  # 4 s; the recorder is killed right after the last sample
    out, fixed = tmp_path / "killed.mcap", tmp_path / "fixed.mcap"
    probe = start_recorder(roles, open_probe, session_name, out)
    publish_samples(probe, session_name, count, rate_hz, then=lambda: roles.kill("recorder"))

    with pytest.raises(RecordingError, match=r"truncated.*telescale recover") as error:
        list(read_messages(out))
    result = subprocess.run(
        telescale_command("recover", str(out), str(fixed)), capture_output=True, text=True, timeout=60
    )
    assert result.returncode == 0, result.stderr
    with fixed.open("rb") as stream:  # the normal, indexed reader opens it
        assert make_reader(stream).get_summary() is not None
    rescued = sample_seqs(fixed)
    assert rescued == list(range(1, len(rescued) + 1))  # a prefix: whole chunks, in order
    assert f"can rescue {len(rescued)} messages" in str(error.value)
    lost = count - len(rescued)
    assert 0 <= lost <= rate_hz * 1.0, f"lost {lost} samples ({lost / rate_hz:.2f} s) to the SIGKILL"


def test_the_config_watcher_is_joined_before_the_session_closes(
    open_probe, session_name: str, tmp_path: Path
) -> None:
    probe = open_probe(session=session_name)
    probe.bus.serve_config("tester", "probe", {"delay_s": 0.25})
    stop = threading.Event()
    stop.set()  # stop at once: the watcher's first query may still be running when the recorder ends
    run_recorder(RecorderConfig(out=tmp_path / "r.mcap", bus=probe.bus.config), probe.bus, stop)
    # a watcher left running would query the session the caller closes next
    assert "recorder-configs" not in {thread.name for thread in threading.enumerate()}
    assert read_metadata(tmp_path / "r.mcap")["session"]["session"] == session_name


def test_a_failing_config_query_is_logged_once_and_not_raised(
    open_probe, session_name: str, caplog: pytest.LogCaptureFixture
) -> None:
    probe = open_probe(session=session_name)
    watcher = _ConfigWatcher(probe.bus)
    probe.bus.session.close()  # every query on it now fails with a Zenoh error
    with caplog.at_level(logging.WARNING, logger="bridges.recording"):
        watcher.query()
        watcher.query()
    failures = [r.getMessage() for r in caplog.records if "cannot query the configurations" in r.getMessage()]
    assert len(failures) == 1, caplog.records
    assert watcher.take() == {}
