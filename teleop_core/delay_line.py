"""Network emulation: delay models and an order-preserving delay line.

Pure logic on an injected clock. The gateway pushes every message with its arrival time and sleeps
until ``next_due_s()``; nothing here polls. Delays are drawn per message, netem-style: a fixed
delay, jitter around it (uniform, normal or Pareto), or a trace of delays over time, plus random
loss. Order is preserved the way a FIFO link preserves it: a message never leaves before the one
pushed ahead of it, so a long draw delays the ones behind it too.
"""

from __future__ import annotations

import csv
import heapq
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Generic, Literal, NamedTuple, Protocol, TypeVar

import numpy as np

T = TypeVar("T")
JitterDistribution = Literal["uniform", "normal", "pareto"]

# Pareto with shape 3 (finite variance), as in netem's heavy-tailed table, standardised to zero mean
# and unit standard deviation, so that ``jitter_s`` is the SD for normal and Pareto alike (uniform
# keeps netem's meaning: the half-width).
_PARETO_SHAPE = 3.0
_PARETO_MEAN = _PARETO_SHAPE / (_PARETO_SHAPE - 1.0)
_PARETO_SD = math.sqrt(_PARETO_SHAPE / ((_PARETO_SHAPE - 1.0) ** 2 * (_PARETO_SHAPE - 2.0)))


class DelayModel(Protocol):
    """Draws the one-way delay of a message; ``elapsed_s`` is time since the link was created.

    ``nominal_s`` describes the whole link (a trace's time-weighted mean); ``nominal_at_s`` is the
    configured delay at one time, before jitter (a trace's delay then).
    """

    @property
    def nominal_s(self) -> float: ...

    def nominal_at_s(self, elapsed_s: float) -> float: ...

    def draw_s(self, elapsed_s: float, rng: np.random.Generator) -> float: ...


@dataclass(frozen=True)
class FixedDelay:
    delay_s: float

    def __post_init__(self) -> None:
        if not (math.isfinite(self.delay_s) and 0.0 <= self.delay_s <= 60.0):
            raise ValueError(f"delay_s must be in [0, 60] s, got {self.delay_s}")

    @property
    def nominal_s(self) -> float:
        return self.delay_s

    def nominal_at_s(self, elapsed_s: float) -> float:
        return self.delay_s

    def draw_s(self, elapsed_s: float, rng: np.random.Generator) -> float:
        return self.delay_s


@dataclass(frozen=True)
class JitterDelay:
    """``delay_s`` plus zero-mean jitter of standard deviation ``jitter_s`` (uniform: half-width
    ``jitter_s``, as netem), clipped at zero."""

    delay_s: float
    jitter_s: float
    distribution: JitterDistribution = "uniform"

    def __post_init__(self) -> None:
        FixedDelay(self.delay_s)
        if not (math.isfinite(self.jitter_s) and 0.0 <= self.jitter_s <= 10.0):
            raise ValueError(f"jitter_s must be in [0, 10] s, got {self.jitter_s}")
        if self.distribution not in ("uniform", "normal", "pareto"):
            raise ValueError(f"distribution must be uniform, normal or pareto, got {self.distribution!r}")

    @property
    def nominal_s(self) -> float:
        return self.delay_s

    def nominal_at_s(self, elapsed_s: float) -> float:
        return self.delay_s

    def draw_s(self, elapsed_s: float, rng: np.random.Generator) -> float:
        if self.distribution == "uniform":
            noise = rng.uniform(-1.0, 1.0)
        elif self.distribution == "normal":
            noise = rng.standard_normal()
        else:
            noise = ((rng.pareto(_PARETO_SHAPE) + 1.0) - _PARETO_MEAN) / _PARETO_SD
        return max(0.0, self.delay_s + self.jitter_s * noise)


@dataclass(frozen=True)
class TraceDelay:
    """Delays over time from a trace: each delay holds from its time until the next one's."""

    times_s: tuple[float, ...]
    delays_s: tuple[float, ...]
    _times: np.ndarray = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        times, delays = np.asarray(self.times_s, float), np.asarray(self.delays_s, float)
        if times.ndim != 1 or times.size == 0 or times.shape != delays.shape:
            raise ValueError(f"a trace needs equal, non-empty time and delay columns, got {times.shape}")
        if not (np.all(np.isfinite(times)) and np.all(np.isfinite(delays))):
            raise ValueError("trace times and delays must be finite")
        if np.any(np.diff(times) <= 0):
            raise ValueError("trace times must increase strictly")
        if np.any(delays < 0) or np.any(delays > 60):
            raise ValueError(f"trace delays must be in [0, 60] s, got {delays.min()} … {delays.max()}")
        object.__setattr__(self, "_times", times)

    @classmethod
    def from_csv(cls, path: str | Path) -> TraceDelay:
        """Read a ``time_s,delay_s`` CSV; errors name the file and the line."""
        path = Path(path)
        try:
            with path.open(newline="") as handle:
                reader = csv.DictReader(handle)
                if reader.fieldnames is None or not {"time_s", "delay_s"} <= set(reader.fieldnames):
                    raise ValueError("need a header with columns time_s,delay_s")
                rows = []
                for r in reader:
                    try:
                        rows.append((float(r["time_s"]), float(r["delay_s"])))
                    except (TypeError, ValueError):
                        raise ValueError(
                            f"line {reader.line_num}: time_s and delay_s must be numbers, "
                            f"got {r['time_s']!r}, {r['delay_s']!r}"
                        ) from None
        except OSError as exc:
            raise ValueError(f"{path}: cannot read the delay trace ({exc.strerror})") from None
        except ValueError as exc:
            raise ValueError(f"{path}: {exc}") from None
        try:
            return cls(tuple(r[0] for r in rows), tuple(r[1] for r in rows))
        except ValueError as exc:
            raise ValueError(f"{path}: {exc}") from None

    @property
    def nominal_s(self) -> float:
        """The time-weighted mean delay; the last row counts for the median row spacing."""
        if len(self.delays_s) == 1:
            return self.delays_s[0]
        spacing_s = np.diff(self._times)
        weights = np.append(spacing_s, np.median(spacing_s))
        return float(np.average(self.delays_s, weights=weights))

    def delay_at(self, elapsed_s: float) -> float:
        index = int(np.searchsorted(self._times, elapsed_s, side="right")) - 1
        return self.delays_s[max(index, 0)]

    def nominal_at_s(self, elapsed_s: float) -> float:
        return self.delay_at(elapsed_s)

    def draw_s(self, elapsed_s: float, rng: np.random.Generator) -> float:
        return self.delay_at(elapsed_s)


class Released(NamedTuple, Generic[T]):
    """A message with its push and due times (a tuple: one is made per message, ~1000 a second)."""

    item: T
    pushed_s: float
    due_s: float

    @property
    def delay_s(self) -> float:
        return self.due_s - self.pushed_s


class DelayLine(Generic[T]):
    """Holds messages until their due time; drops a fraction ``loss`` of them at random."""

    def __init__(
        self,
        model: DelayModel,
        *,
        loss: float = 0.0,
        preserve_order: bool = True,
        origin_s: float = 0.0,
        rng: np.random.Generator | None = None,
    ) -> None:
        if not 0.0 <= loss < 1.0:
            raise ValueError(f"loss must be a probability in [0, 1), got {loss}")
        self.model = model
        self.loss = loss
        self.preserve_order = preserve_order
        self.origin_s = origin_s
        self._rng = rng if rng is not None else np.random.default_rng()
        self._heap: list[tuple[float, int, Released[T]]] = []
        self._count = 0
        self._last_due_s = -math.inf
        self.dropped = 0

    def __len__(self) -> int:
        return len(self._heap)

    def push(self, item: T, now_s: float) -> float | None:
        """Queue ``item``; returns its due time, or None if the link lost it."""
        if self.loss and self._rng.random() < self.loss:
            self.dropped += 1
            return None
        due_s = now_s + self.model.draw_s(now_s - self.origin_s, self._rng)
        if self.preserve_order:
            due_s = max(due_s, self._last_due_s)
            self._last_due_s = due_s
        self._count += 1
        heapq.heappush(self._heap, (due_s, self._count, Released(item, now_s, due_s)))
        return due_s

    def next_due_s(self) -> float | None:
        return self._heap[0][0] if self._heap else None

    def pop_due(self, now_s: float) -> list[Released[T]]:
        """Every message due at or before ``now_s``, in release order."""
        out: list[Released[T]] = []
        while self._heap and self._heap[0][0] <= now_s:
            out.append(heapq.heappop(self._heap)[2])
        return out
