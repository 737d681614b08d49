"""Import the MotionScaling study's raw 2-D trials (Lim et al.) into the trials table.

A user folder holds one raw log ``l<latency>s<scale>.csv`` per tested cell, its target centres
``target_data_l<latency>s<scale>.csv`` and ``tested_params.csv`` (the order the cells were run).
The format is described in ``shared/data/motionscaling/README.md``. Every problem raises
``TrialsTableError`` naming the file and the reason.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pandas as pd

from modeling.metrics import SimpsonRule, trial_metrics
from modeling.trials import TrialsTableError, write_trials

RAW_COLUMNS: tuple[str, ...] = ("time", "ins_x", "ins_y", "click", "clutch")
_RAW_NAME = re.compile(r"l(?P<latency>\d+(?:\.\d+)?)s(?P<scale>\d+(?:\.\d+)?)\.csv")

Cell = tuple[float, float]  # (latency_s, scale)


def read_raw_trial(
    csv_path: Path, target_csv_path: Path
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(time_s (N,), position_px (N, 2), click (N,), clutch (N,), targets_px (K, 2)) of one trial."""
    raw = _read_csv(csv_path)
    missing = [c for c in RAW_COLUMNS if c not in raw.columns]
    if missing:
        raise TrialsTableError(f"{csv_path}: missing columns {missing} (need {', '.join(RAW_COLUMNS)})")
    numbers = _numeric(csv_path, raw, ["time", "ins_x", "ins_y"])
    for flag in ("click", "clutch"):
        # pandas only gives a bool column when every cell is True or False
        if raw[flag].dtype != bool:
            raise TrialsTableError(f"{csv_path}: column {flag!r} must hold only True/False")

    targets = _read_csv(target_csv_path, index_col=0)
    if list(targets.columns) != ["0", "1"] or list(targets.index) != list(range(len(targets))):
        raise TrialsTableError(
            f"{target_csv_path}: expected columns '0' (x), '1' (y) and row index 0..K-1, "
            f"got columns {list(targets.columns)} and index {list(targets.index)}"
        )
    return (
        numbers[:, 0],
        numbers[:, 1:],
        raw["click"].to_numpy(),
        raw["clutch"].to_numpy(),
        _numeric(target_csv_path, targets, ["0", "1"]),
    )


def import_user(folder: Path, *, user: str, simpson: SimpsonRule = "cartwright") -> list[dict]:
    """One trials-table row per raw trial file in ``folder``, ordered by ``trial``.

    ``trial`` is the run order: the cell's row in ``tested_params.csv`` (0-based, header and
    repeats skipped), so it keeps its meaning when only some raw files are present. Cells not
    listed there follow, numbered in (latency, scale) order from the number of listed cells.
    ``simpson`` must match the SciPy generation that produced the user's published tables (README:
    colin, yutong, jason "cartwright"; xiao, sujaan, shreya "avg").
    """
    folder = Path(folder)
    if not user.strip():
        raise TrialsTableError(f"{folder}: the user name must not be empty")
    if not folder.is_dir():
        raise TrialsTableError(f"{folder}: no such folder")
    raw_files = {_cell(path): path for path in folder.iterdir() if _RAW_NAME.fullmatch(path.name)}
    if not raw_files:
        raise TrialsTableError(f"{folder}: no raw trial files l<latency>s<scale>.csv")

    run_order = _tested_cells(folder / "tested_params.csv")
    unlisted = sorted(cell for cell in raw_files if cell not in run_order)
    trial_of = run_order | {cell: len(run_order) + i for i, cell in enumerate(unlisted)}

    rows = []
    for cell, path in raw_files.items():
        target_path = path.with_name(f"target_data_{path.name}")
        if not target_path.is_file():
            raise TrialsTableError(f"{path}: its target file {target_path.name} is missing")
        try:
            metrics = trial_metrics(*read_raw_trial(path, target_path), simpson=simpson)
        except ValueError as exc:
            raise TrialsTableError(f"{path}: {exc}") from None
        latency_s, scale = cell
        rows.append(
            {"user": user, "trial": trial_of[cell], "latency_s": latency_s, "scale": scale} | metrics.as_row()
        )
    return sorted(rows, key=lambda row: row["trial"])


def import_to_csv(folder: Path, *, user: str, out: Path, simpson: SimpsonRule = "cartwright") -> int:
    """Import a user folder and write it atomically as a trials table; returns the row count."""
    rows = import_user(folder, user=user, simpson=simpson)
    write_trials(rows, out)
    return len(rows)


def _cell(raw_path: Path) -> Cell:
    match = _RAW_NAME.fullmatch(raw_path.name)
    return float(match["latency"]), float(match["scale"])


def _tested_cells(path: Path) -> dict[Cell, int]:
    """Cell → its 0-based run position; empty if the file is absent."""
    if not path.is_file():
        return {}
    order: dict[Cell, int] = {}
    # Some copies have a header ("latency,scaling_factor,…"), some none; some use CRLF.
    for line in path.read_text().splitlines():
        fields = line.split(",")
        try:
            cell = (float(fields[0]), float(fields[1]))
        except (ValueError, IndexError):
            continue
        order.setdefault(cell, len(order))
    return order


def _read_csv(path: Path, **options: object) -> pd.DataFrame:
    try:
        return pd.read_csv(path, **options)
    except FileNotFoundError:
        raise TrialsTableError(f"{path}: no such file") from None
    except (pd.errors.ParserError, pd.errors.EmptyDataError, UnicodeDecodeError) as exc:
        raise TrialsTableError(f"{path}: not a readable CSV table ({exc})") from None


def _numeric(path: Path, frame: pd.DataFrame, columns: list[str]) -> np.ndarray:
    values = frame[columns].apply(pd.to_numeric, errors="coerce")
    bad = values.isna().any(axis=1).to_numpy()
    if bad.any():
        lines = (np.flatnonzero(bad) + 2)[:5].tolist()  # CSV line numbers: the header is line 1
        raise TrialsTableError(f"{path}: non-numeric values in columns {columns} on line(s) {lines}")
    return values.to_numpy(dtype=float)
