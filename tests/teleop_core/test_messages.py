"""Message types: round trips, every rejection kind, and the JSON Schemas."""

from __future__ import annotations

import json
import math

import msgspec
import pytest

from teleop_core.messages import (
    ALL_MESSAGES,
    CameraImage,
    FollowerCommand,
    FollowerState,
    GatewayStatus,
    LeaderSample,
    Message,
    MessageError,
    TaskEvent,
    TaskView,
    decode,
    encode,
    json_schema,
)

HEADER = {"sender": "node-1_a", "seq": 7, "t_s": 12.5}
EXAMPLES: dict[type[Message], Message] = {
    LeaderSample: LeaderSample(
        **HEADER,
        position=(1.5, -2.0, 3.25),
        orientation=(0.0, 0.0, 0.0, 1.0),
        grip=0.3,
        clutch=True,
        clicks=4,
    ),
    FollowerCommand: FollowerCommand(
        **HEADER,
        position=(1280.0, 540.0, 0.0),
        grip=-1.0,
        clicks=2,
        engaged=False,
        scale=0.4,
        leader="leader",
        leader_seq=99,
        leader_t_s=1e6,
        gateway_t_s=0.0,
    ),
    FollowerState: FollowerState(
        **HEADER,
        position=(1.0, 2.0, 3.0),
        orientation=(1.0, 0.0, 0.0, 0.0),
        holding=False,
        engaged=True,
        scale=10.0,
        commands_applied=5,
        rejected=1,
        command_seq=5,
        leader_seq=4,
        leader_t_s=3.0,
        gateway_t_s=2.0,
        applied_t_s=1.0,
        task=TaskView(
            trial=1,
            target_index=3,
            target=(10.0, 20.0, 0.0),
            next_target=(30.0, 40.0, 0.0),
            target_radius=20.0,
            clicks=13,
            n_targets=10,
        ),
        joint_positions=(0.1, -0.2, 0.12, 0.0, 0.3, -0.3),
        contact_force_n=(0.0, 0.0, 1.5),
        flags=("clamped", "speed_limited"),
    ),
    GatewayStatus: GatewayStatus(
        **HEADER,
        rtt_s=0.25,
        rtt_last_s=0.3,
        nominal_rtt_s=0.2,
        forward_delay_s=0.1,
        return_delay_s=None,
        scale=1.0,
        policy="schedule",
        engaged=True,
        following=False,
        forwarded=10,
        returned=9,
        dropped_forward=1,
        dropped_return=0,
        rejected={"leader_sample:schema": 3},
    ),
    TaskEvent: TaskEvent(
        **HEADER,
        kind="trial_end",
        trial=2,
        targets=((1.0, 2.0, 0.0), (3.0, 4.0, 0.0)),
        position=(5.0, 6.0, 0.0),
        metrics={"throughput": 3.5, "clutches": 2.0},
    ),
    CameraImage: CameraImage(
        **HEADER, camera="endoscope", format="jpeg", width=4, height=3, data=b"\xff\xd8\x00\xffjpeg"
    ),
}


def test_every_message_type_has_an_example() -> None:
    assert set(EXAMPLES) == set(ALL_MESSAGES)


@pytest.mark.parametrize("message_type", ALL_MESSAGES, ids=lambda t: t.__name__)
def test_round_trip(message_type: type[Message]) -> None:
    message = EXAMPLES[message_type]
    payload = encode(message)
    assert isinstance(payload, bytes)
    assert decode(payload, message_type) == message


@pytest.mark.parametrize(
    ("message_type", "tag"),
    [
        (LeaderSample, "leader_sample"),
        (FollowerCommand, "follower_command"),
        (FollowerState, "follower_state"),
        (GatewayStatus, "gateway_status"),
        (TaskEvent, "task_event"),
    ],
)
def test_wire_format_is_plain_json_with_a_type_tag(message_type: type[Message], tag: str) -> None:
    document = json.loads(encode(EXAMPLES[message_type]))
    assert document["type"] == tag
    assert document["sender"] == "node-1_a" and document["seq"] == 7 and document["t_s"] == 12.5


def test_minimal_leader_sample_defaults() -> None:
    sample = decode(b'{"type":"leader_sample","sender":"a","seq":0,"t_s":0,"position":[0,0,0]}', LeaderSample)
    assert sample.orientation is None and sample.grip == 0.0
    assert sample.clutch is False and sample.clicks == 0
    assert sample.position == (0.0, 0.0, 0.0)


def test_a_task_view_without_n_targets_still_decodes() -> None:
    """Recordings made before the follower sent the number of targets per trial."""
    document = json.loads(encode(EXAMPLES[FollowerState]))
    del document["task"]["n_targets"]
    state = decode(json.dumps(document).encode(), FollowerState)
    assert state.task is not None and state.task.n_targets is None and state.task.clicks == 13


def test_messages_are_frozen() -> None:
    with pytest.raises(AttributeError):
        EXAMPLES[LeaderSample].seq = 8  # type: ignore[misc]


# ---- rejections ----------------------------------------------------------------------------------

SAMPLE = encode(EXAMPLES[LeaderSample]).decode()


def _variant(**changes: object) -> bytes:
    document = json.loads(SAMPLE)
    for key, value in changes.items():
        if value is _MISSING:
            del document[key]
        else:
            document[key] = value
    return json.dumps(document).encode()


_MISSING = object()


def _kind(payload: bytes, message_type: type[Message] = LeaderSample) -> str:
    with pytest.raises(MessageError) as info:
        decode(payload, message_type)
    assert isinstance(info.value, ValueError)
    assert str(info.value).startswith(f"{info.value.kind}: ")
    return info.value.kind


@pytest.mark.parametrize("payload", [b"", b"{", b"not json", b'{"type":"leader_sample",}', b"\xff\xfe"])
def test_malformed_json(payload: bytes) -> None:
    assert _kind(payload) == "malformed"


@pytest.mark.parametrize("token", ["NaN", "Infinity", "-Infinity"])
def test_non_json_number_tokens_are_malformed(token: str) -> None:
    assert _kind(SAMPLE.replace('"grip":0.3', f'"grip":{token}').encode()) == "malformed"


def test_wrong_type_tag() -> None:
    assert _kind(encode(EXAMPLES[FollowerState]), LeaderSample) == "schema"
    assert _kind(_variant(type="bogus")) == "schema"
    assert _kind(_variant(type=7)) == "schema"


@pytest.mark.parametrize("field", ["sender", "seq", "t_s", "position"])
def test_missing_required_field(field: str) -> None:
    with pytest.raises(MessageError, match=f"missing required field `{field}`") as info:
        decode(_variant(**{field: _MISSING}), LeaderSample)
    assert info.value.kind == "schema"


@pytest.mark.parametrize(
    "changes",
    [
        {"position": [1.0, 2.0]},
        {"position": [1.0, 2.0, 3.0, 4.0]},
        {"position": "here"},
        {"clutch": "yes"},
        {"seq": 1.5},
        {"sender": 3},
        [],
    ],
    ids=str,
)
def test_wrong_shapes_and_types(changes: dict | list) -> None:
    payload = b"[]" if isinstance(changes, list) else _variant(**changes)
    assert _kind(payload) == "schema"


@pytest.mark.parametrize("sender", ["Leader", "", "a/b", "a b", "x" * 65, "é"])
def test_bad_id_pattern(sender: str) -> None:
    assert _kind(_variant(sender=sender)) == "schema"


def test_id_pattern_accepts_its_whole_alphabet() -> None:
    sender = "abc-xyz_0129"
    assert decode(_variant(sender=sender), LeaderSample).sender == sender
    assert decode(_variant(sender="x" * 64), LeaderSample).sender == "x" * 64


@pytest.mark.parametrize(
    ("changes", "message_type"),
    [
        ({"seq": -1}, LeaderSample),
        ({"t_s": -0.001}, LeaderSample),
        ({"t_s": 1.1e10}, LeaderSample),
        ({"position": [1.0, 2e6, 0.0]}, LeaderSample),
        ({"grip": 10.5}, LeaderSample),
        ({"clicks": -3}, LeaderSample),
        ({"scale": 0.0}, FollowerCommand),
        ({"scale": 10.01}, FollowerCommand),
        ({"rtt_s": 4000.0}, GatewayStatus),
        ({"rejected": {"x:y": -1}}, GatewayStatus),
    ],
    ids=str,
)
def test_out_of_range(changes: dict, message_type: type[Message]) -> None:
    document = json.loads(encode(EXAMPLES[message_type]))
    document.update(changes)
    assert _kind(json.dumps(document).encode(), message_type) == "range"


@pytest.mark.parametrize(
    ("field", "value"), [("t_s", "1e999"), ("t_s", "-1e999"), ("grip", "1e999"), ("position", "[0,1e999,0]")]
)
def test_1e999_is_an_infinity_so_non_finite(field: str, value: str) -> None:
    document = json.loads(SAMPLE)
    document[field] = "PLACEHOLDER"
    payload = json.dumps(document).replace('"PLACEHOLDER"', value).encode()
    assert _kind(payload) == "non_finite"


def test_1e999_is_non_finite_even_where_the_schema_has_no_bound() -> None:
    payload = encode(EXAMPLES[TaskEvent]).replace(b"3.5", b"1e999")
    assert _kind(payload, TaskEvent) == "non_finite"


@pytest.mark.parametrize("field", ["t_s", "grip"])
def test_null_for_a_float_is_non_finite(field: str) -> None:
    assert _kind(_variant(**{field: None})) == "non_finite"


def test_null_inside_a_vector_is_non_finite() -> None:
    assert _kind(_variant(position=[0.0, None, 0.0])) == "non_finite"


@pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf])
def test_non_finite_values_encode_to_null_and_are_rejected(value: float) -> None:
    sample = LeaderSample(sender="a", seq=0, t_s=0.0, position=(value, 0.0, 0.0))
    payload = encode(sample)
    assert b"[null,0.0,0.0]" in payload
    assert _kind(payload) == "non_finite"


def test_a_null_optional_float_is_none_not_an_error() -> None:
    document = json.loads(encode(EXAMPLES[FollowerState]))
    document["gateway_t_s"] = None
    assert decode(json.dumps(document).encode(), FollowerState).gateway_t_s is None


def test_undefined_metrics_travel_as_null() -> None:
    event = TaskEvent(
        sender="f", seq=1, t_s=1.0, kind="trial_end", trial=0, metrics={"a": math.inf, "b": 1.0}
    )
    assert decode(encode(event), TaskEvent).metrics == {"a": None, "b": 1.0}


def test_bad_task_event_kind() -> None:
    document = json.loads(encode(EXAMPLES[TaskEvent]))
    document["kind"] = "trial_restart"
    assert _kind(json.dumps(document).encode(), TaskEvent) == "schema"


@pytest.mark.parametrize("quaternion", [[0.5, 0.0, 0.0, 0.0], [1.0, 1.0, 0.0, 0.0], [0.0, 0.0, 0.0, 0.0]])
def test_non_unit_quaternion_is_rejected(quaternion: list[float]) -> None:
    with pytest.raises(MessageError, match="unit quaternion") as info:
        decode(_variant(orientation=quaternion), LeaderSample)
    assert info.value.kind in ("schema", "range")
    with pytest.raises(ValueError, match="unit quaternion"):
        LeaderSample(sender="a", seq=0, t_s=0.0, position=(0.0, 0.0, 0.0), orientation=tuple(quaternion))


def test_quaternion_norm_tolerance() -> None:
    nearly = math.sqrt((1 + 0.9e-3) / 2)  # |q|² − 1 = 0.9e-3, inside the 1e-3 tolerance
    orientation = decode(_variant(orientation=[nearly, 0.0, nearly, 0.0]), LeaderSample).orientation
    assert orientation == (nearly, 0.0, nearly, 0.0)
    beyond = math.sqrt((1 + 1.1e-3) / 2)
    assert _kind(_variant(orientation=[0.0, beyond, 0.0, beyond])) in ("schema", "range")
    component = [1.0001, 0.0, 0.0, 0.0]  # each component is bounded to [-1, 1] as well
    assert _kind(_variant(orientation=component)) == "range"


def test_message_error_kinds_are_the_documented_ones() -> None:
    error = MessageError("range", "too far")
    assert error.kind == "range" and str(error) == "range: too far"


# ---- schema --------------------------------------------------------------------------------------


@pytest.mark.parametrize("message_type", ALL_MESSAGES, ids=lambda t: t.__name__)
def test_json_schema(message_type: type[Message]) -> None:
    schema = json_schema(message_type)
    json.dumps(schema)  # serialisable, as the recorder stores it
    definition = schema["$defs"][message_type.__name__]
    assert schema["$ref"] == f"#/$defs/{message_type.__name__}"
    assert definition["type"] == "object"
    properties = definition["properties"]
    assert set(properties) == {"type", *message_type.__struct_fields__}
    assert properties["type"] == {"enum": [json.loads(encode(EXAMPLES[message_type]))["type"]]}
    assert {"type", "sender", "seq", "t_s"} <= set(definition["required"])
    assert properties["sender"]["pattern"] == r"^[a-z0-9_-]{1,64}(?!\n)$"
    assert properties["seq"]["minimum"] == 0
    assert definition.get("description")


def test_schema_carries_the_bounds() -> None:
    definition = json_schema(FollowerCommand)["$defs"]["FollowerCommand"]
    scale = definition["properties"]["scale"]
    assert scale["exclusiveMinimum"] == 0.0 and scale["maximum"] == 10.0
    coord = definition["properties"]["position"]["prefixItems"][0]
    assert (coord["minimum"], coord["maximum"]) == (-1e6, 1e6)
    assert {"engaged", "scale", "leader", "leader_seq", "leader_t_s", "gateway_t_s"} <= set(
        definition["required"]
    )


def test_decoding_is_strict_about_extra_types_but_ignores_unknown_fields() -> None:
    # a newer sender may add fields: they are ignored, not an error
    document = json.loads(SAMPLE)
    document["future_field"] = 1
    assert decode(json.dumps(document).encode(), LeaderSample) == EXAMPLES[LeaderSample]
    assert isinstance(msgspec.json.decode(SAMPLE), dict)


def test_an_id_with_a_trailing_newline_is_rejected() -> None:
    payload = encode(EXAMPLES[LeaderSample]).replace(b'"sender":"', b'"sender":"x\\n', 1)
    with pytest.raises(MessageError) as info:
        decode(payload, LeaderSample)
    assert info.value.kind == "schema"


def test_a_payload_without_its_type_tag_is_rejected() -> None:
    payload = encode(EXAMPLES[LeaderSample]).replace(b'"type":"leader_sample",', b"", 1)
    with pytest.raises(MessageError) as info:
        decode(payload, LeaderSample)
    assert info.value.kind == "schema" and "type" in str(info.value)


def test_a_message_of_another_type_names_both_types() -> None:
    with pytest.raises(MessageError, match="expected a leader_sample, got a follower_state") as info:
        decode(encode(EXAMPLES[FollowerState]), LeaderSample)
    assert info.value.kind == "schema"
