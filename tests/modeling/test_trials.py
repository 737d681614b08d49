"""The trials table: written and read back, and every bad table refused with its file and reason."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

from modeling.trials import TRIAL_COLUMNS, TrialsTableError, format_rows, read_trials, write_trials


def _row(trial: int, **extra: object) -> dict[str, object]:
    values = dict.fromkeys(TRIAL_COLUMNS[4:], 1.5) | {"clutches": 2}
    return {"user": "u1", "trial": trial, "latency_s": 0.25, "scale": 0.4} | values | extra


def test_round_trip_keeps_columns_order_extras_and_numpy_floats(tmp_path: Path) -> None:
    path = tmp_path / "t.csv"
    write_trials([_row(0, rtt_measured_s=np.float64(0.251)), _row(1, force_penalty=3.0)], path)
    frame = read_trials(path)
    assert list(frame.columns) == [*TRIAL_COLUMNS, "rtt_measured_s", "force_penalty"]
    assert frame["rtt_measured_s"][0] == 0.251 and frame["clutches"].tolist() == [2, 2]
    assert "np.float64" not in path.read_text()


def test_a_row_missing_a_column_is_refused_and_nothing_is_written(tmp_path: Path) -> None:
    path = tmp_path / "t.csv"
    row = _row(0)
    del row["osd"]
    with pytest.raises(TrialsTableError, match="missing columns \\['osd'\\]"):
        write_trials([row], path)
    assert not path.exists()


@pytest.mark.parametrize(
    ("text", "reason"),
    [
        ("user,trial\nu,1\n", "missing columns"),
        (",".join(TRIAL_COLUMNS) + "\n", "no rows"),
        (",".join(TRIAL_COLUMNS) + "\nu,0,0.25,0.4,1,abc,1,1,1,1,0\n", "column 'throughput' has non-numeric"),
        (",".join(TRIAL_COLUMNS) + "\nu,0,0.25,0.4,1,inf,1,1,1,1,0\n", "non-finite values in row(s) 2"),
    ],
)
def test_bad_tables_name_the_file_and_the_reason(tmp_path: Path, text: str, reason: str) -> None:
    path = tmp_path / "bad.csv"
    path.write_text(text)
    with pytest.raises(TrialsTableError) as info:
        read_trials(path)
    assert str(path) in str(info.value) and reason in str(info.value)


def test_non_finite_values_are_written_as_empty_cells() -> None:
    assert format_rows([_row(0, osd=float("nan"))]).splitlines()[1].split(",")[7] == ""


def test_a_written_table_gets_the_usual_file_mode(tmp_path):
    umask = os.umask(0o022)
    try:
        write_trials([], tmp_path / "t.csv")
    finally:
        os.umask(umask)
    assert (tmp_path / "t.csv").stat().st_mode & 0o777 == 0o644  # readable by the lab, as any new file
