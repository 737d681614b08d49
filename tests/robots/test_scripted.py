"""The scripted leader: a trajectory file played on an injected clock."""

from __future__ import annotations

import itertools
from pathlib import Path

import pytest

from robots.scripted.config import ScriptedConfig
from robots.scripted.device import ScriptedDevice, read_trajectory

TRAJECTORY = """t_s,x,y,z,clutch,click
10,0,0,0,0,1
11,10,20,0,1,0
13,10,20,4,0,1
14,0,0,0,0,1
"""


def _device(tmp_path: Path, text: str = TRAJECTORY, **options: object) -> ScriptedDevice:
    path = tmp_path / "trajectory.csv"
    path.write_text(text)
    device = ScriptedDevice(ScriptedConfig(path=path, **options))  # type: ignore[arg-type]
    device.reset(100.0)
    return device


def test_positions_are_interpolated_from_the_first_row_time(tmp_path: Path) -> None:
    device = _device(tmp_path)
    assert device.sample(100.0).position == (0.0, 0.0, 0.0)  # type: ignore[union-attr]
    assert device.sample(100.5).position == (5.0, 10.0, 0.0)  # type: ignore[union-attr]
    assert device.sample(101.0).position == (10.0, 20.0, 0.0)  # type: ignore[union-attr]
    assert device.sample(102.0).position == (10.0, 20.0, 2.0)  # type: ignore[union-attr]
    assert device.sample(103.75).position == pytest.approx((2.5, 5.0, 1.0))  # type: ignore[union-attr]


def test_clutch_holds_from_its_row_until_the_next(tmp_path: Path) -> None:
    device = _device(tmp_path)
    got = [device.sample(100.0 + t).clutch for t in (0.0, 0.999, 1.0, 2.0, 2.999, 3.0, 3.5)]  # type: ignore[union-attr]
    assert got == [False, False, True, True, True, False, False]


def test_clicks_count_up_as_playback_passes_each_row(tmp_path: Path) -> None:
    device = _device(tmp_path)
    got = [device.sample(100.0 + t).clicks for t in (0.0, 1.0, 2.999, 3.0, 3.999, 4.0)]  # type: ignore[union-attr]
    assert got == [1, 1, 1, 2, 2, 3]


def test_the_end_returns_none_without_loop(tmp_path: Path) -> None:
    device = _device(tmp_path)
    last = device.sample(104.0)
    assert last is not None and last.position == (0.0, 0.0, 0.0) and last.clicks == 3
    assert device.sample(104.001) is None
    assert device.sample(1000.0) is None


def test_loop_starts_again_and_keeps_counting_clicks(tmp_path: Path) -> None:
    device = _device(tmp_path, loop=True)
    lap = device.sample(104.5)  # 0.5 s into the second lap
    assert lap is not None
    assert lap.position == (5.0, 10.0, 0.0)
    assert lap.clicks == 3 + 1  # every click of lap one, plus row 0 of lap two
    assert device.sample(100.0 + 2 * 4 + 3.0).clicks == 2 * 3 + 2  # type: ignore[union-attr]
    assert device.sample(100.0 + 2 * 4 + 1.5).clutch  # type: ignore[union-attr]


def test_clicks_never_decrease_over_many_laps(tmp_path: Path) -> None:
    device = _device(tmp_path, loop=True)
    counts = [device.sample(100.0 + 0.05 * k).clicks for k in range(1000)]  # type: ignore[union-attr]
    assert all(b >= a for a, b in itertools.pairwise(counts))
    assert counts[-1] == 3 * 12 + 1  # 49.95 s: 12 laps of 4 s, then 1.95 s into the 13th (row 0)


def test_reset_restarts_playback(tmp_path: Path) -> None:
    device = _device(tmp_path)
    device.reset(500.0)
    assert device.sample(500.5).position == (5.0, 10.0, 0.0)  # type: ignore[union-attr]
    assert device.sample(504.5) is None


def test_before_the_start_it_holds_the_first_row(tmp_path: Path) -> None:
    device = _device(tmp_path)
    early = device.sample(99.0)
    assert early is not None
    assert early.position == (0.0, 0.0, 0.0)
    assert not early.clutch  # the first row's clutch, not the last row's
    assert early.clicks == 1


def test_optional_columns_default_to_zero(tmp_path: Path) -> None:
    device = _device(tmp_path, "x,y,t_s\n1,2,0\n3,4,1\n")
    sample = device.sample(100.5)
    assert sample is not None
    assert sample.position == (2.0, 3.0, 0.0) and not sample.clutch and sample.clicks == 0
    assert sample.orientation is None and sample.grip == 0.0


def test_rate_and_name(tmp_path: Path) -> None:
    device = _device(tmp_path, rate_hz=60.0)
    assert device.rate_hz == 60.0
    assert str(device) == "scripted ScriptedDevice"


def test_read_trajectory_columns(tmp_path: Path) -> None:
    path = tmp_path / "t.csv"
    path.write_text(TRAJECTORY)
    columns = read_trajectory(ScriptedConfig(path=path))
    assert set(columns) == {"t_s", "x", "y", "z", "clutch", "click"}
    assert columns["t_s"].tolist() == [10.0, 11.0, 13.0, 14.0]
    assert columns["click"].tolist() == [1.0, 0.0, 1.0, 1.0]


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("t_s,x\n0,1\n1,2\n", r"need columns t_s,x,y .*got \['t_s', 'x'\]"),
        ("", "need columns t_s,x,y"),
        ("t_s,x,y\n0,0,0\n", "at least 2 rows, got 1"),
        ("t_s,x,y\n0,0,0\n1,left,0\n", "column x must be numeric"),
        ("t_s,x,y\n0,0,0\n1,0,\n", "column y must be numeric"),
        ("t_s,x,y\n0,0,0\n1,0\n", "column y must be numeric"),
        ("t_s,x,y\n0,0,0\n1,inf,0\n", "column x has non-finite values"),
        ("t_s,x,y\n0,0,0\nnan,0,0\n", "column t_s has non-finite values"),
        ("t_s,x,y\n0,0,0\n0,1,0\n", "t_s must increase strictly"),
        ("t_s,x,y\n0,0,0\n2,1,0\n1,1,0\n", "t_s must increase strictly"),
    ],
)
def test_bad_files_name_the_file(tmp_path: Path, text: str, match: str) -> None:
    path = tmp_path / "bad.csv"
    path.write_text(text)
    with pytest.raises(ValueError, match=match) as info:
        ScriptedDevice(ScriptedConfig(path=path))
    assert str(info.value).startswith(f"{path}: ")


def test_missing_file(tmp_path: Path) -> None:
    path = tmp_path / "absent.csv"
    with pytest.raises(ValueError, match="cannot read the trajectory"):
        ScriptedDevice(ScriptedConfig(path=path))


@pytest.mark.parametrize("bad", [0.5, 5001.0])
def test_rate_validation(bad: float) -> None:
    with pytest.raises(ValueError, match="rate_hz"):
        ScriptedConfig(rate_hz=bad)
