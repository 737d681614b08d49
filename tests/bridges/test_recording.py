"""The MCAP file side: writing, reading back, damaged files, recover, and trials from a recording."""

from __future__ import annotations

import json
import math
import struct
from pathlib import Path

import pytest
from mcap.reader import make_reader

from bridges.recording import (
    RecorderConfig,
    RecordingError,
    RecordingWriter,
    flatten,
    read_messages,
    read_metadata,
    recorded_trials,
    recover,
)
from modeling.trials import TRIAL_COLUMNS
from teleop_core import keys
from teleop_core.bus import BusConfig
from teleop_core.cli import main
from teleop_core.messages import (
    CameraImage,
    FollowerCommand,
    FollowerState,
    GatewayStatus,
    LeaderSample,
    TaskEvent,
    decode,
    encode,
    message_type_for_key,
)
from teleop_core.session import TrialCollector

SAMPLE = "telescale/s1/leader/leader/sample"
STATUS = "telescale/s1/gateway/status"
EVENTS = "telescale/s1/task/events"
T0_NS = 1_800_000_000_000_000_000


def sample(seq: int) -> bytes:
    return encode(LeaderSample(sender="leader", seq=seq, t_s=seq / 1000, position=(float(seq), 2.0, 0.0)))


def status(seq: int, rtt_s: float) -> bytes:
    return encode(
        GatewayStatus(
            sender="gateway", seq=seq, t_s=seq / 10, rtt_s=rtt_s, rtt_last_s=rtt_s, nominal_rtt_s=0.25,
            forward_delay_s=0.125, return_delay_s=0.125, scale=0.4, policy="fixed", engaged=True,
            following=True, forwarded=seq, returned=seq, dropped_forward=0, dropped_return=0, rejected={},
        )
    )  # fmt: skip


def event(seq: int, kind: str, trial: int, **metrics: float | None) -> bytes:
    return encode(TaskEvent(sender="follower", seq=seq, t_s=seq, kind=kind, trial=trial, metrics=metrics))


def write(path: Path, messages: list[tuple[str, int, bytes]], *, flush_every: int = 0) -> Path:
    with RecordingWriter(path) as writer:
        writer.add_metadata("session", {"user": "ann"})
        for index, (topic, log_time_ns, payload) in enumerate(messages, 1):
            writer.add(topic, log_time_ns, payload)
            if flush_every and index % flush_every == 0:
                writer.flush()
    return path


def test_messages_read_back_in_log_time_order_with_their_schema_and_sequence(tmp_path: Path) -> None:
    # written out of log-time order (the order of arrival across callbacks need not be)
    messages = [
        (SAMPLE, T0_NS + 2_000, sample(2)),
        (SAMPLE, T0_NS + 1_000, sample(1)),
        (STATUS, T0_NS, status(1, 0.2)),
    ]
    path = write(tmp_path / "r.mcap", messages)
    read = list(read_messages(path))
    assert [(m.topic, m.log_time_ns, m.payload) for m in read] == sorted(messages, key=lambda m: m[1])
    assert [m.message_type for m in read] == [GatewayStatus, LeaderSample, LeaderSample]
    assert read[0].schema_name == "telescale.GatewayStatus"
    with path.open("rb") as stream:
        reader = make_reader(stream)
        channels = reader.get_summary().channels.values()
        assert {(c.topic, c.message_encoding) for c in channels} == {(SAMPLE, "json"), (STATUS, "json")}
        sequences = [(message.sequence, message.publish_time) for _, _, message in reader.iter_messages()]
        assert sequences == [(1, T0_NS), (1, T0_NS + 1_000), (2, T0_NS + 2_000)]


def test_bad_and_unknown_payloads_are_kept_on_channels_without_a_schema(tmp_path: Path) -> None:
    wrong_type = status(1, 0.2)  # valid JSON, valid message, but not a sample
    messages = [
        (SAMPLE, T0_NS, sample(1)),
        (SAMPLE, T0_NS + 1, wrong_type),
        (SAMPLE, T0_NS + 2, b"\xff\x00 not json"),
        ("telescale/s1/lab/notes", T0_NS + 3, b'{"note": "started"}'),
        ("telescale/s1/lab/notes", T0_NS + 4, b"\x01\x02"),
    ]
    path = write(tmp_path / "r.mcap", messages)
    read = list(read_messages(path))
    assert [(m.topic, m.payload) for m in read] == [(t, p) for t, _, p in messages]
    assert [m.schema_name for m in read] == ["telescale.LeaderSample", None, None, None, None]
    with path.open("rb") as stream:
        channels = make_reader(stream).get_summary().channels.values()
        found = {
            (c.topic, c.message_encoding, c.schema_id != 0, c.metadata.get("invalid_for")) for c in channels
        }
    assert found == {
        (SAMPLE, "json", True, None),
        (SAMPLE, "json", False, "telescale.LeaderSample"),
        (SAMPLE, "application/octet-stream", False, "telescale.LeaderSample"),
        ("telescale/s1/lab/notes", "json", False, None),
        ("telescale/s1/lab/notes", "application/octet-stream", False, None),
    }


def test_metadata_is_flattened_and_a_later_record_supersedes_an_earlier_one(tmp_path: Path) -> None:
    flat = flatten({"config": {"forward": {"delay_s": 0.125}, "ids": ["a"], "name": "gw", "none": None}})
    assert flat == {
        "config.forward.delay_s": "0.125",
        "config.ids": '["a"]',
        "config.name": "gw",
        "config.none": "null",
    }
    path = tmp_path / "r.mcap"
    with RecordingWriter(path) as writer:
        writer.add_metadata("config/gateway/gateway", {"scale": "0.4"})
        writer.add(SAMPLE, T0_NS, sample(1))
        writer.add_metadata("config/gateway/gateway", {"scale": "1.0"})
    assert read_metadata(path) == {"config/gateway/gateway": {"scale": "1.0"}}


def test_a_truncated_file_says_what_recover_rescues_and_recover_rescues_exactly_the_closed_chunks(
    tmp_path: Path,
) -> None:
    messages = [(SAMPLE, T0_NS + i * 1_000_000, sample(i)) for i in range(1, 1001)]
    messages.append(("telescale/s1/lab/raw", T0_NS + 2_000_000_000, b"\x00\x01"))
    data = write(tmp_path / "whole.mcap", messages, flush_every=100).read_bytes()
    # cut where the recorder might be killed: mid-chunk, right after a chunk, inside the summary
    closed = []  # (cut, messages in the chunks wholly before the cut)
    for fraction in (0.05, 0.33, 0.5, 0.77, 0.97):
        cut = int(len(data) * fraction)
        truncated = tmp_path / f"cut{cut}.mcap"
        truncated.write_bytes(data[:cut])
        with pytest.raises(RecordingError, match="no MCAP footer: the file is truncated") as error:
            list(read_messages(truncated))
        fixed = tmp_path / f"fixed{cut}.mcap"
        report = recover(truncated, fixed)
        assert not report.complete and report.damage and "ends in the middle of a record" in report.damage
        rescued = list(read_messages(fixed))  # opens with the normal (indexed) reader
        assert [m.payload for m in rescued] == [p for _, _, p in messages[: len(rescued)]]
        assert report.messages == len(rescued)
        if rescued:
            assert f"can rescue {len(rescued)} messages" in str(error.value)
            assert read_metadata(fixed) == {"session": {"user": "ann"}}
        else:
            assert "nothing to recover" in str(error.value)
        closed.append((cut, len(rescued)))
    counts = [n for _, n in closed]
    assert counts == sorted(counts) and counts[0] < 100 and counts[-1] == len(messages)
    assert all(n % 100 == 0 or n == len(messages) for n in counts), closed  # whole chunks only


def test_recover_carries_over_unknown_channels_and_a_complete_file_unchanged(tmp_path: Path) -> None:
    messages = [(SAMPLE, T0_NS, sample(1)), ("telescale/s1/lab/raw", T0_NS + 5, b"\x00\x01")]
    report = recover(write(tmp_path / "a.mcap", messages), tmp_path / "b.mcap")
    assert report.complete and report.damage is None and report.messages == 2
    assert [
        (m.topic, m.log_time_ns, m.payload, m.schema_name) for m in read_messages(tmp_path / "b.mcap")
    ] == [
        (SAMPLE, T0_NS, sample(1), "telescale.LeaderSample"),
        ("telescale/s1/lab/raw", T0_NS + 5, b"\x00\x01", None),
    ]
    with pytest.raises(RecordingError, match="another file"):
        recover(tmp_path / "a.mcap", tmp_path / "a.mcap")


@pytest.mark.parametrize("data_length", [1 << 40, (1 << 63) + 5])  # MemoryError; past ssize_t: OverflowError
def test_a_corrupt_chunk_length_is_damage_not_a_traceback(tmp_path: Path, data_length: int) -> None:
    whole = write(
        tmp_path / "whole.mcap", [(SAMPLE, T0_NS + i, sample(i)) for i in range(1, 301)], flush_every=100
    )
    with whole.open("rb") as stream:
        second = make_reader(stream).get_summary().chunk_indexes[1].chunk_start_offset
    # a chunk record: opcode, record length, start and end time, uncompressed size, CRC, compression
    # ("zstd", length-prefixed), then the length of its data, which the reader allocates before reading
    at = second + 1 + 8 + 8 + 8 + 8 + 4 + 4 + len("zstd")
    data = bytearray(whole.read_bytes())
    assert struct.unpack_from("<Q", data, at)[0] < len(data)  # it is the data length we overwrite
    struct.pack_into("<Q", data, at, data_length)
    broken = tmp_path / "broken.mcap"
    broken.write_bytes(data)
    with pytest.raises(RecordingError, match=r"a damaged chunk .*can rescue 100 messages"):
        list(read_messages(broken))
    report = recover(broken, tmp_path / "fixed.mcap")
    assert not report.complete and report.messages == 100 and report.damage
    assert [m.payload for m in read_messages(tmp_path / "fixed.mcap")] == [sample(i) for i in range(1, 101)]


@pytest.mark.parametrize(
    ("content", "message"),
    [
        (b"", "the file is empty, not an MCAP recording; nothing to recover"),
        (b"user,trial\nann,0\n", "not an MCAP file (it starts with b'user,tri'"),
        (b"\x89MCA", "the file ends inside the MCAP magic"),
    ],
)
def test_files_that_are_not_recordings_are_one_clear_error(
    tmp_path: Path, content: bytes, message: str
) -> None:
    path = tmp_path / "bad.mcap"
    path.write_bytes(content)
    for read in (lambda: list(read_messages(path)), lambda: read_metadata(path)):
        with pytest.raises(RecordingError, match=r"bad\.mcap: ") as error:
            read()
        assert message in str(error.value)
    with pytest.raises(RecordingError, match="cannot open: No such file"):
        list(read_messages(tmp_path / "missing.mcap"))


def test_trials_from_a_recording_are_the_live_collectors_rows(tmp_path: Path) -> None:
    metrics = dict.fromkeys(TRIAL_COLUMNS[4:], 2.5) | {"scale": 0.4, "clutches": 1.0, "throughput": None}
    timeline = [
        (EVENTS, event(1, "trial_start", 0)),
        (STATUS, status(1, 0.24)),
        (STATUS, status(2, 0.26)),
        (EVENTS, event(2, "trial_end", 0, **metrics)),
        (EVENTS, event(3, "trial_start", 1)),
        (STATUS, status(3, 0.30)),
        (EVENTS, event(4, "trial_end", 1, **metrics)),
        (SAMPLE, sample(1)),
    ]
    path = write(tmp_path / "r.mcap", [(topic, T0_NS + i, p) for i, (topic, p) in enumerate(timeline)])
    live = TrialCollector("ann")
    for topic, payload in timeline:
        if topic == EVENTS:
            live.on_event(decode(payload, TaskEvent))
        elif topic == STATUS:
            live.on_status(decode(payload, GatewayStatus))
    rows = recorded_trials(path, source="events")
    assert len(rows) == 2 and rows[0]["user"] == "ann" and rows[1]["rtt_measured_s"] == 0.30
    assert math.isnan(rows[0]["throughput"])
    assert json.dumps(rows, default=str) == json.dumps(live.rows, default=str)  # NaN == NaN here
    assert recorded_trials(path, user="bob", source="events")[0]["user"] == "bob"


def test_a_recording_without_a_participant_needs_user(tmp_path: Path) -> None:
    path = tmp_path / "r.mcap"
    with RecordingWriter(path) as writer:
        writer.add(EVENTS, T0_NS, event(1, "trial_end", 0, scale=1.0))
    with pytest.raises(RecordingError, match=r"names no participant.*pass --user NAME"):
        recorded_trials(path)


@pytest.mark.parametrize(
    ("field", "value", "message"),
    [
        ("flush_s", 0.0, "flush_s must be in"),
        ("flush_s", 2.0, "flush_s must be in"),
        ("wake_s", 0.9, "wake_s must be in"),
    ],
)
def test_recorder_config_names_the_bad_field(field: str, value: float, message: str, tmp_path: Path) -> None:
    with pytest.raises(ValueError, match=message):
        RecorderConfig(out=tmp_path / "r.mcap", bus=BusConfig(session="s1"), **{field: value})


def _one_line_error(argv: list[str], capsys: pytest.CaptureFixture[str]) -> str:
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    return err[0]


def test_trials_replay_and_recover_on_a_damaged_file_are_one_line_and_exit_2(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    messages = [(EVENTS, T0_NS + i, event(i, "click", 0)) for i in range(1, 301)]
    whole = write(tmp_path / "whole.mcap", messages, flush_every=100)
    with whole.open("rb") as stream:  # cut inside the third of three chunks
        cut = make_reader(stream).get_summary().chunk_indexes[2].chunk_start_offset + 20
    truncated = tmp_path / "cut.mcap"
    truncated.write_bytes(whole.read_bytes()[:cut])
    for argv in (["trials", str(truncated)], ["replay", str(truncated)]):
        line = _one_line_error(argv, capsys)
        assert "no MCAP footer: the file is truncated" in line and "can rescue 200 messages" in line, line
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    assert "the file is empty" in _one_line_error(["recover", str(empty), str(tmp_path / "x.mcap")], capsys)
    assert "speed must be in (0, 1000]" in _one_line_error(
        ["replay", str(tmp_path / "whole.mcap"), "--speed", "0"], capsys
    )
    assert "no finished trial" in _one_line_error(
        ["trials", str(tmp_path / "whole.mcap"), "--user", "u", "--from", "events"], capsys
    )
    assert "--meta takes KEY=VALUE" in _one_line_error(
        ["record", "--out", str(tmp_path / "r.mcap"), "--meta", "x"], capsys
    )


def test_trials_out_to_an_unwritable_path_is_one_line_and_exit_2(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    metrics = dict.fromkeys(TRIAL_COLUMNS[4:], 2.5) | {"scale": 0.4, "clutches": 1.0}
    timeline = [(EVENTS, event(1, "trial_start", 0)), (EVENTS, event(2, "trial_end", 0, **metrics))]
    path = write(tmp_path / "r.mcap", [(topic, T0_NS + i, p) for i, (topic, p) in enumerate(timeline)])
    (tmp_path / "afile").write_text("")  # a file where --out wants a folder
    argv = ["trials", str(path), "--from", "events", "--out", str(tmp_path / "afile" / "x.csv")]
    line = _one_line_error(argv, capsys)
    assert line.endswith(f"--out {tmp_path / 'afile' / 'x.csv'}: cannot write the table: File exists"), line


def test_recover_cli_reports_per_topic_counts(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = write(tmp_path / "r.mcap", [(SAMPLE, T0_NS + i, sample(i)) for i in range(1, 4)])
    assert main(["recover", str(path), str(tmp_path / "fixed.mcap")]) == 0
    assert capsys.readouterr().out.split() == ["3", SAMPLE]


def test_the_recorder_maps_each_key_to_its_type_and_unknown_keys_to_none() -> None:
    assert message_type_for_key(keys.leader_sample("s", "l1")) is LeaderSample
    assert message_type_for_key(keys.leader_feedback("s", "l1")) is FollowerState
    assert message_type_for_key(keys.follower_command("s", "f1")) is FollowerCommand
    assert message_type_for_key(keys.follower_state("s", "f1")) is FollowerState
    assert message_type_for_key(keys.follower_camera("s", "f1")) is CameraImage
    assert message_type_for_key(keys.gateway_status("s")) is GatewayStatus
    assert message_type_for_key(keys.task_events("s")) is TaskEvent
    for unknown in (
        "telescale/s/lab/raw",
        "telescale/s/leader/l1/other",
        "other/s/gateway/status",
        "telescale",
    ):
        assert message_type_for_key(unknown) is None
