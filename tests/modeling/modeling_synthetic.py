"""Synthetic trials tables for the modeling tests: a known quadratic surface per user plus noise."""

from __future__ import annotations

import numpy as np
import pandas as pd

from modeling.trials import TRIAL_COLUMNS

SCALES = (0.1, 0.15, 0.2, 0.4, 0.7, 1.0)
LATENCIES_S = (0.0, 0.25, 0.5, 0.75)


def synthetic_trials(n_users: int = 5, *, seed: int = 0, noise: float = 0.15) -> pd.DataFrame:
    """Throughput peaks at a scale that falls with delay; errors grow with scale × delay."""
    rng = np.random.default_rng(seed)
    rows = []
    for u in range(n_users):
        offset = rng.normal(0.0, 0.2)
        for d in LATENCIES_S:
            for s in SCALES:
                best = 0.7 - 0.6 * d
                tp = 3.0 + offset - 2.5 * d - 4.0 * (s - best) ** 2 + rng.normal(0, noise)
                err = 10.0 + 60.0 * s * d + 5.0 * s + rng.normal(0, 10 * noise)
                osd = max(err * 0.4, 0.0)
                rows.append(
                    {
                        "user": f"u{u}",
                        "trial": len(rows),
                        "latency_s": d,
                        "scale": s,
                        "movement_time_s": 3.0 / max(tp, 0.2),
                        "throughput": tp,
                        "throughput_nominal": tp * 1.1,
                        "osd": osd,
                        "target_error": err - osd,
                        "total_error": err,
                        "clutches": int(s < 0.2),
                    }
                )
    return pd.DataFrame(rows)[list(TRIAL_COLUMNS)]
