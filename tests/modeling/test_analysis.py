"""modeling.analysis.analyze: the same files and the same errors from one worker process or two."""

from pathlib import Path

import pandas as pd
import pytest
from modeling_synthetic import synthetic_trials

from modeling.analysis import AnalysisError, analyze

N_REPEATS = 2  # subsets per n: enough to exercise the leave-one-user-out curves, fast


@pytest.fixture(scope="module")
def trials() -> pd.DataFrame:
    return synthetic_trials(4)


def test_two_jobs_write_the_same_files_as_one(trials: pd.DataFrame, tmp_path: Path):
    finished: list[str] = []

    def progress(steps):
        for step in steps:
            finished.append(step)
            yield step

    one = analyze(trials, tmp_path / "one", n_repeats=N_REPEATS, jobs=1)
    two = analyze(trials, tmp_path / "two", n_repeats=N_REPEATS, jobs=2, progress=progress)
    assert [p.name for p in one] == [p.name for p in two]
    csvs = [p.name for p in one if p.suffix in {".csv", ".txt"}]
    assert "louo_wp_per_user.csv" in csvs and "optimal_scales.csv" in csvs and "notes.txt" in csvs
    for name in csvs:
        assert (tmp_path / "one" / name).read_bytes() == (tmp_path / "two" / name).read_bytes(), name
    users = sorted(trials["user"].unique())
    steps = ["statistics", "optimal scales", "louo throughput", "louo total_error", "louo wp"]
    assert sorted(finished) == sorted([*steps, *[f"heatmap {u}" for u in users]])
    assert {p.name for p in tmp_path.iterdir()} == {"one", "two"}  # the staging folders are gone


def test_a_failing_step_raises_the_same_error_with_any_jobs(trials: pd.DataFrame, tmp_path: Path):
    # without the reference scale the paired tests (the first step) fail; the other steps succeed
    broken = trials[trials["scale"] != 1.0]
    messages = []
    for jobs in (1, 2):
        with pytest.raises(AnalysisError) as error:
            analyze(broken, tmp_path / f"jobs{jobs}", n_repeats=N_REPEATS, jobs=jobs)
        messages.append(str(error.value))
    assert messages[0] == messages[1] and "reference scale" in messages[0]
    assert list(tmp_path.iterdir()) == []  # nothing written, staging removed


def test_jobs_must_be_positive(trials: pd.DataFrame, tmp_path: Path):
    with pytest.raises(ValueError, match="jobs must be ≥ 1, got 0"):
        analyze(trials, tmp_path / "out", jobs=0)
