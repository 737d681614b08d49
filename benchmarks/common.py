"""What every benchmark script shares: process CPU time, the machine, and how results are written.

Each script prints its own table and writes one JSON file to ``benchmarks/results/``, headed by
the machine it ran on (and, where the script records it, the load average).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
from pathlib import Path
from typing import Any

_CLK_TCK = os.sysconf("SC_CLK_TCK")


def cpu_s(pid: int) -> float:
    """utime + stime of a process (all its threads), in seconds."""
    with open(f"/proc/{pid}/stat") as handle:
        fields = handle.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / _CLK_TCK  # fields 14 and 15 of proc(5)


def loadavg() -> list[float]:
    return [float(v) for v in Path("/proc/loadavg").read_text().split()[:3]]


def machine() -> dict[str, Any]:
    return {"python": platform.python_version(), "processor": platform.machine(), "cpus": os.cpu_count()}


def write_results(out: Path, document: dict[str, Any]) -> None:
    """``document`` as JSON in ``out``, after the machine it was measured on."""
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"machine": machine(), **document}, indent=1) + "\n")
    print(f"wrote {out}")


def report_budgets(rows: list[tuple[str, float, float, str]], out: Path, *, name_width: int) -> int:
    """Print (name, measured, budget, unit) rows against their budgets, write them; 0 if all fit."""
    print(f"{'benchmark':{name_width}s} {'measured':>10s} {'budget':>8s}  ok")
    for name, value, budget, unit in rows:
        ok = "yes" if value <= budget else "NO"
        print(f"{name:{name_width}s} {value:8.3g} {unit:2s} {budget:6g} {unit:2s}  {ok}")
    results = [
        {"name": n, "value": v, "unit": u, "budget": b, "within_budget": v <= b} for n, v, b, u in rows
    ]
    write_results(out, {"results": results})
    return 0 if all(v <= b for _, v, b, _ in rows) else 1


def delays_argument(text: str) -> list[float]:
    """``--delays``: round trips in s, comma-separated."""
    try:
        values = [float(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"--delays takes seconds, comma-separated, got {text!r}") from None
    if not values or not all(0.0 <= v <= 10.0 for v in values):
        raise argparse.ArgumentTypeError(f"--delays must be round trips in [0, 10] s, got {text!r}")
    return values
