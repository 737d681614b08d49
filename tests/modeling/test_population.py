"""Population prior files, fitting a participant against one, and the participant's one-page report."""

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from modeling_synthetic import synthetic_trials
from PIL import Image

from modeling.figures import participant_report
from modeling.fitting import FitError, fit_user_model
from modeling.model_file import ScaleModel
from modeling.optimal import Candidates, WPNormalisation, metric_values
from modeling.population import (
    PopulationPrior,
    PriorFileError,
    fit_participant,
    fit_population_prior,
    prior_file_path,
)
from modeling.published import load_published, published_dir

SHARED = Path(__file__).resolve().parents[2].parent / "shared"
PUBLISHED = published_dir(SHARED)
needs_published = pytest.mark.skipif(
    not PUBLISHED.is_dir(),
    reason=f"published MotionScaling data not found at {PUBLISHED} (clone shared/ beside the repo)",
)
PUBLISHED_LATENCIES_S = np.array([0.0, 0.25, 0.5, 0.75])


@pytest.fixture(scope="module")
def population() -> pd.DataFrame:
    return synthetic_trials(5)


@pytest.fixture(scope="module")
def prior(population: pd.DataFrame) -> PopulationPrior:
    """A prior of users u1 … u4: u0 is the new participant."""
    return fit_population_prior(population[population["user"] != "u0"], source="synthetic")


@pytest.fixture(scope="module")
def prior_file(prior: PopulationPrior, tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("prior") / "prior.json"
    prior.save(path)
    return path


def _assert_same_prior(a: PopulationPrior, b: PopulationPrior, *, rtol: float) -> None:
    fields = ("task", "metric", "w", "scaler", "candidates", "users", "regulariser", "source", "latencies_s")
    for field in fields:
        assert getattr(a, field) == getattr(b, field), field
    for field in WPNormalisation.__dataclass_fields__:
        assert getattr(a.normalisation, field) == pytest.approx(getattr(b.normalisation, field), rel=1e-12)
    np.testing.assert_allclose(a.prior.m, b.prior.m, rtol=rtol, atol=rtol)
    np.testing.assert_allclose(a.prior.V, b.prior.V, rtol=rtol, atol=rtol * np.abs(a.prior.V).max())
    assert a.prior.a == pytest.approx(b.prior.a, rel=rtol)
    assert a.prior.b == pytest.approx(b.prior.b, rel=rtol)


def test_save_load_round_trip(prior: PopulationPrior, prior_file: Path):
    loaded = PopulationPrior.load(prior_file)
    _assert_same_prior(loaded, prior, rtol=1e-12)
    assert loaded.source == "synthetic (4 users)" and loaded.users == ("u1", "u2", "u3", "u4")
    assert loaded.candidates == Candidates.grid([0.1, 0.15, 0.2, 0.4, 0.7, 1.0])
    assert loaded.latencies_s == (0.0, 0.25, 0.5, 0.75)


def test_participant_values_use_the_population_units(population: pd.DataFrame, prior: PopulationPrior):
    own = population[population["user"] == "u0"]
    Phi, y = prior.values(own)
    np.testing.assert_allclose(y, metric_values(own, "wp", w=0.5, norm=prior.normalisation))
    assert not np.allclose(y, metric_values(own, "wp", w=0.5, norm=WPNormalisation.pooled(own)))
    np.testing.assert_allclose(Phi, prior.scaler.features(own["scale"], own["latency_s"]))


def test_fit_participant_is_the_prior_updated_with_their_trials(
    population: pd.DataFrame, prior: PopulationPrior, tmp_path: Path
):
    model = fit_participant(population, "u0", prior)  # the other users' rows are ignored
    own = population[population["user"] == "u0"]
    expected = prior.prior.update(*prior.values(own))
    np.testing.assert_allclose(model.posterior.m, expected.m)
    assert model.posterior.b == prior.prior.b + len(own) and model.n_points == len(own)
    assert (model.task, model.metric, model.w) == ("cursor2d", "wp", 0.5)
    assert model.normalisation == prior.normalisation
    assert model.prior["kind"] == "population" and model.prior["users"] == ["u1", "u2", "u3", "u4"]
    assert model.candidates == prior.candidates
    model.save(tmp_path / "u0.model.json")
    assert ScaleModel.load(tmp_path / "u0.model.json").table_scale == model.table_scale


def test_delay_range_is_the_hull_of_the_participant_and_the_population(
    population: pd.DataFrame, prior: PopulationPrior
):
    own = population[population["user"] == "u0"]
    few = own[own["latency_s"] <= 0.25]
    assert fit_participant(few, "u0", prior).delay_range_s == (0.0, 0.75)
    beyond = pd.concat([own, own[own["latency_s"] == 0.75].assign(latency_s=1.0)])
    assert fit_participant(beyond, "u0", prior).delay_range_s == (0.0, 1.0)
    one_trial = own.iloc[:1]
    assert fit_participant(one_trial, "u0", prior).n_points == 1  # the prior makes one trial enough


def test_fit_errors(population: pd.DataFrame, prior: PopulationPrior):
    with pytest.raises(FitError, match=r"unknown user 'nobody'; the table has users u0, u1"):
        fit_participant(population, "nobody", prior)
    with pytest.raises(FitError, match=r"at least 2 users, the table has 1 \(u0\)"):
        fit_population_prior(population[population["user"] == "u0"])
    broken = population.assign(throughput=population["throughput"].where(population["trial"] != 0, np.nan))
    with pytest.raises(FitError, match=r"user 'u0' \(24 trials\): Phi and y must be finite"):
        fit_participant(broken, "u0", prior)


def test_a_prior_file_argument_names_a_file_or_the_shipped_prior(prior: PopulationPrior, prior_file: Path):
    for shipped in (None, "default", Path("default")):
        assert prior_file_path(shipped) is None
        _assert_same_prior(PopulationPrior.resolve(shipped), PopulationPrior.default(), rtol=0.0)
    for named in (str(prior_file), prior_file):
        assert prior_file_path(named) == prior_file
        _assert_same_prior(PopulationPrior.resolve(named), prior, rtol=1e-12)
    with pytest.raises(PriorFileError, match=r"missing\.json: no such population prior file"):
        PopulationPrior.resolve("missing.json")


def _edit_prior_json(path: Path, edit) -> None:
    obj = json.loads(path.read_text())
    edit(obj)
    path.write_text(json.dumps(obj))


def _set_v(obj: dict, i: int, j: int, value: float) -> None:
    obj["prior"]["V"][i][j] = value


@pytest.mark.parametrize(
    ("corrupt", "message"),
    [
        (lambda p: p.write_text("{not json"), "not a readable JSON population prior file"),
        (lambda p: p.write_bytes(b"\xff\xfe\x00"), "not a readable JSON population prior file"),
        (lambda p: p.unlink(), "no such population prior file"),
        (lambda p: _edit_prior_json(p, lambda o: o.update(format="telescale-scale-model")), "not a Telescale population prior"),
        (lambda p: _edit_prior_json(p, lambda o: o.update(version=99)), "version 99, this Telescale reads version 1"),
        (lambda p: _edit_prior_json(p, lambda o: o.pop("feature_scaling")), "missing field 'feature_scaling'"),
        (lambda p: _edit_prior_json(p, lambda o: o["prior"].pop("V")), "missing field 'V'"),
        (lambda p: p.write_text(p.read_text().replace('"a": ', '"a": NaN, "_": ', 1)), "non-finite number NaN"),
        (lambda p: _edit_prior_json(p, lambda o: _set_v(o, 0, 1, o["prior"]["V"][0][1] + 1.0)), "malformed population prior (prior needs m of length 6 and a symmetric 6×6 V)"),
        (lambda p: _edit_prior_json(p, lambda o: o["prior"].update(V=(-np.eye(6)).tolist())), "not positive definite"),
        (lambda p: _edit_prior_json(p, lambda o: o["prior"].update(m=[0.0] * 5)), "prior needs m of length 6"),
        (lambda p: _edit_prior_json(p, lambda o: o.update(metric="speed")), "unknown metric 'speed'"),
        (lambda p: _edit_prior_json(p, lambda o: o.update(w=None)), "metric 'wp' needs w in"),
        (lambda p: _edit_prior_json(p, lambda o: o.update(users=["u1"])), "at least 2 names"),
        (lambda p: _edit_prior_json(p, lambda o: o["prior"].update(a=-1.0)), "not a proper NIG"),
        (lambda p: p.write_text("[1, 2]"), "not a Telescale population prior"),
        (lambda p: _edit_prior_json(p, lambda o: o.update(latencies_s=[])), "latencies_s must be a non-empty list"),
        (lambda p: _edit_prior_json(p, lambda o: o.update(latencies_s=0.5)), "latencies_s must be a non-empty list"),
        (lambda p: _edit_prior_json(p, lambda o: o.update(source=7)), "source must be a text describing the data, got 7"),
        (lambda p: _edit_prior_json(p, lambda o: o.update(source=None)), "source must be a text"),
    ],
)  # fmt: skip
def test_corrupt_prior_files_give_one_clear_message(prior_file: Path, tmp_path: Path, corrupt, message):
    path = tmp_path / "bad.prior.json"
    path.write_bytes(prior_file.read_bytes())
    corrupt(path)
    with pytest.raises(PriorFileError) as raised:
        PopulationPrior.load(path)
    text = str(raised.value)
    assert text.startswith(f"{path}: ") and message in text and "\n" not in text


def test_participant_report_is_one_png_page(population: pd.DataFrame, prior: PopulationPrior, tmp_path: Path):
    model = fit_participant(population, "u0", prior)
    path = tmp_path / "u0.report.png"
    participant_report(population, model, path, prior=prior)
    with Image.open(path) as image:
        assert image.format == "PNG" and image.size == (1500, 900)
        image.load()  # decodes the whole file: a truncated PNG fails here
    on_interval = fit_user_model(
        population,
        "u1",
        metric="throughput",
        prior="noninformative",
        candidates=Candidates(interval=(0.1, 1.0)),
    )
    participant_report(population, on_interval, tmp_path / "u1.report.png")
    with Image.open(tmp_path / "u1.report.png") as image:
        assert image.format == "PNG" and image.size == (1500, 900)
    with pytest.raises(ValueError, match="no trials of user 'u0'"):
        participant_report(population[population["user"] != "u0"], model, tmp_path / "x.png")


@needs_published
def test_shipped_prior_is_the_refit_of_the_published_data():
    shipped = PopulationPrior.default()
    assert (shipped.task, shipped.metric, shipped.w) == ("cursor2d", "wp", 0.5)
    refit = fit_population_prior(load_published(PUBLISHED), source="published MotionScaling 2D data")
    # the optimiser's end point may move in the last digits with another BLAS; the s* table must not
    _assert_same_prior(refit, shipped, rtol=1e-5)
    delays = np.linspace(0.0, 0.75, 751)
    np.testing.assert_array_equal(refit.optimal_scales(delays), shipped.optimal_scales(delays))


@needs_published
def test_participant_against_a_population_prior_agrees_with_fit_user_model():
    """Same method, two routes: the prior from a file (fitted without the user) or refitted in place.

    They differ only in the feature scaling and WP normalisation (the file's leave the participant
    out, fit_user_model's span the whole table), so s* may move by one grid step where two scales
    are nearly tied.
    """
    frame = load_published(PUBLISHED)
    agree, cells, worst_p = 0, 0, 0.0
    # three of the seven users keep the test short: jason has an extra scale, lizzie2 missing cells
    for user in ("colin", "jason", "lizzie2"):
        prior = fit_population_prior(frame[frame["user"] != user])
        via_file = fit_participant(frame, user, prior)
        in_place = fit_user_model(frame, user, metric="wp", candidates=prior.candidates)
        grid = list(prior.candidates.scales)
        for d in PUBLISHED_LATENCIES_S:
            a, b = via_file.optimal(d), in_place.optimal(d)
            cells += 1
            agree += a.scale == b.scale
            assert abs(grid.index(a.scale) - grid.index(b.scale)) <= 1, (user, d)
            worst_p = max(worst_p, *(abs(a.probabilities[s] - b.probabilities[s]) for s in grid))
    assert agree >= cells - 1, f"s* agrees in {agree} of {cells} (user, latency) cells"
    assert worst_p < 0.15


def test_a_log_scale_prior_round_trips_and_its_participants_use_it(population: pd.DataFrame, tmp_path: Path):
    log_prior = fit_population_prior(population[population["user"] != "u0"], scale_feature="log")
    path = tmp_path / "log_prior.json"
    log_prior.save(path)
    loaded = PopulationPrior.load(path)
    _assert_same_prior(loaded, log_prior, rtol=1e-12)
    assert loaded.scaler.scale_feature == "log"
    participant = fit_participant(population, "u0", loaded)
    assert participant.scaler == loaded.scaler
    Phi, y = loaded.values(population[population["user"] == "u0"])
    np.testing.assert_allclose(participant.posterior.m, loaded.prior.update(Phi, y).m)
