"""Importing the MotionScaling raw trials, checked against the authors' published metric tables."""

from __future__ import annotations

import argparse
import logging
import re
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from modeling.metrics import SIMPSON_RULES
from modeling.motionscaling import import_to_csv, import_user, read_raw_trial
from modeling.trials import TRIAL_COLUMNS, TrialsTableError, read_trials
from teleop_core.cli import UserError, dataset

# CI clones the repository with shared/ beside it, as /work/main and /work/shared.
DATA = Path(__file__).resolve().parents[2] / ".." / "shared" / "data" / "motionscaling" / "2d"
needs_data = pytest.mark.skipif(not DATA.is_dir(), reason=f"MotionScaling data not found at {DATA}")
RAW_FILES = sorted(DATA.glob("*/l*.csv"))

# The SciPy generation behind each published table (README "Metrics in metric_df.csv").
PUBLISHED = [
    ("xiao", "metric_df.csv", "avg"),
    ("colin", "metric_df.csv", "cartwright"),
    ("sujaan", "metric_df.csv", "avg"),
    ("shreya", "metric_df.csv", "avg"),
    ("xiao", "metric_df.alt_e3427244.csv", "cartwright"),
]
# published column → ours
COLUMNS = {
    "throughput": "throughput",
    "avg_movement_time": "movement_time_s",
    "avg_target_error": "target_error",
    "avg_osd": "osd",
    "num_clutches": "clutches",
    "effective_width": "effective_width",
    "effective_distance": "effective_distance",
    "effective_difficulty": "effective_difficulty",
    "target_error_rate": "target_error_rate",
    "avg_movement_speed": "movement_speed",
    "avg_translation_efficiency": "translation_efficiency",
}
# Same formulas on the same float64 data: only summation order differs, ≤ 7e-14 relative (README).
# Observed: ≤ 6.1e-14, and 1.0e-13 for the small OSD (0.76 px) of xiao's alternative table.
# 1e-9 leaves room for other numpy/BLAS builds, yet sits far below every real mistake: the
# wrong Simpson rule is off by ≥ 1.9e-5 (observed), trapezoid OSD by ~5e-3, and the exact
# √(2πe) instead of 4.133 by 7e-5.
RTOL = 1e-9


def _published(table: Path) -> pd.DataFrame:
    return pd.read_csv(table, index_col=0).set_index(["latency", "scale"])


@needs_data
def test_all_thirteen_copied_raw_files_are_checked() -> None:
    assert len(RAW_FILES) == 13
    assert {path.parent.name for path in RAW_FILES} == {user for user, _, _ in PUBLISHED}


@needs_data
@pytest.mark.parametrize(("user", "table", "simpson"), PUBLISHED)
def test_import_reproduces_the_published_metrics(user: str, table: str, simpson: str) -> None:
    rows = import_user(DATA / user, user=user, simpson=simpson)
    published = _published(DATA / user / table)
    assert len(rows) == len(list((DATA / user).glob("l*.csv")))
    for row in rows:
        expected = published.loc[(row["latency_s"], row["scale"])]
        for theirs, ours in COLUMNS.items():
            where = f"{user}/{table} latency {row['latency_s']} scale {row['scale']}: {theirs}"
            np.testing.assert_allclose(row[ours], expected[theirs], rtol=RTOL, atol=0, err_msg=where)
        assert row["clutches"] == expected["num_clutches"]


@needs_data
@pytest.mark.parametrize(("user", "table", "simpson"), PUBLISHED)
def test_the_other_simpson_rule_misses_the_published_osd(user: str, table: str, simpson: str) -> None:
    # Guards the check above: on a trial with an even-length segment the two rules must disagree.
    (other,) = set(SIMPSON_RULES) - {simpson}
    published = _published(DATA / user / table)
    even_cells = 0
    for row in import_user(DATA / user, user=user, simpson=other):
        path = DATA / user / f"l{row['latency_s']}s{row['scale']}.csv"
        click = read_raw_trial(path, path.with_name(f"target_data_{path.name}"))[2]
        if np.any(np.diff(np.flatnonzero(click)) % 2 == 0):
            even_cells += 1
            expected = published.loc[(row["latency_s"], row["scale"]), "avg_osd"]
            assert abs(row["osd"] / expected - 1) > 1e-6, path
    assert even_cells > 0


@needs_data
@pytest.mark.parametrize(
    ("user", "trials"),
    [
        # xiao: no header, CRLF; colin: header line, LF
        ("xiao", {(0.0, 0.7): 4, (0.25, 1.0): 7, (0.0, 1.0): 16, (0.0, 0.4): 19, (0.0, 0.1): 21}),
        ("colin", {(0.0, 0.7): 8, (0.5, 1.0): 13, (0.25, 0.4): 15, (0.0, 0.15): 16, (0.0, 1.0): 19}),
    ],
)
def test_trial_numbers_are_the_run_order_of_tested_params(user: str, trials: dict) -> None:
    rows = import_user(DATA / user, user=user)
    assert [(row["latency_s"], row["scale"]) for row in rows] == list(trials)
    assert [row["trial"] for row in rows] == list(trials.values())
    assert all(list(row)[: len(TRIAL_COLUMNS)] == list(TRIAL_COLUMNS) for row in rows)
    assert {row["user"] for row in rows} == {user}
    assert all(row["total_error"] == row["osd"] + row["target_error"] for row in rows)


_RAW_HEADER = "time,ins_x,ins_y,click,clutch"
_RAW_ROWS = ["0.0,0,0,True,True", "0.1,50,0,False,True", "0.2,103,1,True,True", "0.3,100,50,False,False"]
_RAW_ROWS += ["0.4,98,104,True,True"]  # end points off-centre, so We > 0
_TARGETS = ",0,1\n0,0,0\n1,100,0\n2,100,100\n"


def _write_trial(folder: Path, name: str = "l0.0s1.0.csv", lines: list[str] | None = None) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / name
    path.write_text("\n".join(lines or [_RAW_HEADER, *_RAW_ROWS]) + "\n")
    path.with_name(f"target_data_{name}").write_text(_TARGETS)
    return path


@pytest.mark.parametrize(
    ("tested_params", "trials"),
    [
        # listed cells first (header and repeat skipped), then the rest in (latency, scale) order
        ("latency,scaling_factor\r\n0.5,0.2\r\n0.5,0.2\r\n", [(0.5, 0.2, 0), (0.0, 1.0, 1), (0.25, 0.4, 2)]),
        (None, [(0.0, 1.0, 0), (0.25, 0.4, 1), (0.5, 0.2, 2)]),
    ],
)
def test_cells_missing_from_tested_params_follow_in_sorted_order(
    tmp_path: Path, tested_params: str | None, trials: list[tuple[float, float, int]]
) -> None:
    for name in ("l0.0s1.0.csv", "l0.5s0.2.csv", "l0.25s0.4.csv"):
        _write_trial(tmp_path, name)
    if tested_params is not None:
        (tmp_path / "tested_params.csv").write_bytes(tested_params.encode())
    rows = import_user(tmp_path, user="u")
    assert [(row["latency_s"], row["scale"], row["trial"]) for row in rows] == trials


@pytest.mark.parametrize(
    ("lines", "reason"),
    [
        (["time,ins_x,ins_y,click", "0.0,0,0,True"], "missing columns ['clutch']"),
        ([_RAW_HEADER, _RAW_ROWS[0], "0.1,abc,0,False,True", *_RAW_ROWS[2:]], "non-numeric values"),
        (
            [_RAW_HEADER, _RAW_ROWS[0], "0.1,50,0,maybe,True", *_RAW_ROWS[2:]],
            "'click' must hold only True/False",
        ),
        ([_RAW_HEADER, *_RAW_ROWS[:2]], "expected at least 2 click rows (one movement), got 1"),
        ([""], "not a readable CSV table"),
    ],
)
def test_malformed_raw_file_is_named_with_the_reason(tmp_path: Path, lines: list[str], reason: str) -> None:
    path = _write_trial(tmp_path, lines=lines)
    with pytest.raises(TrialsTableError, match=f"^{re.escape(str(path))}: .*{re.escape(reason)}"):
        import_user(tmp_path, user="u")


def test_non_numeric_values_give_the_csv_line(tmp_path: Path) -> None:
    path = _write_trial(tmp_path, lines=[_RAW_HEADER, _RAW_ROWS[0], "0.1,abc,0,False,True", *_RAW_ROWS[2:]])
    with pytest.raises(TrialsTableError, match=re.escape("on line(s) [3]")):
        read_raw_trial(path, path.with_name(f"target_data_{path.name}"))


def test_folder_problems_are_named(tmp_path: Path) -> None:
    with pytest.raises(TrialsTableError, match=f"{re.escape(str(tmp_path / 'absent'))}: no such folder"):
        import_user(tmp_path / "absent", user="u")
    (tmp_path / "tested_params.csv").write_text("0.0,1.0\n")
    with pytest.raises(TrialsTableError, match="no raw trial files"):
        import_user(tmp_path, user="u")
    raw = _write_trial(tmp_path)
    raw.with_name(f"target_data_{raw.name}").unlink()
    with pytest.raises(
        TrialsTableError, match=f"{re.escape(str(raw))}: its target file target_data_l0.0s1.0"
    ):
        import_user(tmp_path, user="u")


def test_bad_target_file_is_named(tmp_path: Path) -> None:
    raw = _write_trial(tmp_path)
    target = raw.with_name(f"target_data_{raw.name}")
    target.write_text("x,y\n0,0\n")
    with pytest.raises(TrialsTableError, match=f"{re.escape(str(target))}: expected columns '0'"):
        import_user(tmp_path, user="u")


def test_import_to_csv_round_trips_through_read_trials(tmp_path: Path) -> None:
    _write_trial(tmp_path / "user")
    rows = import_user(tmp_path / "user", user="u")
    assert import_to_csv(tmp_path / "user", user="u", out=tmp_path / "out" / "t.csv") == 1
    frame = read_trials(tmp_path / "out" / "t.csv")
    assert frame.to_dict("records") == rows  # float repr round-trips exactly


def _cli(argv: list[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="telescale")
    registry = dataset.register(
        parser.add_subparsers(dest="command"), argparse.ArgumentParser(add_help=False)
    )
    assert list(registry) == ["import"]
    return parser.parse_args(argv)


@needs_data
def test_cli_import_writes_a_trials_table(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    out = tmp_path / "xiao.csv"
    argv = ["import", "motionscaling", str(DATA / "xiao"), "--user", "xiao", "--out", str(out)]
    args = _cli([*argv, "--simpson", "avg"])  # the rule of xiao's metric_df.csv
    with caplog.at_level(logging.INFO, logger=dataset.__name__):
        assert args.handler(args) == 0
    frame = read_trials(out)
    published = _published(DATA / "xiao" / "metric_df.csv")
    expected = published.loc[list(zip(frame["latency_s"], frame["scale"], strict=True)), "avg_osd"]
    np.testing.assert_allclose(frame["osd"], expected, rtol=RTOL)
    assert list(frame["trial"]) == [4, 7, 16, 19, 21]
    assert caplog.messages == [f"wrote 5 trials of user xiao to {out}"]


def test_cli_turns_import_problems_into_a_user_error(tmp_path: Path) -> None:
    args = _cli(["import", "motionscaling", str(tmp_path / "absent"), "--user", "u", "--out", "t.csv"])
    with pytest.raises(UserError, match="absent: no such folder"):
        args.handler(args)


def test_cli_offers_exactly_the_metric_simpson_rules() -> None:
    args = _cli(["import", "motionscaling", "folder", "--user", "u", "--out", "t.csv", "--simpson", "avg"])
    assert args.simpson == "avg"
    assert dataset._SIMPSON_RULES == SIMPSON_RULES
