"""Fitts-task metrics of one 2-D trial, computed from its log.

The definitions follow the MotionScaling study (Lim et al.) exactly, so the authors' published
``metric_df.csv`` values are reproduced; see ``shared/data/motionscaling/README.md``. A trial is a
sequence of click rows: movement i runs from click i to click i + 1 and its goal is target i + 1.
Its *segment* is the rows from click i up to, but excluding, click i + 1. Lengths are in the
units of ``position`` (px for the 2-D task), times in s.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Literal, get_args

import numpy as np
from scipy.integrate import simpson as _simpson_cartwright

SimpsonRule = Literal["cartwright", "avg"]
SIMPSON_RULES: tuple[str, ...] = get_args(SimpsonRule)

# ISO 9241-9 effective-width factor (≈ √(2πe)). The published tables use this literal, not the
# exact root, which differs by 1e-4 relative.
_EFFECTIVE_WIDTH_FACTOR = 4.133


@dataclass(frozen=True)
class TrialMetrics:
    """One trial's metrics, named as the trials-table columns (lengths px, times s)."""

    movement_time_s: float  # mean movement time
    throughput: float  # effective (ISO 9241-9), bits/s
    throughput_nominal: float  # log2(D̄/W + 1) / movement_time_s, bits/s
    osd: float  # mean overshoot distance per movement, px
    target_error: float  # mean distance of the end click from the goal centre, px
    total_error: float  # osd + target_error, px
    clutches: int  # engaged → disengaged transitions over the whole log
    effective_width: float  # We, px
    effective_distance: float  # De = mean movement distance, px
    effective_difficulty: float  # IDe = log2(De/We + 1), bits
    target_error_rate: float  # % of end clicks outside the target
    movement_speed: float  # mean of distance / time per movement, px/s
    translation_efficiency: float  # mean of start-to-goal distance / path length

    def as_row(self) -> dict[str, float | int]:
        return asdict(self)


def trial_metrics(
    time_s: np.ndarray,
    position: np.ndarray,
    click: np.ndarray,
    clutch: np.ndarray,
    targets: np.ndarray,
    *,
    target_width: float = 40.0,
    simpson: SimpsonRule = "cartwright",
) -> TrialMetrics:
    """Metrics of one trial from its log of N rows and its K target centres.

    ``time_s`` (N,) strictly increasing; ``position`` (N, 2); ``click`` (N,) bool, True on the rows
    where a click took effect (at least 2); ``clutch`` (N,) bool, True = engaged; ``targets``
    (K, 2) with K ≥ number of clicks, target k being the goal after click k − 1. ``simpson``
    chooses how OSD is integrated over an even number of samples: ``"cartwright"`` (SciPy ≥ 1.11)
    or ``"avg"`` (older SciPy's ``even='avg'``); the published tables differ per user. With a
    single movement the end points have no spread, so We = 0 and IDe and throughput are inf; a
    segment of a single row (two clicks on consecutive rows) has no path, so its translation
    efficiency is inf.
    """
    time_s, position, click, clutch, targets = _validated(
        time_s, position, click, clutch, targets, target_width, simpson
    )
    clicks = np.flatnonzero(click)
    start, end = clicks[:-1], clicks[1:]
    goals = targets[1 : clicks.size]
    start_px, end_px = position[start], position[end]

    movement_time_s = time_s[end] - time_s[start]
    distance_px = np.linalg.norm(end_px - start_px, axis=1)
    error_px = np.linalg.norm(end_px - goals, axis=1)
    effective_width = _effective_width(start_px, end_px, goals)
    effective_distance = float(distance_px.mean())
    with np.errstate(divide="ignore"):  # We = 0 (a single movement): IDe and throughput are inf
        effective_difficulty = float(np.log2(np.divide(effective_distance, effective_width) + 1.0))
    mean_time_s = float(movement_time_s.mean())
    nominal_distance = float(np.linalg.norm(np.diff(targets[: clicks.size], axis=0), axis=1).mean())

    osd_px, efficiency = [], []
    for a, b, goal in zip(start, end, goals, strict=True):
        segment = slice(a, b)
        osd_px.append(_overshoot(time_s[segment], np.linalg.norm(position[segment] - goal, axis=1), simpson))
        path_px = np.linalg.norm(np.diff(position[segment], axis=0), axis=1).sum()
        efficiency.append(np.linalg.norm(goal - position[a]) / path_px)

    osd = float(np.mean(osd_px))
    target_error = float(error_px.mean())
    return TrialMetrics(
        movement_time_s=mean_time_s,
        throughput=effective_difficulty / mean_time_s,
        throughput_nominal=float(np.log2(nominal_distance / target_width + 1.0)) / mean_time_s,
        osd=osd,
        target_error=target_error,
        total_error=osd + target_error,
        clutches=int(np.count_nonzero(clutch[:-1] & ~clutch[1:])),
        effective_width=effective_width,
        effective_distance=effective_distance,
        effective_difficulty=effective_difficulty,
        target_error_rate=float(100.0 * np.mean(error_px > target_width / 2.0)),
        movement_speed=float(np.mean(distance_px / movement_time_s)),
        translation_efficiency=float(np.mean(efficiency)),
    )


def _effective_width(start_px: np.ndarray, end_px: np.ndarray, goals: np.ndarray) -> float:
    # End-point scatter in a frame centred on each goal, x' along the start → goal direction, so
    # movements in different directions pool into one 2-D spread (population std, as published).
    toward = goals - start_px
    angle = np.arctan2(toward[:, 1], toward[:, 0])
    dx, dy = (end_px - goals).T
    along = np.cos(angle) * dx + np.sin(angle) * dy
    across = -np.sin(angle) * dx + np.cos(angle) * dy
    return float(_EFFECTIVE_WIDTH_FACTOR * np.sqrt(along.var() + across.var()))


def _overshoot(time_s: np.ndarray, distance_px: np.ndarray, rule: SimpsonRule) -> float:
    """∫ max(ṙ, 0) dt over one segment: the distance added away from the goal."""
    if time_s.size < 2:  # a segment of one sample spans no time
        return 0.0
    # fmax, not maximum: it also maps NaN to 0, as the published metric does
    speed = np.fmax(np.gradient(distance_px, time_s), 0.0)
    return _simpson_avg(speed, time_s) if rule == "avg" else float(_simpson_cartwright(speed, x=time_s))


def _simpson_avg(y: np.ndarray, x: np.ndarray) -> float:
    """SciPy < 1.11 ``simpson(y, x=x, even='avg')``, which current SciPy no longer offers."""
    if y.size % 2 == 1 or y.size == 2:  # both SciPy generations agree here
        return float(_simpson_cartwright(y, x=x))
    # Even count: average [Simpson on the first N-1 points + trapezoid on the last interval] and
    # [trapezoid on the first interval + Simpson on the last N-1 points]; each Simpson call gets an
    # odd count, where SciPy's rule is the plain irregular-grid composite Simpson.
    first = _simpson_cartwright(y[:-1], x=x[:-1]) + 0.5 * (x[-1] - x[-2]) * (y[-1] + y[-2])
    last = 0.5 * (x[1] - x[0]) * (y[0] + y[1]) + _simpson_cartwright(y[1:], x=x[1:])
    return float(0.5 * (first + last))


def _validated(
    time_s: np.ndarray,
    position: np.ndarray,
    click: np.ndarray,
    clutch: np.ndarray,
    targets: np.ndarray,
    target_width: float,
    simpson: str,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    if simpson not in SIMPSON_RULES:
        raise ValueError(f"simpson must be one of {SIMPSON_RULES}, got {simpson!r}")
    if not (np.isfinite(target_width) and target_width > 0):
        raise ValueError(f"target_width must be a finite length > 0, got {target_width!r}")
    time_s = np.asarray(time_s, dtype=float)
    if time_s.ndim != 1:
        raise ValueError(f"time_s: expected a 1-D array of the N row times, got shape {time_s.shape}")
    rows = time_s.size
    position = _checked_float("position", position, (rows, 2))
    click = _checked_bool("click", click, rows)
    clutch = _checked_bool("clutch", clutch, rows)
    clicks = int(np.count_nonzero(click))
    if clicks < 2:
        raise ValueError(f"click: expected at least 2 click rows (one movement), got {clicks}")
    targets = _checked_float("targets", targets, (None, 2))
    if targets.shape[0] < clicks:
        raise ValueError(f"targets: expected at least {clicks} rows (one per click), got {targets.shape[0]}")
    _check_finite("time_s", time_s)
    steps = np.flatnonzero(np.diff(time_s) <= 0)
    if steps.size:
        raise ValueError(
            f"time_s must be strictly increasing; row {steps[0] + 1} has {time_s[steps[0] + 1]} "
            f"after {time_s[steps[0]]}"
        )
    return time_s, position, click, clutch, targets


def _check_shape(name: str, array: np.ndarray, expected: tuple[int | None, ...]) -> None:
    if array.ndim != len(expected) or any(
        e not in (None, n) for e, n in zip(expected, array.shape, strict=True)
    ):
        shown = str(expected).replace("None", "K")
        raise ValueError(f"{name}: expected shape {shown}, got {array.shape}")


def _check_finite(name: str, array: np.ndarray) -> None:
    bad = np.flatnonzero(~np.isfinite(array).all(axis=tuple(range(1, array.ndim))))
    if bad.size:
        raise ValueError(f"{name}: expected finite values, got {array[bad[0]]} in row {bad[0]}")


def _checked_float(name: str, array: np.ndarray, expected: tuple[int | None, ...]) -> np.ndarray:
    array = np.asarray(array, dtype=float)
    _check_shape(name, array, expected)
    _check_finite(name, array)
    return array


def _checked_bool(name: str, array: np.ndarray, rows: int) -> np.ndarray:
    array = np.asarray(array)
    if array.dtype != bool:
        raise ValueError(f"{name}: expected a bool array, got dtype {array.dtype}")
    _check_shape(name, array, (rows,))
    return array
