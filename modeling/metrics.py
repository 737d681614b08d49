"""Fitts-task metrics of one 2-D or 3-D trial, computed from its log, and the force penalty.

The definitions follow the MotionScaling study (Lim et al.) exactly, so the authors' published
``metric_df.csv`` values are reproduced; see ``shared/data/motionscaling/README.md``. A trial is a
sequence of click rows: movement i runs from click i to click i + 1 and its goal is target i + 1.
Its *segment* is the rows from click i up to, but excluding, click i + 1. Lengths are in the
units of ``position`` (px for the 2-D task, mm for the 3-D one), times in s; the same code serves
both, and 2-D results are those of the published definitions to the last bit.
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
    """One trial's metrics, named as the trials-table columns (lengths in the log's units, times s)."""

    movement_time_s: float  # mean movement time
    throughput: float  # effective (ISO 9241-9), bits/s
    throughput_nominal: float  # log2(D̄/W + 1) / movement_time_s, bits/s
    osd: float  # mean overshoot distance per movement
    target_error: float  # mean distance of the end click from the goal centre
    total_error: float  # osd + target_error
    clutches: int  # engaged → disengaged transitions over the whole log
    effective_width: float  # We
    effective_distance: float  # De = mean movement distance
    effective_difficulty: float  # IDe = log2(De/We + 1), bits
    target_error_rate: float  # % of end clicks outside the target
    movement_speed: float  # mean of distance / time per movement, length/s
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
    normal: tuple[float, float, float] | np.ndarray = (0.0, 0.0, 1.0),
) -> TrialMetrics:
    """Metrics of one trial from its log of N rows and its K target centres.

    ``time_s`` (N,) strictly increasing; ``position`` (N, 2) or (N, 3); ``click`` (N,) bool, True on
    the rows where a click took effect (at least 2); ``clutch`` (N,) bool, True = engaged;
    ``targets`` (K, 2) or (K, 3) like ``position``, with K ≥ number of clicks, target k being the
    goal after click k − 1; ``target_width`` in the units of ``position``. ``simpson``
    chooses how OSD is integrated over an even number of samples: ``"cartwright"`` (SciPy ≥ 1.11)
    or ``"avg"`` (older SciPy's ``even='avg'``); the published tables differ per user. ``normal``
    is the task surface's normal in the frame of ``position`` (any length or sign; for the PSM task
    the board's, +z of the RCM frame); only 3-D trials use it, to tell a miss above the surface
    from one beside the movement (see ``_effective_width``). With a
    single movement the end points have no spread, so We = 0 and IDe and throughput are inf; a
    segment of a single row (two clicks on consecutive rows) has no path, so its translation
    efficiency is inf.
    """
    time_s, position, click, clutch, targets = _validated(
        time_s, position, click, clutch, targets, target_width, simpson
    )
    surface = _surface_basis(normal)
    clicks = np.flatnonzero(click)
    start, end = clicks[:-1], clicks[1:]
    goals = targets[1 : clicks.size]
    start_point, end_point = position[start], position[end]

    movement_time_s = time_s[end] - time_s[start]
    distance = np.linalg.norm(end_point - start_point, axis=1)
    error = np.linalg.norm(end_point - goals, axis=1)
    effective_width = _effective_width(start_point, end_point, goals, surface)
    effective_distance = float(distance.mean())
    with np.errstate(divide="ignore"):  # We = 0 (a single movement): IDe and throughput are inf
        effective_difficulty = float(np.log2(np.divide(effective_distance, effective_width) + 1.0))
    mean_time_s = float(movement_time_s.mean())
    nominal_distance = float(np.linalg.norm(np.diff(targets[: clicks.size], axis=0), axis=1).mean())

    overshoots, efficiency = [], []
    for a, b, goal in zip(start, end, goals, strict=True):
        segment = slice(a, b)
        overshoots.append(
            _overshoot(time_s[segment], np.linalg.norm(position[segment] - goal, axis=1), simpson)
        )
        path = np.linalg.norm(np.diff(position[segment], axis=0), axis=1).sum()
        efficiency.append(np.linalg.norm(goal - position[a]) / path)

    osd = float(np.mean(overshoots))
    target_error = float(error.mean())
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
        target_error_rate=float(100.0 * np.mean(error > target_width / 2.0)),
        movement_speed=float(np.mean(distance / movement_time_s)),
        translation_efficiency=float(np.mean(efficiency)),
    )


def force_penalty(time_s: np.ndarray, force_n: np.ndarray) -> float:
    """Time-average of the contact force magnitude over a trial, N: ∫|F| dt / duration.

    The paper's error metric of its physical task, from a force sensor under the board. ``time_s``
    (N,) strictly increasing, N ≥ 2; ``force_n`` (N,) the magnitude at each time, ≥ 0. Integrated
    with the trapezoid rule, not OSD's Simpson (which is kept there only to match the published
    tables): contact forces jump on touch and release, where Simpson's parabolas over- and
    undershoot, and on an irregular grid its weights can turn negative. Trapezoid weights are
    positive, so a nonnegative force never averages below zero and a constant force averages to
    itself on any grid.
    """
    time_s = _checked_time(time_s)
    if time_s.size < 2:
        raise ValueError(f"time_s: expected at least 2 rows (a trial spans time), got {time_s.size}")
    force_n = _checked_float("force_n", force_n, (time_s.size,))
    negative = np.flatnonzero(force_n < 0)
    if negative.size:
        raise ValueError(
            f"force_n: expected magnitudes ≥ 0 N, got {force_n[negative[0]]} in row {negative[0]}"
        )
    return float(np.trapezoid(force_n, time_s) / (time_s[-1] - time_s[0]))


def _effective_width(start: np.ndarray, end: np.ndarray, goals: np.ndarray, surface: np.ndarray) -> float:
    """4.133·√(σx'² + σy'² + σz'²) of the end points, each in a frame centred on its goal.

    x' = u, the start → goal direction; y' = n × u normalised, to the left of the movement seen
    from above the task surface (normal n); z' = u × y', "up" tilted back with u. The published
    definition is bivariate (σx'² + σy'²), and in 2-D this frame is its frame (z' = +z, Δz = 0).
    Tying y' and z' to n, not to the miss Δ, treats every direction across the movement alike:
    a miss of the same size, constant from movement to movement, adds no spread whether it is
    to the left of each movement (as in the published frame) or above the surface. (u × Δ, used
    before, is a vector that turns with u for a miss straight up, so a constant miss above the
    targets of a ring counted as the full scatter 4.133·δ while the same miss to the left
    counted as none.) ``surface`` holds two axes in the surface and n as rows.
    """
    # Coordinates in the surface's basis (exact for the default n = +z: the identity), then u
    # from its angles as the published script did, which keeps the 2-D values to the last bit
    # (z = 0 gives elevation 0: cos 1 and sin 0 exactly). The angles also define y' and z' without
    # dividing by |n × u|, which vanishes for a movement along n (any frame about u is then as good).
    toward, deviation = _in_3d(goals - start) @ surface.T, _in_3d(end - goals) @ surface.T
    azimuth = np.arctan2(toward[:, 1], toward[:, 0])
    elevation = np.arctan2(toward[:, 2], np.hypot(toward[:, 0], toward[:, 1]))
    cos_az, sin_az, cos_el, sin_el = np.cos(azimuth), np.sin(azimuth), np.cos(elevation), np.sin(elevation)
    unit = np.column_stack((cos_el * cos_az, cos_el * sin_az, sin_el))
    left = np.column_stack((-sin_az, cos_az, np.zeros_like(azimuth)))  # n × u / |n × u|
    up = np.column_stack((-sin_el * cos_az, -sin_el * sin_az, cos_el))  # u × left
    # one coordinate at a time, each a sum of products: var(axis=0) or a matrix product would sum
    # in another order than the published 1-D formulas
    variances = [(axis * deviation).sum(axis=1).var() for axis in (unit, left, up)]
    return float(_EFFECTIVE_WIDTH_FACTOR * np.sqrt(sum(variances)))


def _surface_basis(normal: tuple[float, float, float] | np.ndarray) -> np.ndarray:
    """Rows a, b, n̂: a right-handed orthonormal basis with n̂ = normal / |normal|.

    Duff et al., "Building an orthonormal basis, revisited" (JCGT 2017). Where a and b point in the
    surface does not change We (it only shifts every azimuth alike); this construction is chosen
    because it is exactly the identity for n = +z, so 2-D trials are untouched to the last bit.
    """
    normal = np.asarray(normal, dtype=float)
    if normal.shape != (3,) or not np.isfinite(normal).all() or not np.any(normal):
        shown = normal.tolist() if normal.size <= 9 else f"an array of shape {normal.shape}"
        raise ValueError(
            f"normal: expected a finite nonzero 3-vector (the task surface's normal), got {shown}"
        )
    x, y, z = normal / np.linalg.norm(normal)
    sign = 1.0 if z >= 0 else -1.0
    a = -1.0 / (sign + z)
    b = x * y * a
    return np.array([[1.0 + sign * x * x * a, sign * b, -sign * x], [b, sign + y * y * a, -y], [x, y, z]])


def _in_3d(points: np.ndarray) -> np.ndarray:
    return np.pad(points, ((0, 0), (0, 3 - points.shape[1])))


def _overshoot(time_s: np.ndarray, distance: np.ndarray, rule: SimpsonRule) -> float:
    """∫ max(ṙ, 0) dt over one segment: the distance added away from the goal."""
    if time_s.size < 2:  # a segment of one sample spans no time
        return 0.0
    # fmax, not maximum: it also maps NaN to 0, as the published metric does
    speed = np.fmax(np.gradient(distance, time_s), 0.0)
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
    time_s = _checked_time(time_s)
    rows = time_s.size
    position = np.asarray(position, dtype=float)
    if position.ndim != 2 or position.shape[0] != rows or position.shape[1] not in (2, 3):
        raise ValueError(f"position: expected shape ({rows}, 2) or ({rows}, 3), got {position.shape}")
    _check_finite("position", position)
    click = _checked_bool("click", click, rows)
    clutch = _checked_bool("clutch", clutch, rows)
    clicks = int(np.count_nonzero(click))
    if clicks < 2:
        raise ValueError(f"click: expected at least 2 click rows (one movement), got {clicks}")
    targets = _checked_float("targets", targets, (None, position.shape[1]))
    if targets.shape[0] < clicks:
        raise ValueError(f"targets: expected at least {clicks} rows (one per click), got {targets.shape[0]}")
    return time_s, position, click, clutch, targets


def _checked_time(time_s: np.ndarray) -> np.ndarray:
    time_s = np.asarray(time_s, dtype=float)
    if time_s.ndim != 1:
        raise ValueError(f"time_s: expected a 1-D array of the N row times, got shape {time_s.shape}")
    _check_finite("time_s", time_s)
    steps = np.flatnonzero(np.diff(time_s) <= 0)
    if steps.size:
        raise ValueError(
            f"time_s must be strictly increasing; row {steps[0] + 1} has {time_s[steps[0] + 1]} "
            f"after {time_s[steps[0]]}"
        )
    return time_s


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
