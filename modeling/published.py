"""The authors' published 2-D study tables (``shared/data/motionscaling/2d/<user>/metric_df.csv``) as trials.

Column mapping: latency → latency_s, avg_movement_time → movement_time_s, throughput (effective,
ISO 9241-9) → throughput, avg_osd → osd, avg_target_error → target_error, total_error = osd +
target_error, num_clutches → clutches, trial = row index of the file. throughput_nominal is
log2(D̄/W + 1)/MT with W = 40 px and D̄ = 0.978·D, the mean target-to-target distance of the ring
order, D being the ring diameter of the user's target files (222 px, or 200 px for xiao and jason).

``lizzie1`` is left out: it is an older pilot on another grid (latency 0–0.8 s, scale 0.4–1.2) that
shares no delay level with the main design and has no clutch counts.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from modeling.trials import TRIAL_COLUMNS, TrialsTableError

TARGET_WIDTH_PX = 40.0
MEAN_DISTANCE_PER_DIAMETER = 0.978  # mean of D and D·sin 72° over the ISO ring order
RING_DIAMETER_PX: dict[str, float] = {
    "colin": 222.0,
    "sujaan": 222.0,
    "yutong": 222.0,
    "shreya": 222.0,
    "xiao": 200.0,
    "jason": 200.0,
    "lizzie2": 222.0,  # no target files copied: assumed the study's stated 222 px
}
EXCLUDED_USERS: dict[str, str] = {"lizzie1": "pilot on another grid, no num_clutches column"}


def published_dir(shared_dir: Path) -> Path:
    """The folder of per-user 2-D tables inside a ``shared/`` checkout."""
    return Path(shared_dir) / "data" / "motionscaling" / "2d"


def load_published(data_dir: Path) -> pd.DataFrame:
    """All users' ``metric_df.csv`` under data_dir as one trials-table frame (users sorted by name)."""
    data_dir = Path(data_dir)
    frames = []
    for user, diameter_px in sorted(RING_DIAMETER_PX.items()):
        path = data_dir / user / "metric_df.csv"
        if not path.is_file():
            raise TrialsTableError(f"{path}: no such file (expected the published table of user {user!r})")
        raw = pd.read_csv(path, index_col=0)
        nominal_id_bits = np.log2(MEAN_DISTANCE_PER_DIAMETER * diameter_px / TARGET_WIDTH_PX + 1.0)
        frames.append(
            pd.DataFrame(
                {
                    "user": user,
                    "trial": np.arange(len(raw)),
                    "latency_s": raw["latency"].astype(float),
                    "scale": raw["scale"].astype(float),
                    "movement_time_s": raw["avg_movement_time"].astype(float),
                    "throughput": raw["throughput"].astype(float),
                    "throughput_nominal": nominal_id_bits / raw["avg_movement_time"].astype(float),
                    "osd": raw["avg_osd"].astype(float),
                    "target_error": raw["avg_target_error"].astype(float),
                    "total_error": (raw["avg_osd"] + raw["avg_target_error"]).astype(float),
                    "clutches": raw["num_clutches"].astype(int),
                }
            )
        )
    return pd.concat(frames, ignore_index=True)[list(TRIAL_COLUMNS)]
