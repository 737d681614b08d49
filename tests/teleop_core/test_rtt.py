"""The RTT filter: an exponentially weighted mean over echoes on one clock."""

from __future__ import annotations

import math

import pytest

from teleop_core.rtt import RttFilter


def test_first_sample_sets_the_estimate() -> None:
    rtt = RttFilter(time_constant_s=0.5)
    assert rtt.last_s is None and rtt.filtered_s is None
    assert rtt.add(sent_s=10.0, now_s=10.25) == 0.25
    assert rtt.last_s == 0.25 and rtt.filtered_s == 0.25


def test_step_response_follows_the_time_constant() -> None:
    tau = 0.5
    rtt = RttFilter(time_constant_s=tau)
    rtt.add(sent_s=0.0, now_s=0.1)  # 0.1 s
    now_s = 0.1
    # from here on every echo says 0.3 s; after t seconds the estimate is 0.3 − 0.2·exp(−t/τ),
    # whatever the spacing of the echoes
    for dt_s in (0.01, 0.05, 0.2, 0.003, 0.137, 0.1):
        now_s += dt_s
        rtt.add(sent_s=now_s - 0.3, now_s=now_s)
        assert rtt.filtered_s == pytest.approx(0.3 - 0.2 * math.exp(-(now_s - 0.1) / tau), rel=1e-9)
        assert rtt.last_s == pytest.approx(0.3)


def test_one_outlier_moves_the_estimate_by_its_weight() -> None:
    rtt = RttFilter(time_constant_s=1.0)
    for k in range(5):
        rtt.add(sent_s=k - 0.2, now_s=float(k))
    assert rtt.filtered_s == pytest.approx(0.2)
    rtt.add(sent_s=5.0 - 2.2, now_s=5.0)  # one 2.2 s echo, one time constant after the last
    assert rtt.last_s == pytest.approx(2.2)
    assert rtt.filtered_s == pytest.approx(0.2 + (1 - math.exp(-1.0)) * 2.0)


def test_zero_rtt_is_allowed() -> None:
    rtt = RttFilter()
    assert rtt.add(sent_s=3.0, now_s=3.0) == 0.0


@pytest.mark.parametrize(
    ("sent_s", "now_s"), [(1.0, 0.999), (0.0, math.nan), (math.inf, 1.0), (-math.inf, 1.0)]
)
def test_skips_echoes_from_the_future_and_non_finite(sent_s: float, now_s: float) -> None:
    rtt = RttFilter()
    rtt.add(sent_s=0.0, now_s=0.1)
    assert rtt.add(sent_s=sent_s, now_s=now_s) is None
    assert rtt.filtered_s == pytest.approx(0.1) and rtt.last_s == pytest.approx(0.1)
    assert rtt.skipped == 1


def test_a_hold_longer_than_the_round_trip_is_skipped_not_raised() -> None:
    rtt = RttFilter()
    assert rtt.add(sent_s=1.0, now_s=1.2, held_s=5.0) is None and rtt.filtered_s is None


@pytest.mark.parametrize("bad", [0.0, -1.0, math.nan])
def test_time_constant_must_be_positive(bad: float) -> None:
    with pytest.raises(ValueError, match="time_constant_s"):
        RttFilter(time_constant_s=bad)
