"""The ``scripted`` leader: plays a trajectory file at its own pace, ignoring feedback."""

from __future__ import annotations

import csv

import numpy as np

from robots.base import DeviceSample, LeaderDevice
from robots.scripted.config import ScriptedConfig


def read_trajectory(config: ScriptedConfig) -> dict[str, np.ndarray]:
    """The trajectory's columns; a clear ValueError naming the file and line on bad input."""
    path = config.path
    try:
        with path.open(newline="") as handle:
            reader = csv.DictReader(handle)
            columns = set(reader.fieldnames or ())
            if not {"t_s", "x", "y"} <= columns:
                raise ValueError(
                    f"{path}: need columns t_s,x,y (optional z, clutch, click), got {sorted(columns)}"
                )
            rows = list(reader)
    except OSError as exc:
        raise ValueError(f"{path}: cannot read the trajectory ({exc.strerror})") from None
    if len(rows) < 2:
        raise ValueError(f"{path}: a trajectory needs at least 2 rows, got {len(rows)}")
    out = {}
    for name in ("t_s", "x", "y", "z", "clutch", "click"):
        try:
            out[name] = np.array([float(r[name]) if name in columns else 0.0 for r in rows])
        except (TypeError, ValueError):  # TypeError: a short row leaves the cell None
            raise ValueError(f"{path}: column {name} must be numeric") from None
        if not np.all(np.isfinite(out[name])):
            raise ValueError(f"{path}: column {name} has non-finite values")
        if name in ("clutch", "click") and not np.all(np.isin(out[name], (0.0, 1.0))):
            raise ValueError(f"{path}: column {name} must hold 0 or 1")
    if np.any(np.diff(out["t_s"]) <= 0):
        raise ValueError(f"{path}: t_s must increase strictly")
    return out


class ScriptedDevice(LeaderDevice):
    name = "scripted"
    config_class = ScriptedConfig

    def __init__(self, config: ScriptedConfig) -> None:
        super().__init__(config)
        self.trajectory = read_trajectory(config)
        self._times = self.trajectory["t_s"] - self.trajectory["t_s"][0]
        self._start_s = 0.0
        self._clicks_through_row = np.cumsum(self.trajectory["click"]).astype(int)

    @property
    def rate_hz(self) -> float:
        return self.config.rate_hz

    def reset(self, now_s: float) -> None:
        self._start_s = now_s

    def sample(self, now_s: float) -> DeviceSample | None:
        t = max(now_s - self._start_s, 0.0)  # before the start: the first row (row −1 is the last)
        duration = self._times[-1]
        laps = 0
        if t > duration:
            if not self.config.loop:
                return None
            laps, t = divmod(t, duration)
        row = int(np.searchsorted(self._times, t, side="right")) - 1
        position = tuple(float(np.interp(t, self._times, self.trajectory[axis])) for axis in ("x", "y", "z"))
        clicks = int(laps) * int(self._clicks_through_row[-1]) + int(self._clicks_through_row[row])
        return DeviceSample(position=position, clutch=bool(self.trajectory["clutch"][row]), clicks=clicks)
