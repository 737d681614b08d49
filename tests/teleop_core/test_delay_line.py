"""Delay models and the delay line, on an injected clock with seeded random draws."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from teleop_core.delay_line import DelayLine, FixedDelay, JitterDelay, Released, TraceDelay

DRAWS = 60_000


def _draws(model: JitterDelay, seed: int = 1, n: int = DRAWS) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.array([model.draw_s(0.0, rng) for _ in range(n)])


# ---- fixed delay ---------------------------------------------------------------------------------


def test_fixed_delay_due_time_is_arrival_plus_delay() -> None:
    line: DelayLine[str] = DelayLine(FixedDelay(0.25))
    assert line.push("a", 1.0) == 1.25
    assert line.push("b", 1.5) == 1.75
    assert line.next_due_s() == 1.25
    released = line.pop_due(1.75)
    assert [r.item for r in released] == ["a", "b"]
    assert [(r.pushed_s, r.due_s) for r in released] == [(1.0, 1.25), (1.5, 1.75)]
    assert [r.delay_s for r in released] == [0.25, 0.25]
    assert line.next_due_s() is None
    assert len(line) == 0


def test_zero_delay_is_due_at_once() -> None:
    line: DelayLine[int] = DelayLine(FixedDelay(0.0))
    assert line.push(7, 3.0) == 3.0
    assert [r.item for r in line.pop_due(3.0)] == [7]


@pytest.mark.parametrize("bad", [-0.001, 60.001, math.nan, math.inf])
def test_fixed_delay_rejects_out_of_range(bad: float) -> None:
    with pytest.raises(ValueError, match="delay_s"):
        FixedDelay(bad)


# ---- pop_due / next_due_s ------------------------------------------------------------------------


def test_pop_due_returns_nothing_early_and_everything_due_in_order() -> None:
    line: DelayLine[int] = DelayLine(FixedDelay(0.5))
    for k in range(5):
        line.push(k, 0.25 * k)  # due at 0.5, 0.75, ..., 1.5 (exact in binary)
    assert line.pop_due(0.4999) == []
    assert len(line) == 5
    first = line.pop_due(1.0)
    assert [r.item for r in first] == [0, 1, 2]
    assert line.next_due_s() == 1.25
    assert line.pop_due(1.2499) == []
    rest = line.pop_due(10.0)
    assert [r.item for r in rest] == [3, 4]
    assert line.pop_due(10.0) == []


def test_equal_due_times_leave_in_push_order() -> None:
    # a trace whose delay drops by exactly the push spacing makes several messages due at once
    line: DelayLine[str] = DelayLine(TraceDelay((0.0, 1.0), (0.5, 0.0)), preserve_order=False)
    line.push("early", 0.5)  # due 1.0
    line.push("late", 1.0)  # due 1.0
    assert [r.item for r in line.pop_due(1.0)] == ["early", "late"]


def test_next_due_s_is_the_earliest_even_without_order() -> None:
    line: DelayLine[str] = DelayLine(TraceDelay((0.0, 1.0), (2.0, 0.1)), preserve_order=False)
    line.push("slow", 0.0)  # due 2.0
    line.push("fast", 1.0)  # due 1.1
    assert line.next_due_s() == pytest.approx(1.1)
    assert [r.item for r in line.pop_due(1.5)] == ["fast"]
    assert line.next_due_s() == 2.0


# ---- jitter --------------------------------------------------------------------------------------


def test_uniform_jitter_has_half_width_jitter_s() -> None:
    draws = _draws(JitterDelay(0.2, 0.05, "uniform"))
    assert draws.min() >= 0.15 and draws.max() <= 0.25
    assert draws.min() < 0.1505 and draws.max() > 0.2495
    assert draws.mean() == pytest.approx(0.2, abs=3 * 0.05 / math.sqrt(3 * DRAWS))
    assert draws.std() == pytest.approx(0.05 / math.sqrt(3), rel=0.02)


def test_normal_jitter_mean_and_sd() -> None:
    draws = _draws(JitterDelay(0.2, 0.02, "normal"))
    assert draws.mean() == pytest.approx(0.2, abs=3 * 0.02 / math.sqrt(DRAWS))
    assert draws.std() == pytest.approx(0.02, rel=0.02)
    # normal: about 15.87 % beyond one SD above the mean
    assert np.mean(draws > 0.22) == pytest.approx(0.1587, abs=4 * math.sqrt(0.1587 * 0.8413 / DRAWS))


def test_pareto_jitter_is_standardised_and_heavy_tailed() -> None:
    delay_s, jitter_s = 0.2, 0.02
    draws = _draws(JitterDelay(delay_s, jitter_s, "pareto"))
    assert draws.mean() == pytest.approx(delay_s, abs=0.02 * jitter_s * 10)
    assert draws.std() == pytest.approx(jitter_s, rel=0.15)  # infinite 4th moment: slow convergence
    # classical Pareto, shape 3, x_m 1: mean 1.5, SD sqrt(3/4); so noise ≥ (1 − 1.5)/sqrt(0.75)
    floor_s = delay_s + jitter_s * (1.0 - 1.5) / math.sqrt(0.75)
    assert draws.min() >= floor_s - 1e-12
    assert draws.min() < floor_s + 0.001 * jitter_s
    # tail: P(noise > 5) = P(X > 1.5 + 5·sqrt(0.75)) = (1.5 + 5·sqrt(0.75))**-3 ≈ 0.50 %, where a
    # normal would give 3e-7; and the draws are right-skewed
    tail = (1.5 + 5 * math.sqrt(0.75)) ** -3
    observed = np.mean(draws > delay_s + 5 * jitter_s)
    assert observed == pytest.approx(tail, abs=4 * math.sqrt(tail / DRAWS))
    assert np.median(draws) < delay_s


def test_jitter_is_clipped_at_zero() -> None:
    draws = _draws(JitterDelay(0.01, 0.05, "normal"))
    assert draws.min() == 0.0
    # P(0.01 + 0.05·Z ≤ 0) = Φ(−0.2) ≈ 0.4207
    assert np.mean(draws == 0.0) == pytest.approx(0.4207, abs=4 * math.sqrt(0.4207 * 0.5793 / DRAWS))


def test_jitter_draws_are_reproducible_with_a_seed() -> None:
    model = JitterDelay(0.1, 0.03, "pareto")
    np.testing.assert_array_equal(_draws(model, seed=5, n=50), _draws(model, seed=5, n=50))
    assert not np.array_equal(_draws(model, seed=5, n=50), _draws(model, seed=6, n=50))


def test_zero_jitter_is_the_fixed_delay() -> None:
    for distribution in ("uniform", "normal", "pareto"):
        draws = _draws(JitterDelay(0.3, 0.0, distribution), n=20)  # type: ignore[arg-type]
        assert set(draws.tolist()) == {0.3}


def test_fixed_and_jitter_nominal_delay_is_the_set_delay_at_any_time() -> None:
    for model in (FixedDelay(0.3), JitterDelay(0.3, 0.1, "pareto")):
        assert [model.nominal_at_s(t) for t in (0.0, 7.5, 1e6)] == [0.3, 0.3, 0.3] == [model.nominal_s] * 3


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"delay_s": -1.0, "jitter_s": 0.1}, "delay_s"),
        ({"delay_s": 0.1, "jitter_s": -0.1}, "jitter_s"),
        ({"delay_s": 0.1, "jitter_s": 10.5}, "jitter_s"),
        ({"delay_s": 0.1, "jitter_s": math.nan}, "jitter_s"),
        ({"delay_s": 0.1, "jitter_s": 0.1, "distribution": "cauchy"}, "distribution"),
    ],
)
def test_jitter_validation(kwargs: dict, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        JitterDelay(**kwargs)


# ---- order ---------------------------------------------------------------------------------------


def _push_many(line: DelayLine[int], n: int, period_s: float) -> list[float | None]:
    return [line.push(k, k * period_s) for k in range(n)]


def test_order_is_preserved_even_with_large_jitter() -> None:
    line: DelayLine[int] = DelayLine(JitterDelay(0.1, 0.05, "pareto"), rng=np.random.default_rng(3))
    dues = _push_many(line, 2000, 0.001)  # jitter far above the 1 ms spacing
    assert all(d is not None for d in dues)
    assert np.all(np.diff(np.array(dues, float)) >= 0)
    released = line.pop_due(math.inf)
    assert [r.item for r in released] == list(range(2000))
    # a long draw holds the ones behind it: their applied delay includes the wait
    assert all(r.delay_s >= 0 for r in released)
    assert max(r.delay_s for r in released) > 0.1 + 3 * 0.05


def test_without_order_preservation_messages_overtake() -> None:
    line: DelayLine[int] = DelayLine(
        JitterDelay(0.1, 0.05, "normal"), preserve_order=False, rng=np.random.default_rng(3)
    )
    dues = np.array(_push_many(line, 2000, 0.001), float)
    assert np.any(np.diff(dues) < 0)
    released = line.pop_due(math.inf)
    items = [r.item for r in released]
    assert sorted(items) == list(range(2000)) and items != list(range(2000))
    assert np.all(np.diff([r.due_s for r in released]) >= 0)  # released in due order
    # each message keeps its own draw: delay = due − pushed, no waiting behind others
    assert all(r.delay_s == pytest.approx(r.due_s - r.item * 0.001) for r in released)


# ---- loss ----------------------------------------------------------------------------------------


def test_loss_rate_and_dropped_counter() -> None:
    n, p = 20_000, 0.3
    line: DelayLine[int] = DelayLine(FixedDelay(0.05), loss=p, rng=np.random.default_rng(11))
    dues = _push_many(line, n, 0.001)
    lost = sum(d is None for d in dues)
    assert line.dropped == lost
    assert lost == pytest.approx(n * p, abs=4 * math.sqrt(n * p * (1 - p)))
    assert len(line) == n - lost
    kept = [r.item for r in line.pop_due(math.inf)]
    assert kept == [k for k, d in enumerate(dues) if d is not None]


def test_no_loss_draws_no_random_number() -> None:
    line: DelayLine[int] = DelayLine(FixedDelay(0.0))
    _push_many(line, 100, 0.01)
    assert line.dropped == 0 and len(line) == 100


@pytest.mark.parametrize("bad", [-0.1, 1.0, 1.5, math.nan])
def test_loss_must_be_a_probability_below_one(bad: float) -> None:
    with pytest.raises(ValueError, match="loss"):
        DelayLine(FixedDelay(0.0), loss=bad)


# ---- trace ---------------------------------------------------------------------------------------


def test_trace_holds_each_delay_until_the_next_time() -> None:
    trace = TraceDelay((0.0, 1.0, 2.0), (0.1, 0.3, 0.2))
    assert trace.delay_at(0.0) == 0.1
    assert trace.delay_at(0.999) == 0.1
    assert trace.delay_at(1.0) == 0.3
    assert trace.delay_at(1.5) == 0.3
    assert trace.delay_at(2.0) == 0.2
    assert trace.delay_at(1e6) == 0.2
    assert trace.delay_at(-5.0) == 0.1  # before the trace starts: its first delay
    assert trace.nominal_s == pytest.approx(0.2)
    assert [trace.nominal_at_s(t) for t in (0.0, 1.5, 1e6)] == [0.1, 0.3, 0.2]  # the row, not the mean


def test_trace_time_is_measured_from_the_line_origin() -> None:
    line: DelayLine[str] = DelayLine(TraceDelay((0.0, 1.0), (0.1, 0.4)), origin_s=100.0)
    assert line.push("a", 100.5) == pytest.approx(100.6)
    assert line.push("b", 101.0) == pytest.approx(101.4)
    assert [r.delay_s for r in line.pop_due(200.0)] == pytest.approx([0.1, 0.4])


@pytest.mark.parametrize(
    ("times", "delays", "match"),
    [
        ((), (), "non-empty"),
        ((0.0, 1.0), (0.1,), "equal"),
        ((0.0, 1.0, 1.0), (0.1, 0.1, 0.1), "increase"),
        ((0.0, 2.0, 1.0), (0.1, 0.1, 0.1), "increase"),
        ((0.0, 1.0), (0.1, -0.1), r"\[0, 60\]"),
        ((0.0, 1.0), (0.1, 61.0), r"\[0, 60\]"),
        ((0.0, math.nan), (0.1, 0.1), "finite"),
        ((0.0, 1.0), (0.1, math.inf), "finite"),
    ],
)
def test_trace_validation(times: tuple, delays: tuple, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        TraceDelay(times, delays)


def _write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "trace.csv"
    path.write_text(text)
    return path


def test_trace_from_csv(tmp_path: Path) -> None:
    path = _write(tmp_path, "time_s,delay_s,note\n0,0.05,a\n2.5,0.25,b\n\n4,0,c\n")
    trace = TraceDelay.from_csv(path)
    assert trace.times_s == (0.0, 2.5, 4.0)
    assert trace.delays_s == (0.05, 0.25, 0.0)
    assert trace.delay_at(3.0) == 0.25
    assert TraceDelay.from_csv(str(path)) == trace


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("time_s,delay\n0,0.1\n", "time_s,delay_s"),
        ("", "time_s,delay_s"),
        ("time_s,delay_s\n0,0.1\n1,fast\n", "line 3: .*'fast'"),
        ("time_s,delay_s\n0,0.1\n1\n", "line 3: .*None"),
        ("time_s,delay_s\n0,0.1\n1,0.2\n1,0.3\n", "increase"),
        ("time_s,delay_s\n0,0.1\n1,-0.2\n", r"\[0, 60\]"),
        ("time_s,delay_s\n", "non-empty"),
    ],
)
def test_trace_from_csv_errors_name_the_file(tmp_path: Path, text: str, match: str) -> None:
    path = _write(tmp_path, text)
    with pytest.raises(ValueError, match=match) as info:
        TraceDelay.from_csv(path)
    assert str(info.value).startswith(f"{path}: ")
    assert str(info.value).count(str(path)) == 1


def test_trace_from_missing_file(tmp_path: Path) -> None:
    path = tmp_path / "nope.csv"
    with pytest.raises(ValueError, match="cannot read") as info:
        TraceDelay.from_csv(path)
    assert str(path) in str(info.value)


def test_released_delay_is_due_minus_pushed() -> None:
    assert Released("x", pushed_s=1.0, due_s=1.5).delay_s == 0.5


def test_trace_nominal_delay_is_weighted_by_how_long_each_delay_holds() -> None:
    # 0.1 s for 1 s, then 0.7 s for 9 s; the last row counts for the median spacing (5 s)
    trace = TraceDelay((0.0, 1.0, 10.0), (0.1, 0.7, 0.4))
    assert trace.nominal_s == pytest.approx((0.1 * 1 + 0.7 * 9 + 0.4 * 5) / 15)
