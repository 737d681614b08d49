"""Every message on the bus: one typed definition each, validated on decode.

JSON on the wire (any Zenoh subscriber can read it, MCAP stores the bytes as they travelled). Each
struct is tagged with its type name, so a message of the wrong type on a key fails to decode, and
its JSON Schema (``json_schema``) is what the recorder stores beside the channel.

Non-finite numbers cannot pass: the encoder writes NaN as ``null`` and every float field is bounded,
so ``null``, ``Infinity`` and ``1e999`` are all rejected by ``decode``. The one exception is a task
event's metrics, which can be undefined (inf for a degenerate trial): there ``null`` decodes as None.
"""

from __future__ import annotations

import math
import re
from typing import Annotated, Any, Literal, TypeVar

import msgspec
from msgspec import Meta, Struct

from teleop_core import keys

MAX_COORD = 1e6  # px or m; far outside any workspace, but finite
Id = Annotated[str, Meta(pattern=keys.SEGMENT_PATTERN)]  # ids are key segments
Seq = Annotated[int, Meta(ge=0)]
TimeS = Annotated[float, Meta(ge=0.0, le=1e10)]
DurationS = Annotated[float, Meta(ge=0.0, le=3600.0)]
Coord = Annotated[float, Meta(ge=-MAX_COORD, le=MAX_COORD)]
Unit = Annotated[float, Meta(ge=-1.0, le=1.0)]
Vec3 = tuple[Coord, Coord, Coord]
Quat = tuple[Unit, Unit, Unit, Unit]  # w, x, y, z
Scale = Annotated[float, Meta(gt=0.0, le=10.0)]
Grip = Annotated[float, Meta(ge=-10.0, le=10.0)]


def _snake(name: str) -> str:
    return "".join("_" + c.lower() if c.isupper() and i else c.lower() for i, c in enumerate(name))


class Message(Struct, tag_field="type", tag=_snake, kw_only=True, frozen=True):
    """Header of every message: who sent it, its sequence number and the sender's monotonic time.

    Times are only ever compared on the clock that made them.
    """

    sender: Id
    seq: Seq
    t_s: TimeS

    def __post_init__(self) -> None:
        orientation = getattr(self, "orientation", None)
        if orientation is not None and abs(math.fsum(c * c for c in orientation) - 1.0) > 1e-3:
            raise ValueError(f"orientation must be a unit quaternion (w, x, y, z), got {orientation}")


class LeaderSample(Message, kw_only=True):
    """One input pose from a leader device, in the device's frame (px for the 2D task, m in 3D)."""

    position: Vec3
    orientation: Quat | None = None
    grip: Grip = 0.0
    clutch: bool = False  # True while the operator holds the clutch: the follower must not move
    clicks: Seq = 0  # cumulative count, so a lost sample never loses a click


class FollowerCommand(Message, kw_only=True):
    """A streamed setpoint (CRTK ``servo_cp``: latest wins), produced by the gateway."""

    position: Vec3
    orientation: Quat | None = None
    grip: Grip = 0.0
    clicks: Seq = 0
    engaged: bool  # the remote clutch: False while the leader's clutch is held
    scale: Scale
    leader: Id
    leader_seq: Seq
    leader_t_s: TimeS  # leader clock, echoed back so the leader can time its own round trip
    gateway_t_s: TimeS  # gateway clock at the sample's arrival, echoed back for the gateway's RTT


class TaskView(Struct, kw_only=True, frozen=True):
    """What an operator sees of the task: the current and next target (as on the paper's screen)."""

    trial: Seq
    target_index: Seq
    target: Vec3
    next_target: Vec3 | None
    target_radius: Annotated[float, Meta(gt=0.0, le=MAX_COORD)]
    clicks: Seq  # clicks registered so far, over all trials
    n_targets: Seq | None = None  # targets per trial (None in recordings made before it was sent)
    done: bool = False


class FollowerState(Message, kw_only=True):
    """What the follower measured after its last cycle; the leader receives it delayed as feedback."""

    position: Vec3
    orientation: Quat | None = None
    grip: Grip = 0.0
    holding: bool  # True while the watchdog holds the follower (no fresh command)
    engaged: bool
    scale: Scale
    commands_applied: Seq
    rejected: Seq
    command_seq: Seq | None = None  # echo of the last applied command
    leader_seq: Seq | None = None
    leader_t_s: TimeS | None = None
    gateway_t_s: TimeS | None = None
    applied_t_s: TimeS | None = None  # follower clock when that command was applied
    task: TaskView | None = None
    rebase_offset: Vec3 = (0.0, 0.0, 0.0)  # added to every command since the last resume from a hold
    joint_positions: tuple[Coord, ...] = ()  # measured joint state (rad, m), for backends with joints
    contact_force_n: Vec3 | None = None  # net contact force on the task surface, N
    flags: tuple[str, ...] = ()


class GatewayStatus(Message, kw_only=True):
    """The gateway's diagnostics, published at about 10 Hz."""

    rtt_s: DurationS | None  # filtered round trip, measured by echo on the gateway's clock
    rtt_last_s: DurationS | None
    nominal_rtt_s: DurationS  # configured forward + return delay now (a trace's current row, before jitter)
    forward_delay_s: DurationS | None  # delay applied to the last released sample
    return_delay_s: DurationS | None
    scale: Scale
    scale_target: Scale | None = None  # a ramping policy's target, reached or not (None: it never ramps)
    policy: str
    engaged: bool
    following: bool  # a leader and a follower are both heard from
    forwarded: Seq
    returned: Seq
    dropped_forward: Seq
    dropped_return: Seq
    rejected: dict[str, Seq]


class CameraImage(Message, kw_only=True):
    """One compressed camera frame, modelled on Foxglove's ``CompressedImage``: ``format`` and ``data``
    (base64 here) as there, but no ``timestamp`` (``t_s`` is the sender's monotonic clock) or ``frame_id``
    (``camera`` names it), and ``width``/``height`` added."""

    camera: Id
    format: Literal["jpeg", "png"]
    width: Annotated[int, Meta(ge=1, le=8192)]
    height: Annotated[int, Meta(ge=1, le=8192)]
    data: bytes


# trial_abort: from a leader (the operator pressed Esc), asking the study runner to discard and
# re-run that trial; every other kind comes from the follower
TaskEventKind = Literal["trial_start", "click", "trial_end", "task_done", "trial_abort"]


class TaskEvent(Message, kw_only=True):
    """A task event: trial boundaries, clicks and a trial's metrics (the follower), an abort (a leader)."""

    kind: TaskEventKind
    trial: Seq
    targets: tuple[Vec3, ...] = ()
    position: Vec3 | None = None
    metrics: dict[str, float | None] = {}  # None: undefined (a non-finite value goes out as null)


M = TypeVar("M", bound=Message)
ALL_MESSAGES: tuple[type[Message], ...] = (
    LeaderSample,
    FollowerCommand,
    FollowerState,
    GatewayStatus,
    TaskEvent,
    CameraImage,
)

_encoder = msgspec.json.Encoder()
_BOUND = re.compile(r"Expected `\w+` [<>]=? ")  # msgspec's wording for a violated ge/gt/le/lt
# One decoder for the union of all types: unlike a decoder of a single tagged type, it insists on the
# ``type`` tag, so an untagged payload cannot pass for the expected type.
_decoder = msgspec.json.Decoder(
    LeaderSample | FollowerCommand | FollowerState | GatewayStatus | TaskEvent | CameraImage
)


class MessageError(ValueError):
    """A payload that is not a valid message of the expected type."""

    def __init__(self, kind: str, detail: str) -> None:
        super().__init__(f"{kind}: {detail}")
        self.kind = kind  # short, stable reason, used to count and log rejections per kind


def encode(message: Message) -> bytes:
    return _encoder.encode(message)


def decode(payload: bytes, message_type: type[M]) -> M:
    """Decode and validate; raises ``MessageError`` (kind: malformed, schema, range or non_finite)."""
    try:
        message = _decoder.decode(payload)
    except msgspec.ValidationError as exc:
        raise MessageError(_validation_kind(str(exc)), str(exc)) from None
    except msgspec.DecodeError as exc:
        raise MessageError("malformed", str(exc)) from None
    if type(message) is not message_type:
        raise MessageError(
            "schema", f"expected a {_snake(message_type.__name__)}, got a {_snake(type(message).__name__)}"
        )
    return message


def _validation_kind(detail: str) -> str:
    if "Expected `float`, got `null`" in detail:  # how the encoder writes NaN and infinities
        return "non_finite"
    if "Number out of range" in detail:  # msgspec's wording for 1e999: an infinity
        return "non_finite"
    if _BOUND.search(detail):  # beyond the field's bounds
        return "range"
    return "schema"


def json_schema(message_type: type[Message]) -> dict[str, Any]:
    return msgspec.json.schema(message_type)


# The one map from a key to the type of the messages on it: (role, topic) for the per-device keys
# telescale/<session>/<role>/<id>/<topic>, (role, topic) for the per-session ones telescale/<session>/<role>/<topic>.
_DEVICE_TOPICS: dict[tuple[str, str], type[Message]] = {
    ("leader", "sample"): LeaderSample,
    ("leader", "feedback"): FollowerState,
    ("follower", "command"): FollowerCommand,
    ("follower", "state"): FollowerState,
    ("follower", "camera"): CameraImage,
}
_SESSION_TOPICS: dict[tuple[str, str], type[Message]] = {
    ("gateway", "status"): GatewayStatus,
    ("task", "events"): TaskEvent,
}


def message_type_for_key(key: str) -> type[Message] | None:
    """The type of the messages published on ``key``, or None for a key Telescale does not define."""
    parts = keys.parse(key)
    if parts is None:
        return None
    topics = _DEVICE_TOPICS if parts.process_id else _SESSION_TOPICS
    return topics.get((parts.role, parts.topic))
