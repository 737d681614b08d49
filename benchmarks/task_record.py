"""The target tasks' cost in the control loop; prints a table and writes benchmarks/results/task_record.json.

    .venv/bin/python benchmarks/task_record.py

1. ``ReachTask.record`` per call (the PSM backend calls it every 1 kHz cycle with the measured
   tool tip as a numpy array and the board force), budget 5 µs (0.5 % of a cycle);
2. ``FittsTask.record`` per call (tuple positions, as the cursor2d backend passes them), same budget;
3. the ReachTask call that ends a 30 s trial at 1 kHz (30 000 log rows), which runs in the control
   cycle under the runner's lock: only a snapshot of the trial and the next trial's targets, budget
   0.2 ms (a fifth of a cycle);
4. that trial's metrics (the log read back, every metric and the force penalty), computed when the
   runner reads them after releasing its lock, budget 20 ms (once per trial; commands are applied
   meanwhile).

Per-call figures are the best of 5 runs of 30 000 calls; the trial end is the best of 5 trials.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from common import report_budgets

from robots.cursor2d.config import Cursor2DConfig
from robots.cursor2d.task import FittsTask
from robots.psm.scene import TaskScene
from robots.psm.task import ReachTask, ReachTaskConfig

RESULTS = Path(__file__).resolve().parent / "results" / "task_record.json"
ROWS = 30_000  # a 30 s trial at 1 kHz
REPEATS = 5


def _reach_trial(task: ReachTask, rng: np.random.Generator) -> Callable[[], None]:
    """Records a whole trial into ``task`` but its last click, which the returned call makes."""
    tip_m = np.array(task.targets[0])
    clicks_at = set(np.linspace(0, ROWS - 1, task.config.n_targets).astype(int))
    for row in range(ROWS - 1):
        tip_m += rng.normal(0, 1e-4, 3)  # a wandering tip, so every metric has work to do
        task.record(
            row * 1e-3, tip_m, engaged=True, clicks=int(row in clicks_at), scale=0.4, contact_force_n=0.5
        )
    return lambda: task.record(ROWS * 1e-3, tip_m, engaged=True, clicks=1, scale=0.4, contact_force_n=0.5)


def reach_record_us() -> float:
    best_s = np.inf
    tip_m = np.array([0.01, 0.02, -0.16])  # one buffer, updated in place, as a backend's state
    for _ in range(REPEATS):
        task = ReachTask(ReachTaskConfig(), TaskScene())
        task.record(0.0, tip_m, engaged=True, clicks=1, scale=0.4, contact_force_n=0.0)
        start = time.perf_counter()
        for row in range(1, ROWS):
            task.record(row * 1e-3, tip_m, engaged=True, clicks=0, scale=0.4, contact_force_n=0.5)
        best_s = min(best_s, time.perf_counter() - start)
    return best_s / (ROWS - 1) * 1e6


def fitts_record_us() -> float:
    best_s = np.inf
    positions = [(1280.0 + 0.01 * row, 540.0, 0.0) for row in range(ROWS)]
    for _ in range(REPEATS):
        task = FittsTask(Cursor2DConfig())
        task.record(0.0, positions[0], engaged=True, clicks=1, scale=0.4)
        start = time.perf_counter()
        for row in range(1, ROWS):
            task.record(row * 1e-3, positions[row], engaged=True, clicks=0, scale=0.4)
        best_s = min(best_s, time.perf_counter() - start)
    return best_s / (ROWS - 1) * 1e6


def reach_trial_end_ms() -> tuple[float, float]:
    """The trial-ending call (in the lock) and the metrics read afterwards (off it), in ms."""
    rng = np.random.default_rng(0)
    best_end_s = best_metrics_s = np.inf
    for _ in range(REPEATS):
        task = ReachTask(ReachTaskConfig(), TaskScene())
        last_click = _reach_trial(task, rng)
        start = time.perf_counter()
        last_click()
        events = task.take_events()
        ended = time.perf_counter()
        (end,) = [event for event in events if event.kind == "trial_end"]
        metrics = end.metrics
        best_metrics_s = min(best_metrics_s, time.perf_counter() - ended)
        best_end_s = min(best_end_s, ended - start)
        assert "force_penalty" in metrics
    return best_end_s * 1e3, best_metrics_s * 1e3


def main() -> int:
    end_ms, metrics_ms = reach_trial_end_ms()
    rows = [
        ("ReachTask.record, per call", reach_record_us(), 5.0, "µs"),
        ("FittsTask.record, per call", fitts_record_us(), 5.0, "µs"),
        (f"ReachTask trial end in the lock, {ROWS} rows", end_ms, 0.2, "ms"),
        (f"ReachTask trial metrics off the lock, {ROWS} rows", metrics_ms, 20.0, "ms"),
    ]
    return report_budgets(rows, RESULTS, name_width=50)


if __name__ == "__main__":
    sys.exit(main())
