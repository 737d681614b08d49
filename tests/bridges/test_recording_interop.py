"""Recordings read back with readers we did not write: the ``mcap`` Python reader with ``jsonschema``,
and the TypeScript ``@mcap/core`` (installed by scripts/setup.sh into tests/interop/node_modules).

The node test fails, not skips, when node or the packages are missing: CI runs it.
"""

from __future__ import annotations

import json
import shutil
import subprocess
from collections import Counter
from pathlib import Path

import jsonschema
import pytest
from mcap.reader import make_reader

from bridges.recording import RecordingError, RecordingWriter, read_messages, salvage
from teleop_core import keys
from teleop_core.messages import (
    CameraImage,
    FollowerCommand,
    FollowerState,
    GatewayStatus,
    LeaderSample,
    Message,
    TaskEvent,
    TaskView,
    encode,
)

INTEROP = Path(__file__).resolve().parents[1] / "interop"
SESSION = "interop"
T0_NS = 1_800_000_000_000_000_000


def one_of_each(seq: int) -> list[tuple[str, Message]]:
    """A message of every type, on the key it travels on."""
    view = TaskView(
        trial=0, target_index=1, target=(10.0, 20.0, 0.0), next_target=None, target_radius=20.0, clicks=3
    )
    return [
        (keys.leader_sample(SESSION, "leader"),
         LeaderSample(sender="leader", seq=seq, t_s=1.0, position=(1.0, 2.0, 0.0), orientation=(1.0, 0.0, 0.0, 0.0))),
        (keys.follower_command(SESSION, "follower"),
         FollowerCommand(sender="gateway", seq=seq, t_s=1.1, position=(0.4, 0.8, 0.0), engaged=True, scale=0.4,
                         leader="leader", leader_seq=seq, leader_t_s=1.0, gateway_t_s=1.05)),
        (keys.follower_state(SESSION, "follower"),
         FollowerState(sender="follower", seq=seq, t_s=2.0, position=(0.4, 0.8, 0.0), holding=False, engaged=True,
                       scale=0.4, commands_applied=seq, rejected=0, task=view, contact_force_n=(0.0, 0.0, 1.5))),
        (keys.leader_feedback(SESSION, "leader"),
         FollowerState(sender="follower", seq=seq, t_s=2.0, position=(0.4, 0.8, 0.0), holding=True, engaged=False,
                       scale=0.4, commands_applied=seq, rejected=1, joint_positions=(0.1, -0.2, 0.05))),
        (keys.follower_camera(SESSION, "follower"),
         CameraImage(sender="follower", seq=seq, t_s=2.0, camera="endoscope", format="png", width=2, height=1,
                     data=b"\x89PNG\r\n\x1a\n")),
        (keys.gateway_status(SESSION),
         GatewayStatus(sender="gateway", seq=seq, t_s=3.0, rtt_s=None, rtt_last_s=0.25, nominal_rtt_s=0.25,
                       forward_delay_s=0.125, return_delay_s=None, scale=0.4, policy="fixed", engaged=True,
                       following=True, forwarded=seq, returned=seq, dropped_forward=0, dropped_return=0,
                       rejected={"schema": 1})),
        (keys.task_events(SESSION),
         TaskEvent(sender="follower", seq=seq, t_s=4.0, kind="trial_end", trial=0,
                   metrics={"throughput": 2.0, "osd": None})),
    ]  # fmt: skip


@pytest.fixture
def recording(tmp_path: Path) -> Path:
    """Three chunks of every message type, plus a bad payload on a known key and an unknown key."""
    path = tmp_path / "every-type.mcap"
    with RecordingWriter(path) as writer:
        writer.add_metadata("session", {"session": SESSION, "user": "ann"})
        for seq in range(1, 31):
            for index, (topic, message) in enumerate(one_of_each(seq)):
                writer.add(topic, T0_NS + seq * 1_000_000 + index, encode(message))
            writer.add(
                keys.leader_sample(SESSION, "leader"), T0_NS + seq * 1_000_000 + 8, b'{"type": "nope"}'
            )
            writer.add(f"telescale/{SESSION}/lab/raw", T0_NS + seq * 1_000_000 + 9, bytes([0, seq]))
            if seq % 10 == 0:
                writer.flush()
    return path


def test_the_mcap_python_reader_decodes_every_channel_and_each_message_validates_against_its_schema(
    recording: Path,
) -> None:
    counts: Counter[tuple[str, str | None]] = Counter()
    with recording.open("rb") as stream:
        reader = make_reader(stream, validate_crcs=True)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics.message_count == 30 * 9
        validators = {
            schema.id: jsonschema.Draft202012Validator(json.loads(schema.data))
            for schema in summary.schemas.values()
        }
        for validator in validators.values():
            validator.check_schema(validator.schema)
        for schema, channel, message in reader.iter_messages():
            if channel.message_encoding == "json":
                decoded = json.loads(message.data)
                if schema is not None:
                    assert schema.encoding == "jsonschema"
                    validators[schema.id].validate(decoded)  # raises with the failing field
            else:
                assert channel.message_encoding == "application/octet-stream" and schema is None
            counts[(channel.topic, schema.name if schema else None)] += 1
    expected = {(topic, f"telescale.{type(message).__name__}"): 30 for topic, message in one_of_each(1)}
    expected[(keys.leader_sample(SESSION, "leader"), None)] = 30
    expected[(f"telescale/{SESSION}/lab/raw", None)] = 30
    assert counts == expected


def run_node_reader(path: Path) -> dict:
    node = shutil.which("node")
    if node is None:
        pytest.fail("node is not installed: install nodejs and npm, then run scripts/setup.sh")
    if not (INTEROP / "node_modules" / "@mcap" / "core").is_dir():
        pytest.fail(
            f"@mcap/core is not installed in {INTEROP}: run scripts/setup.sh (npm install --prefix tests/interop)"
        )
    result = subprocess.run(
        [node, str(INTEROP / "read_mcap.mjs"), str(path)], capture_output=True, text=True, timeout=120
    )
    assert result.returncode == 0, result.stderr
    return json.loads(result.stdout)


def test_the_typescript_reader_reads_the_same_messages_and_metadata(recording: Path) -> None:
    found = run_node_reader(recording)
    assert found["reader"] == "indexed" and found["complete"] and found["error"] is None
    assert found["counts"] == dict(Counter(m.topic for m in read_messages(recording)))
    assert found["json_ok"] == 30 * 8 and found["json_failed"] == 0  # all but the raw channel are JSON
    assert found["metadata"] == {"session": {"session": SESSION, "user": "ann"}}


def test_the_typescript_stream_reader_salvages_what_recover_would_from_a_truncated_file(
    recording: Path, tmp_path: Path
) -> None:
    with recording.open("rb") as stream:  # cut inside the last of the three chunks
        cut = make_reader(stream).get_summary().chunk_indexes[2].chunk_start_offset + 100
    truncated = tmp_path / "truncated.mcap"
    truncated.write_bytes(recording.read_bytes()[:cut])
    with pytest.raises(RecordingError, match="can rescue 180 messages"):
        list(read_messages(truncated))
    with truncated.open("rb") as stream:
        ours = salvage(stream)
    found = run_node_reader(truncated)
    assert found["reader"] == "stream" and not found["complete"]
    assert found["messages"] == ours.messages == 20 * 9
    assert found["counts"] == dict(ours.counts)
