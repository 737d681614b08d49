"""A simulated operator for target tasks in 2D or 3D (``shared/reference/operator-model.md``).

An intermittent controller that makes one decision at a time: perceive the delayed instrument
(visuomotor delay τ_v, perception noise), correct it with part κ of its own not-yet-displayed
command (efference copy), then click if close enough or plan a minimum-jerk hand stroke (peak-speed
cap, signal-dependent end-point noise), clutching first if the stroke does not fit in the leader's
workspace, and wait T_ref + ω·d before the next decision (Ferrell's move-and-wait).

One implementation for both dimensions: the dimension is the workspace's (a screen in 2D, a box
in 3D). Lengths are in px throughout: screen px in 2D, and in 3D "px-equivalents" that the device
converts from metres (``SimOperatorConfig.length_unit_m``), so that the between-user distributions,
which are given in screen px, apply unchanged. The operator judges errors in the instrument's
(follower's) axes and moves its hand in the leader's: follower motion = s·R·(hand motion), for the
frame rotation R the gateway applies (identity in 2D).

Pure numpy: no I/O, no sleeping, time passed in. The operator sees only what ``observe`` hands it
(the delayed feedback and the delay estimate) and its own efference history; a run is reproducible
because all randomness comes from one generator.
"""

from __future__ import annotations

import math
from bisect import bisect_right
from collections import deque
from dataclasses import dataclass, fields
from typing import Generic, TypeVar

import numpy as np

GIVE_UP_S = 60.0  # on one target: then click wherever the instrument seems to be
GIVE_UP_STROKES = 40
MIN_JERK_PEAK = 1.875  # peak speed of a minimum-jerk stroke is 1.875·A/T

V = TypeVar("V")

# allowed range of each parameter: (low, high, low bound included)
_RANGES: dict[str, tuple[float, float, bool]] = {
    "visuomotor_delay_s": (0.0, 1.0, True),
    "refractory_s": (0.0, 1.0, True),
    "min_stroke_s": (0.0, 2.0, False),
    "peak_speed_px_s": (0.0, 1e5, False),
    "noise_along_s": (0.0, 1.0, True),
    "noise_across_s": (0.0, 1.0, True),
    "noise_floor_px": (0.0, 100.0, True),
    "perception_noise_px": (0.0, 100.0, True),
    "stroke_gain": (0.0, 2.0, False),
    "compensation": (0.0, 1.0, True),
    "wait_fraction": (0.0, 2.0, True),
    "clutch_wait_fraction": (0.0, 2.0, True),
    "accept_fraction": (0.0, 1.0, False),
    "key_s": (0.0, 2.0, True),
    "click_s": (0.0, 2.0, True),
    "click_to_move_s": (0.0, 2.0, True),
    "clutch_fraction": (0.0, 1.0, False),
}


@dataclass(frozen=True)
class OperatorParams:
    """One simulated user; the defaults are the centres of the between-user distributions."""

    visuomotor_delay_s: float = 0.15  # τ_v
    refractory_s: float = 0.10  # T_ref
    min_stroke_s: float = 0.28  # T_min
    peak_speed_px_s: float = 2500.0  # v_cap, hand
    noise_along_s: float = 0.03  # k: end-point SD along the stroke = k·A/T + σ₀
    noise_across_s: float = 0.015  # k⊥
    noise_floor_px: float = 1.0  # σ₀
    perception_noise_px: float = 1.0  # σ_perc, per axis
    stroke_gain: float = 0.95  # μ: primary strokes aim a little short
    compensation: float = 0.75  # κ: share of the in-flight command accounted for (Beta(6, 2) mean)
    wait_fraction: float = 2.0 / 3.0  # ω: wait ω·d after a stroke (Beta(4, 2) mean)
    clutch_wait_fraction: float = 0.5  # ω_c: wait ω_c·d after a clutch (Beta(2, 2) mean)
    accept_fraction: float = 0.8  # ρ: click once within ρ·W/2 of the target centre
    key_s: float = 0.22  # t_key: one clutch key press or release
    click_s: float = 0.10  # t_click
    click_to_move_s: float = 0.12  # t_c2m
    clutch_fraction: float = 0.6  # clutch when less than this share of the stroke fits on screen

    def __post_init__(self) -> None:
        for spec in fields(self):
            value = getattr(self, spec.name)
            low, high, low_included = _RANGES[spec.name]
            number = isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)
            if not (number and (value >= low if low_included else value > low) and value <= high):
                bracket = "[" if low_included else "("
                raise ValueError(
                    f"OperatorParams.{spec.name} must be in {bracket}{low}, {high}], got {value!r}"
                )

    @classmethod
    def sample(cls, seed: int) -> OperatorParams:
        """The simulated user of this seed (the first draws of ``np.random.default_rng(seed)``)."""
        return cls.draw(np.random.default_rng(seed))

    @classmethod
    def draw(cls, rng: np.random.Generator) -> OperatorParams:
        """One user from the between-user distribution; the draw order is fixed, so seeds are stable."""
        return cls(
            visuomotor_delay_s=float(np.clip(rng.normal(0.15, 0.02), 0.10, 0.22)),
            min_stroke_s=float(np.clip(rng.normal(0.28, 0.04), 0.18, 0.45)),
            peak_speed_px_s=float(2500.0 * math.exp(rng.normal(0.0, 0.25))),
            noise_along_s=float(0.03 * math.exp(rng.normal(0.0, 0.25))),
            compensation=float(rng.beta(6.0, 2.0)),
            wait_fraction=float(rng.beta(4.0, 2.0)),
            clutch_wait_fraction=float(rng.beta(2.0, 2.0)),
            accept_fraction=float(np.clip(rng.normal(0.8, 0.12), 0.3, 1.0)),
            # the spec gives no clip; a key press can take neither no time nor forever (±3.4 SD)
            key_s=float(np.clip(rng.normal(0.22, 0.05), 0.05, 0.40)),
        )


@dataclass(frozen=True)
class Workspace:
    """The leader's workspace: an axis-aligned box in px whose dimension (2 or 3) is the operator's.

    The hand stops at its faces, as the pointer stops at the edges of the screen.
    """

    lower_px: tuple[float, ...]
    upper_px: tuple[float, ...]

    def __post_init__(self) -> None:
        if len(self.lower_px) not in (2, 3) or len(self.upper_px) != len(self.lower_px):
            raise ValueError(
                "Workspace.lower_px and upper_px must both have 2 or 3 coordinates, "
                f"got {self.lower_px} and {self.upper_px}"
            )
        for low, high in zip(self.lower_px, self.upper_px, strict=True):
            if not (math.isfinite(low) and math.isfinite(high) and low < high):
                raise ValueError(
                    f"Workspace needs finite lower_px < upper_px on every axis, got {self.lower_px} "
                    f"and {self.upper_px}"
                )

    @classmethod
    def screen(cls, width_px: float, height_px: float) -> Workspace:
        """The 2D game's screen: x right, y down, origin at the top-left corner."""
        return cls((0.0, 0.0), (width_px, height_px))

    @property
    def dims(self) -> int:
        return len(self.lower_px)


SCREEN = Workspace.screen(2560.0, 1080.0)


@dataclass(frozen=True)
class Observation:
    """What the display showed when a (delayed) feedback message arrived; positions in px, in the
    follower's axes, with as many coordinates as the operator has dimensions."""

    instrument_px: tuple[float, ...]
    target_px: tuple[float, ...]
    next_target_px: tuple[float, ...] | None  # shown beside the current one (yellow in the game)
    target_radius_px: float
    clicks: int  # registered so far, as the follower counts them
    engaged: bool  # the remote clutch as displayed: the decision rule waits ω_c·d instead of watching it
    scale: float  # instrument px per hand px, as the follower reports it

    def __post_init__(self) -> None:
        if not (self.scale > 0 and self.target_radius_px > 0):
            raise ValueError(
                f"need scale > 0 and target_radius_px > 0, got {self.scale} and {self.target_radius_px}"
            )
        points = [self.instrument_px, self.target_px]
        if self.next_target_px is not None:
            points.append(self.next_target_px)
        if len(self.instrument_px) not in (2, 3) or any(
            len(point) != len(self.instrument_px) for point in points
        ):
            raise ValueError(f"Observation positions must all have 2 or 3 coordinates, got {points}")

    @property
    def dims(self) -> int:
        return len(self.instrument_px)


@dataclass(frozen=True)
class HandOutput:
    position_px: tuple[float, ...]  # in the leader's axes
    clutch: bool  # True while the clutch is held (the instrument does not follow the hand)
    clicks: int  # cumulative


def across_directions(along: np.ndarray) -> tuple[np.ndarray, ...]:
    """Unit vectors completing the unit vector ``along`` to an orthonormal basis (one in 2D, two in 3D)."""
    if along.size == 2:
        return (np.array([-along[1], along[0]]),)
    helper = np.zeros(3)
    helper[np.argmin(np.abs(along))] = 1.0  # the axis least aligned with ``along``: never near-parallel
    first = np.cross(along, helper)
    first /= np.linalg.norm(first)
    return first, np.cross(along, first)


def length(vector: np.ndarray) -> float:
    """Euclidean length; ``np.hypot`` folded over the coordinates keeps 2D results bit for bit."""
    return float(np.hypot.reduce(vector))


def minimum_jerk(start_px: np.ndarray, end_px: np.ndarray, duration_s: float, t_s: float) -> np.ndarray:
    """Flash & Hogan's minimum-jerk point-to-point path at ``t_s`` (clamped to [0, duration_s])."""
    tau = min(max(t_s / duration_s, 0.0), 1.0) if duration_s > 0 else 1.0
    return start_px + (end_px - start_px) * (tau**3 * (10.0 - 15.0 * tau + 6.0 * tau**2))


@dataclass(frozen=True)
class _Segment:
    """One piece of a plan: a minimum-jerk hand move from wherever the hand is when it begins (a hold
    when the displacement is zero), with the clutch held or not throughout."""

    displacement_px: np.ndarray
    duration_s: float
    clutch: bool
    click_at_end: bool = False


class _History(Generic[V]):
    """Values stamped with non-decreasing times; ``at(t)`` is the latest one stamped at or before t."""

    def __init__(self) -> None:
        self._times: list[float] = []
        self._values: list[V] = []

    def append(self, t_s: float, value: V) -> None:
        self._times.append(t_s)
        self._values.append(value)

    def at(self, t_s: float) -> V | None:
        index = bisect_right(self._times, t_s) - 1
        return self._values[index] if index >= 0 else None

    def forget_before(self, t_s: float) -> None:
        """Drop entries no lookup at or after ``t_s`` can need (the one in force at t_s stays)."""
        index = bisect_right(self._times, t_s) - 1
        if index > 256:  # trim in batches: deleting a list head is O(n)
            del self._times[:index], self._values[:index]


class SimOperator:
    """The operator: ``observe`` the delayed feedback, ``step`` once per tick for the hand."""

    def __init__(
        self,
        params: OperatorParams,
        rng: np.random.Generator,
        *,
        workspace: Workspace = SCREEN,
        frame_rotation: np.ndarray | None = None,
    ) -> None:
        """``frame_rotation`` R (dims × dims, default identity) maps hand axes to follower axes."""
        self._dims = workspace.dims
        rotation = np.eye(self._dims) if frame_rotation is None else np.asarray(frame_rotation, dtype=float)
        if rotation.shape != (self._dims, self._dims) or not (
            np.allclose(rotation.T @ rotation, np.eye(self._dims), atol=1e-9) and np.linalg.det(rotation) > 0
        ):
            raise ValueError(
                f"frame_rotation must be a {self._dims}×{self._dims} rotation matrix for a "
                f"{self._dims}D workspace, got {rotation.tolist()}"
            )
        self.params = params
        self._rng = rng
        self._rotation = rotation
        self._lower_px = np.array(workspace.lower_px, dtype=float)
        self._upper_px = np.array(workspace.upper_px, dtype=float)
        self._centre_px = (self._lower_px + self._upper_px) / 2
        self._hand_px = self._centre_px.copy()  # the pointer starts at the centre of the screen (or box)
        self._clutch = False
        self._clicks = 0
        self._click_offset: int | None = None  # registered clicks not ours (the follower's count at start)
        self._rtt_s = 0.0
        self._observations: _History[Observation | None] = _History()
        self._idle = False  # the latest feedback showed no task: hold still
        # efference copy: cumulative engaged hand motion, the operator's own record of y_cmd / s
        self._efference: _History[np.ndarray] = _History()
        self._engaged_travel_px = np.zeros(self._dims)
        self._previous_hand_px = self._hand_px
        self._previous_clutch = False
        self._last_tick_s: float | None = None
        self._plan: deque[_Segment] = deque()
        self._segment_start_s = 0.0
        self._segment_from_px = self._hand_px
        self._goal_start_s: float | None = None
        self._goal_strokes = 0
        self._strokes = 0
        self._give_ups = 0

    @classmethod
    def from_seed(
        cls, seed: int, *, workspace: Workspace = SCREEN, frame_rotation: np.ndarray | None = None
    ) -> SimOperator:
        """The user of ``OperatorParams.sample(seed)``, with its noise drawn from the same generator."""
        rng = np.random.default_rng(seed)
        return cls(OperatorParams.draw(rng), rng, workspace=workspace, frame_rotation=frame_rotation)

    @property
    def dims(self) -> int:
        return self._dims

    @property
    def strokes(self) -> int:
        """Corrective strokes made so far, over all targets (clutch repositioning not counted)."""
        return self._strokes

    @property
    def give_ups(self) -> int:
        """Targets clicked because the time or stroke limit ran out, not because the aim looked good."""
        return self._give_ups

    def observe(self, observation: Observation | None, *, rtt_s: float | None, now_s: float) -> None:
        """A feedback message arrived now; None means the screen shows no task (hold still)."""
        if rtt_s is not None and not (math.isfinite(rtt_s) and rtt_s >= 0):
            raise ValueError(f"rtt_s must be a finite delay ≥ 0 s or None, got {rtt_s}")
        if observation is not None and observation.dims != self._dims:
            raise ValueError(f"a {self._dims}D operator cannot use a {observation.dims}D observation")
        self._rtt_s = 0.0 if rtt_s is None else rtt_s
        self._idle = observation is None
        if observation is not None and self._click_offset is None:
            self._click_offset = observation.clicks - self._clicks
        self._observations.append(now_s, observation)
        self._observations.forget_before(now_s - self.params.visuomotor_delay_s)

    def step(self, now_s: float) -> HandOutput:
        """Advance the plan to ``now_s`` (non-decreasing) and return the hand."""
        if self._last_tick_s is not None and now_s < self._last_tick_s:
            raise ValueError(f"time must not go back: {now_s} s after {self._last_tick_s} s")
        if self._idle:
            self._plan.clear()
            self._clutch = False
        else:
            self._advance(now_s)
        self._record_efference(now_s)
        return HandOutput(tuple(self._hand_px.tolist()), self._clutch, self._clicks)

    def _advance(self, now_s: float) -> None:
        decided = False  # one decision per tick: a wait with nothing to do retries at the next tick
        while True:
            if not self._plan:
                if decided:
                    break
                self._plan.extend(self._decide(now_s))
                self._segment_start_s, self._segment_from_px = now_s, self._hand_px
                decided = True
                if not self._plan:
                    self._clutch = False
                    break
            segment = self._plan[0]
            elapsed_s = now_s - self._segment_start_s
            end_px = self._segment_from_px + segment.displacement_px
            self._clutch = segment.clutch
            if elapsed_s < segment.duration_s:
                path_px = minimum_jerk(self._segment_from_px, end_px, segment.duration_s, elapsed_s)
                self._hand_px = self._clamped(path_px)  # the pointer stops at the workspace's edge
                break
            self._hand_px = self._clamped(end_px)
            self._segment_start_s += segment.duration_s
            self._segment_from_px = self._hand_px
            self._plan.popleft()
            if segment.click_at_end:
                self._clicks += 1
                self._goal_start_s, self._goal_strokes = self._segment_start_s, 0

    def _record_efference(self, now_s: float) -> None:
        if not (self._clutch or self._previous_clutch):
            # as the scaler does: a hand increment moves the instrument only if both its ends were engaged
            self._engaged_travel_px = self._engaged_travel_px + (self._hand_px - self._previous_hand_px)
        self._previous_hand_px = self._hand_px
        self._previous_clutch = self._clutch
        self._efference.append(now_s, self._engaged_travel_px)
        self._efference.forget_before(now_s - self._rtt_s - self.params.visuomotor_delay_s - 1.0)
        self._last_tick_s = now_s

    def _decide(self, now_s: float) -> list[_Segment]:
        """The decision at ``now_s``: the segments to execute next, or none (wait for the screen)."""
        p = self.params
        seen = self._observations.at(now_s - p.visuomotor_delay_s)
        if seen is None or self._click_offset is None:
            return []
        pending = self._clicks - (seen.clicks - self._click_offset)  # clicks still on their way
        if pending == 0:
            goal = np.array(seen.target_px)
        elif pending == 1 and seen.next_target_px is not None:
            goal = np.array(seen.next_target_px)
        else:
            return []
        if self._goal_start_s is None:
            self._goal_start_s = now_s
        perceived = np.array(seen.instrument_px) + self._rng.normal(0.0, p.perception_noise_px, self._dims)
        window_start_s = now_s - self._rtt_s - p.visuomotor_delay_s
        travel_then = self._efference.at(window_start_s)
        in_flight_px = self._engaged_travel_px - (travel_then if travel_then is not None else 0.0)
        # the efference copy is of hand motion; the instrument moved s·R times it
        predicted = perceived + p.compensation * seen.scale * (self._rotation @ in_flight_px)
        error_px = goal - predicted
        close_enough = length(error_px) <= p.accept_fraction * seen.target_radius_px
        out_of_time = now_s - self._goal_start_s >= GIVE_UP_S or self._goal_strokes >= GIVE_UP_STROKES
        if not close_enough and out_of_time:
            self._give_ups += 1
        if close_enough or out_of_time:
            return [
                _Segment(np.zeros(self._dims), p.click_s, clutch=False, click_at_end=True),
                _Segment(np.zeros(self._dims), p.click_to_move_s, clutch=False),
            ]
        return self._plan_correction(p.stroke_gain * error_px / seen.scale)

    def _plan_correction(self, aim_px: np.ndarray) -> list[_Segment]:
        """Plan the stroke for ``aim_px``, the hand displacement wanted, in the follower's axes."""
        p = self.params
        self._goal_strokes += 1
        self._strokes += 1
        hand_aim_px = self._rotation.T @ aim_px
        hold = np.zeros(self._dims)
        plan: list[_Segment] = []
        if self._fitting_fraction(self._hand_px, hand_aim_px) < p.clutch_fraction:
            # clutch and bring the hand back so that the stroke is centred in the workspace (or
            # starts at its edge if it is longer than the workspace); a stroke that still does not
            # fit runs into the edge, and the next decision clutches again
            back_px, back_s = self._scattered(
                self._clamped(self._centre_px - hand_aim_px / 2) - self._hand_px
            )
            plan += [
                _Segment(hold, p.key_s, clutch=False),
                _Segment(back_px, back_s, clutch=True),
                _Segment(hold, p.key_s, clutch=True),
                _Segment(hold, p.clutch_wait_fraction * self._rtt_s, clutch=False),
            ]
        # the motor noise scatters the end point along and across the stroke, so it is drawn in the
        # axes the stroke was planned in and carried to the hand's with it
        stroke_px, stroke_s = self._scattered(aim_px)
        plan += [
            _Segment(self._rotation.T @ stroke_px, stroke_s, clutch=False),
            _Segment(hold, p.refractory_s + p.wait_fraction * self._rtt_s, clutch=False),
        ]
        return plan

    def _scattered(self, displacement_px: np.ndarray) -> tuple[np.ndarray, float]:
        """A minimum-jerk stroke under the speed cap: its duration, and its end point scattered by
        signal-dependent noise along the stroke and (equally) across it."""
        p = self.params
        amplitude_px = length(displacement_px)
        duration_s = max(p.min_stroke_s, MIN_JERK_PEAK * amplitude_px / p.peak_speed_px_s)
        speed_px_s = amplitude_px / duration_s
        along = displacement_px / amplitude_px if amplitude_px > 0 else np.eye(self._dims)[0]
        scatter_px = along * self._rng.normal(0.0, p.noise_along_s * speed_px_s + p.noise_floor_px)
        for across in across_directions(along):
            scatter_px += across * self._rng.normal(0.0, p.noise_across_s * speed_px_s + p.noise_floor_px)
        return displacement_px + scatter_px, duration_s

    def _fitting_fraction(self, start_px: np.ndarray, displacement_px: np.ndarray) -> float:
        """The largest share λ ≤ 1 of the stroke for which start + λ·displacement stays in the workspace."""
        fraction = 1.0
        for axis in range(self._dims):
            if displacement_px[axis] > 0:
                fraction = min(fraction, (self._upper_px[axis] - start_px[axis]) / displacement_px[axis])
            elif displacement_px[axis] < 0:
                fraction = min(fraction, (start_px[axis] - self._lower_px[axis]) / -displacement_px[axis])
        return max(fraction, 0.0)

    def _clamped(self, position_px: np.ndarray) -> np.ndarray:
        # np.clip's, without its dispatch overhead (several µs, on every tick)
        return np.minimum(np.maximum(position_px, self._lower_px), self._upper_px)
