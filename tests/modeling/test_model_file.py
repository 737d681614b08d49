import json
import math
import time

import numpy as np
import pytest
from modeling_synthetic import synthetic_trials

from modeling.fitting import FitError, fit_user_model
from modeling.model_file import MODEL_VERSION, ModelFileError, ScaleModel
from modeling.optimal import Candidates, best_scales, direction


@pytest.fixture(scope="module")
def model() -> ScaleModel:
    return fit_user_model(synthetic_trials(4), "u0", metric="wp", w=0.5, prior="informative")


def test_round_trip_keeps_everything(model: ScaleModel, tmp_path):
    path = tmp_path / "u0.model.json"
    model.save(path)
    loaded = ScaleModel.load(path)
    assert loaded.table_scale == model.table_scale
    np.testing.assert_allclose(loaded.posterior.m, model.posterior.m)
    np.testing.assert_allclose(loaded.posterior.V, model.posterior.V)
    assert (loaded.metric, loaded.w, loaded.user, loaded.delay_range_s) == ("wp", 0.5, "u0", (0.0, 0.75))
    assert loaded.task == model.task == "cursor2d"  # the default: the 2D task the published data come from
    assert loaded.normalisation == model.normalisation
    assert loaded.prior["kind"] == "informative"
    assert json.loads(path.read_text())["version"] == MODEL_VERSION


def test_table_lookup_matches_the_posterior_surface(model: ScaleModel):
    lo, hi = model.delay_range_s
    grid = np.linspace(lo, hi, len(model.table_scale))
    for delay_s in np.random.default_rng(0).uniform(lo, hi, 200):
        nearest = grid[np.argmin(abs(grid - delay_s))]
        expected = best_scales(model.posterior.m, model.scaler, direction("wp"), model.candidates, nearest)[
            0, 0
        ]
        assert model.optimal_scale(float(delay_s)) == (expected, False)
    assert grid[1] - grid[0] <= 0.001 + 1e-12


def test_optimal_scale_falls_with_delay_on_synthetic_data(model: ScaleModel):
    assert model.optimal_scale(0.75).scale < model.optimal_scale(0.0).scale


def test_clamps_outside_the_trained_range_and_says_so(model: ScaleModel):
    assert model.optimal_scale(-0.2) == (model.table_scale[0], True)
    assert model.optimal_scale(5.0) == (model.table_scale[-1], True)
    assert model.optimal_scale(0.75).clamped is False
    for bad in (math.nan, math.inf, -math.inf):
        with pytest.raises(ValueError, match="finite"):
            model.optimal_scale(bad)


def test_lookup_is_fast(model: ScaleModel):
    calls = 20_000
    start = time.perf_counter()
    for i in range(calls):
        model.optimal_scale(i * 4e-5)
    assert (time.perf_counter() - start) / calls < 20e-6


def test_interval_candidates_round_trip(tmp_path):
    model = fit_user_model(
        synthetic_trials(4), "u1", metric="throughput", candidates=Candidates(interval=(0.1, 1.0))
    )
    model.save(tmp_path / "m.json")
    loaded = ScaleModel.load(tmp_path / "m.json")
    assert loaded.candidates.interval == (0.1, 1.0)
    assert 0.1 <= loaded.optimal_scale(0.4).scale <= 1.0
    assert loaded.optimal(0.4).quantiles is not None


def _write(tmp_path, obj) -> str:
    path = tmp_path / "bad.json"
    path.write_text(obj if isinstance(obj, str) else json.dumps(obj))
    return str(path)


@pytest.mark.parametrize(
    ("mutate", "message"),
    [
        (lambda o: "{not json", "not a readable JSON"),
        (lambda o: {**o, "format": "other"}, "not a Telescale scale model"),
        (lambda o: {**o, "version": 99}, "version 99"),
        (lambda o: {k: v for k, v in o.items() if k != "posterior"}, "missing field 'posterior'"),
        (lambda o: {**o, "posterior": {**o["posterior"], "V": [[1.0]]}}, "posterior needs m of length 6 and a symmetric 6×6 V"),
        (lambda o: {**o, "posterior": {**o["posterior"], "m": [math.nan] * 6}}, "posterior m and V must be finite"),
        (lambda o: {**o, "table": {"latency_s": [0.0], "scale": [0.1, 0.2]}}, "one length"),
        (lambda o: {**o, "metric": "speed"}, "unknown metric"),
    ],
)  # fmt: skip
def test_bad_files_fail_clearly(model: ScaleModel, tmp_path, mutate, message):
    path = _write(tmp_path, mutate(model.to_json()))
    with pytest.raises(ModelFileError, match=message) as info:
        ScaleModel.load(path)
    assert str(path) in str(info.value)


def test_missing_file(tmp_path):
    with pytest.raises(ModelFileError, match="no such model file"):
        ScaleModel.load(tmp_path / "absent.json")


def test_fit_errors_name_the_user():
    frame = synthetic_trials(3)
    with pytest.raises(FitError, match="unknown user 'zz'"):
        fit_user_model(frame, "zz", metric="wp")
    few = frame[(frame["user"] != "u0") | (frame["trial"] % 24 < 5)]
    with pytest.raises(FitError, match=r"user 'u0' .*at least 7 points"):
        fit_user_model(few, "u0", metric="throughput", prior="noninformative")


def test_a_version_1_file_has_no_task_and_is_refused_with_the_fix(model: ScaleModel, tmp_path):
    obj = model.to_json()
    del obj["task"]
    path = tmp_path / "old.model.json"
    path.write_text(json.dumps({**obj, "version": 1}))
    with pytest.raises(ModelFileError, match=r"version 1.*refit it with 'telescale fit'"):
        ScaleModel.load(path)


def test_the_task_is_kept(tmp_path):
    model = fit_user_model(synthetic_trials(4), "u1", metric="throughput", task="psm-mujoco")
    model.save(tmp_path / "u1.model.json")
    assert ScaleModel.load(tmp_path / "u1.model.json").task == "psm-mujoco"


def test_a_log_scale_model_round_trips_and_differs_from_the_linear_one(model: ScaleModel, tmp_path):
    log_model = fit_user_model(synthetic_trials(4), "u0", metric="wp", w=0.5, scale_feature="log")
    path = tmp_path / "u0.log.model.json"
    log_model.save(path)
    loaded = ScaleModel.load(path)
    assert loaded.scaler == log_model.scaler and loaded.scaler.scale_feature == "log"
    assert loaded.table_scale == log_model.table_scale
    assert float(loaded.predict(0.4, 0.3).loc) == pytest.approx(float(log_model.predict(0.4, 0.3).loc))
    assert not np.allclose(log_model.posterior.m, model.posterior.m)
    linear_path = tmp_path / "u0.model.json"
    model.save(linear_path)  # written as before the option: no key
    assert "scale_feature" not in json.loads(linear_path.read_text())["feature_scaling"]
