"""Modeling speed against the issue's budgets; prints a table and writes benchmarks/results/modeling.json.

    .venv/bin/python benchmarks/modeling.py [--shared ../shared]

1. informative-prior fit (empirical Bayes, the regulariser chosen from 4 candidates by
   leave-one-user-out predictive MSE, so 4 × (1 + 10) evidence maximisations) over 10 users of 24
   cells each (synthetic: random quadratic surfaces), budget 2 s;
2. one full leave-one-user-out MSE-vs-n curve for WP on the published data (7 users, 50 subsets per
   n), budget 60 s;
3. s*(d) from a loaded model file, per call, budget 20 µs.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from common import report_budgets

from modeling.bpr import FeatureScaler
from modeling.fitting import fit_user_model
from modeling.louo import louo_curve
from modeling.model_file import ScaleModel
from modeling.priors import fit_informative_prior
from modeling.published import load_published, published_dir

RESULTS = Path(__file__).resolve().parent / "results" / "modeling.json"


def _ten_users(rng: np.random.Generator) -> list[tuple[np.ndarray, np.ndarray]]:
    scale, delay = np.meshgrid([0.1, 0.15, 0.2, 0.4, 0.7, 1.0], [0.0, 0.25, 0.5, 0.75])
    Phi = FeatureScaler((0.1, 1.0), (0.0, 0.75)).features(scale.ravel(), delay.ravel())
    beta = np.array([2.0, 1.0, -1.0, -0.5, -0.3, 0.2])
    return [(Phi, Phi @ (beta + rng.normal(0, 0.3, 6)) + rng.normal(0, 0.2, len(Phi))) for _ in range(10)]


def _best_of(repeats: int, fn) -> float:
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return min(times)


def main(shared: Path) -> int:
    datasets = _ten_users(np.random.default_rng(0))
    prior_fit_s = _best_of(3, lambda: fit_informative_prior(datasets))
    frame = load_published(published_dir(shared))
    louo_s = _best_of(1, lambda: louo_curve(frame, "wp"))
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "colin.model.json"
        fit_user_model(frame, "colin", metric="wp").save(path)
        model = ScaleModel.load(path)
    delays = [float(d) for d in np.random.default_rng(1).uniform(-0.1, 0.9, 100_000)]
    lookup = model.optimal_scale
    start = time.perf_counter()
    for d in delays:
        lookup(d)
    lookup_us = (time.perf_counter() - start) / len(delays) * 1e6
    rows = [
        ("informative prior fit, 10 users", prior_fit_s, 2.0, "s"),
        ("LOUO curve, wp, 7 users × 50 subsets", louo_s, 60.0, "s"),
        ("s*(d) lookup from a loaded model", lookup_us, 20.0, "µs"),
    ]
    return report_budgets(rows, RESULTS, name_width=40)


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--shared", type=Path, default=Path(__file__).resolve().parents[2] / "shared")
    sys.exit(main(parser.parse_args().shared))
