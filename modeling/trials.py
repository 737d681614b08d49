"""The trials table: the one format every Telescale tool reads and writes.

CSV, one row per trial, with the columns of ``TRIAL_COLUMNS`` first (2D task lengths in px, 3D in
mm) and any extra columns after them. Reading validates everything once, so later code can trust
the frame; writing is atomic, so an interrupted run never leaves half a table.
"""

from __future__ import annotations

import csv
import io
import math
import os
import secrets
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    import pandas as pd

TRIAL_COLUMNS: tuple[str, ...] = (
    "user",
    "trial",
    "latency_s",
    "scale",
    "movement_time_s",
    "throughput",
    "throughput_nominal",
    "osd",
    "target_error",
    "total_error",
    "clutches",
)
METRIC_COLUMNS: tuple[str, ...] = TRIAL_COLUMNS[4:]


class TrialsTableError(ValueError):
    """A trials table that cannot be used; the message names the file and the reason."""


def format_rows(rows: Iterable[Mapping[str, Any]]) -> str:
    """Render rows as CSV text: the standard columns first, then extra columns in first-seen order."""
    rows = list(rows)
    extras: list[str] = []
    for row in rows:
        extras += [key for key in row if key not in TRIAL_COLUMNS and key not in extras]
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=[*TRIAL_COLUMNS, *extras], lineterminator="\n")
    writer.writeheader()
    for row in rows:
        missing = [c for c in TRIAL_COLUMNS if c not in row]
        if missing:
            raise TrialsTableError(f"trial row is missing columns {missing}: {dict(row)}")
        writer.writerow({key: _format_value(value) for key, value in row.items()})
    return buffer.getvalue()


def write_trials(rows: Iterable[Mapping[str, Any]], path: str | os.PathLike[str]) -> None:
    """Write rows atomically: the file is either the old one or the complete new one."""
    write_text_atomic(Path(path), format_rows(rows))


def write_text_atomic(path: Path, text: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    # not mkstemp, which makes the file private (0600): the table gets the mode any new file gets
    tmp = path.parent / f".{path.name}.{secrets.token_hex(6)}"
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
    try:
        with os.fdopen(fd, "w", newline="") as handle:
            handle.write(text)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def read_trials(path: str | os.PathLike[str]) -> pd.DataFrame:
    """Read and validate a trials table; raises ``TrialsTableError`` naming the file and the problem."""
    import pandas as pd

    path = Path(path)
    try:
        frame = pd.read_csv(path, dtype={"user": str})
    except FileNotFoundError:
        raise TrialsTableError(f"{path}: no such file") from None
    except (pd.errors.ParserError, pd.errors.EmptyDataError, UnicodeDecodeError) as exc:
        raise TrialsTableError(f"{path}: not a readable CSV table ({exc})") from None
    missing = [c for c in TRIAL_COLUMNS if c not in frame.columns]
    if missing:
        raise TrialsTableError(f"{path}: missing columns {missing} (need {', '.join(TRIAL_COLUMNS)})")
    if frame.empty:
        raise TrialsTableError(f"{path}: the table has no rows")
    if frame["user"].isna().any():
        raise TrialsTableError(f"{path}: empty user in row(s) {_rows(frame['user'].isna())}")
    for column in TRIAL_COLUMNS[1:]:
        values = pd.to_numeric(frame[column], errors="coerce")
        bad = values.isna() | ~values.map(lambda v: math.isfinite(v) if v == v else False)
        if bad.any():
            raise TrialsTableError(
                f"{path}: column {column!r} has non-numeric or non-finite values in row(s) {_rows(bad)}"
            )
        frame[column] = values.astype(float)
    frame["trial"] = frame["trial"].astype(int)
    frame["clutches"] = frame["clutches"].astype(int)
    return frame


def _rows(mask: pd.Series) -> str:
    # CSV line numbers: header is line 1, so data row i is line i + 2
    lines = [str(i + 2) for i in mask[mask].index[:5]]
    return ", ".join(lines) + (" …" if mask.sum() > 5 else "") + " (CSV line numbers)"


def _format_value(value: Any) -> Any:
    if isinstance(value, float):  # np.float64 too: repr(float(...)) keeps it a plain number
        return repr(float(value)) if math.isfinite(value) else ""
    return value
