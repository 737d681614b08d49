"""The plug-in interfaces: a follower backend and a leader device, each a config plus a class.

Backends and devices are small and do no I/O: they never import zenoh, sleep or keep time. The
runners in ``teleop_core`` own the bus, the rate, the watchdog and the safety limits, and pass the
time in (``now_s``) so that the same classes run in live processes and in simulated-clock studies.
"""

from __future__ import annotations

import functools
from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, ClassVar, Literal

from teleop_core.messages import FollowerState, TaskEventKind, TaskView


@dataclass(frozen=True)
class Setpoint:
    """A command as the backend sees it: where to go, and the operator's buttons."""

    position: tuple[float, float, float]
    orientation: tuple[float, float, float, float] | None = None
    grip: float = 0.0
    clicks: int = 0
    engaged: bool = True
    scale: float = 1.0


@dataclass(frozen=True)
class BackendState:
    position: tuple[float, float, float]
    orientation: tuple[float, float, float, float] | None = None
    grip: float = 0.0
    task: TaskView | None = None
    joint_positions: tuple[float, ...] = ()
    contact_force_n: tuple[float, float, float] | None = None
    flags: tuple[str, ...] = ()  # conditions the operator should know of, e.g. "clamped"


@dataclass(frozen=True)
class CameraFrame:
    """One encoded camera image as a backend renders it; the runner stamps and publishes it."""

    camera: str  # a key segment, e.g. "endoscope"
    format: Literal["jpeg", "png"]
    width_px: int
    height_px: int
    data: bytes


@dataclass(frozen=True)
class TaskOccurrence:
    """A task event as the backend reports it; the runner stamps and publishes it.

    A trial_end's metrics take milliseconds to compute (10–16 ms for a 30 s trial at 1 kHz), too long
    for the control cycle and the runner's lock in which the task reports it. So the task gives
    ``finish``, a call on a snapshot of the trial, and ``metrics`` calls it on first read: the
    runner takes occurrences under its lock and reads their metrics after releasing it.
    """

    kind: TaskEventKind
    trial: int
    targets: tuple[tuple[float, float, float], ...] = ()
    position: tuple[float, float, float] | None = None
    finish: Callable[[], dict[str, float]] | None = field(default=None, repr=False, compare=False)

    @functools.cached_property
    def metrics(self) -> dict[str, float]:
        """The trial's metrics (trial_end), computed once, on first read; {} for other kinds."""
        return {} if self.finish is None else self.finish()


class FollowerBackend(ABC):
    name: ClassVar[str]
    config_class: ClassVar[type]
    control_rate_hz: ClassVar[float] = 1000.0  # how often ``step`` must run; the runner's default
    task_dims: ClassVar[int] = 3  # how many coordinates its task uses: a leader must move in as many

    def __init__(self, config: Any) -> None:
        self.config = config

    def __str__(self) -> str:
        return f"{self.name} {type(self).__name__}"

    @abstractmethod
    def reset(self, now_s: float) -> None: ...

    @abstractmethod
    def apply(self, setpoint: Setpoint, now_s: float) -> Setpoint:
        """Take a new setpoint; returns what was actually applied after clamping."""

    @abstractmethod
    def step(self, dt_s: float, now_s: float) -> None: ...

    @abstractmethod
    def state(self) -> BackendState: ...

    def take_events(self) -> list[TaskOccurrence]:
        return []

    @property
    def finished(self) -> bool:
        """True once the backend's task has nothing left to do."""
        return False

    @property
    def camera_rate_hz(self) -> float:
        """How often the runner renders this backend's camera; 0: the backend has none."""
        return 0.0

    def camera_snapshot(self) -> Any:
        """A cheap copy of what the camera sees, taken under the runner's lock (no rendering here)."""
        raise NotImplementedError(f"{self} has no camera")

    def render(self, snapshot: Any) -> CameraFrame:
        """Render and encode a snapshot; the runner calls it in its camera thread, off the lock."""
        raise NotImplementedError(f"{self} has no camera")

    def close(self) -> None:
        return None


@dataclass(frozen=True)
class DeviceSample:
    position: tuple[float, float, float]
    orientation: tuple[float, float, float, float] | None = None
    grip: float = 0.0
    clutch: bool = False
    clicks: int = 0
    abort_trial: int | None = None  # the operator aborted this trial (as shown): the leader announces it


class LeaderDevice(ABC):
    """A leader device. By default the runner samples it at ``rate_hz``, sleeping between samples.

    An event-driven device (``event_driven = True``, e.g. a window's pointer) is sampled at the rate
    its input comes in instead: between samples the runner blocks in ``wait_for_input``, and
    ``rate_hz`` is only the keep-alive rate, the least it is sampled at while no input comes.
    """

    name: ClassVar[str]
    config_class: ClassVar[type]
    event_driven: ClassVar[bool] = False

    def __init__(self, config: Any) -> None:
        self.config = config

    def __str__(self) -> str:
        return f"{self.name} {type(self).__name__}"

    @property
    @abstractmethod
    def rate_hz(self) -> float: ...

    @abstractmethod
    def reset(self, now_s: float) -> None: ...

    def observe(self, feedback: FollowerState, *, rtt_s: float | None, now_s: float) -> None:
        """The delayed follower state, as the operator would see it; ``rtt_s`` on the leader's clock."""
        return None

    @abstractmethod
    def sample(self, now_s: float) -> DeviceSample | None:
        """The device's input now, or None once it has nothing more to send."""

    def wait_for_input(self, timeout_s: float) -> bool:
        """Event-driven devices: block up to ``timeout_s`` for input; True once there is some to sample.

        False after the timeout, or earlier when the device wants the newest feedback (to draw a
        frame): the runner then calls ``observe`` with it and waits again, until the keep-alive period
        since the last sample is over.
        """
        raise NotImplementedError(f"{self} is not event-driven")

    def close(self) -> None:
        return None
