import math

import numpy as np
import pytest
import scipy.stats
import statsmodels.api as sm

from modeling.bpr import NIG, FeatureScaler, ImproperPosteriorError, StudentT, log_evidence
from modeling.priors import noninformative_posterior

SCALER = FeatureScaler((0.1, 1.0), (0.0, 0.75))


def _design(n: int, rng: np.random.Generator) -> np.ndarray:
    return SCALER.features(rng.uniform(0.1, 1.0, n), rng.uniform(0.0, 0.75, n))


def _prior() -> NIG:
    V = np.diag([2.0, 1.0, 1.0, 0.5, 0.5, 0.5]) + 0.1
    return NIG.from_covariance(np.array([1.0, 0.5, -0.5, 0.2, 0.0, 0.1]), V, a=0.8, b=5.0)


def test_features_are_scaled_to_unit_square_and_expanded():
    Phi = SCALER.features(np.array([0.1, 1.0, 0.55]), np.array([0.0, 0.75, 0.375]))
    np.testing.assert_allclose(Phi[0], [1, -1, -1, 1, 1, 1])
    np.testing.assert_allclose(Phi[1], [1, 1, 1, 1, 1, 1])
    np.testing.assert_allclose(Phi[2], [1, 0, 0, 0, 0, 0], atol=1e-12)


def test_scaling_does_not_change_the_fitted_surface():
    rng = np.random.default_rng(1)
    s, d = rng.uniform(0.1, 1.0, 30), rng.uniform(0.0, 0.75, 30)
    y = rng.normal(size=30)
    raw = np.stack([np.ones_like(s), s, d, s * s, s * d, d * d], axis=1)
    fitted_raw = raw @ np.linalg.lstsq(raw, y, rcond=None)[0]
    post = noninformative_posterior(SCALER.features(s, d), y)
    np.testing.assert_allclose(SCALER.features(s, d) @ post.m, fitted_raw, atol=1e-9)


def test_sequential_updates_equal_one_batch_update():
    rng = np.random.default_rng(2)
    Phi, y = _design(20, rng), rng.normal(size=20)
    batch = _prior().update(Phi, y)
    sequential = _prior().update(Phi[:7], y[:7]).update(Phi[7:15], y[7:15]).update(Phi[15:], y[15:])
    np.testing.assert_allclose(sequential.m, batch.m, rtol=1e-10)
    np.testing.assert_allclose(sequential.precision, batch.precision, rtol=1e-10)
    assert sequential.a == pytest.approx(batch.a, rel=1e-10)
    assert sequential.b == batch.b == 25.0


def test_stable_rate_equals_the_corrected_textbook_form():
    rng = np.random.default_rng(3)
    Phi, y = _design(12, rng), rng.normal(size=12)
    prior = _prior()
    post = prior.update(Phi, y)
    textbook = prior.a + prior.m @ prior.precision @ prior.m + y @ y - post.m @ post.precision @ post.m
    assert post.a == pytest.approx(textbook, rel=1e-9)


def test_predictive_matches_monte_carlo_of_the_posterior():
    rng = np.random.default_rng(4)
    Phi, y = _design(10, rng), rng.normal(size=10)
    post = _prior().update(Phi, y)
    phi = SCALER.features(0.4, 0.5)
    beta, sigma2 = post.sample(400_000, rng)
    draws = beta @ phi + rng.standard_normal(len(sigma2)) * np.sqrt(sigma2)
    pred = post.predictive(phi)
    assert draws.mean() == pytest.approx(float(pred.mean), abs=0.01)
    assert draws.var() == pytest.approx(float(pred.variance), rel=0.02)
    lo, hi = pred.interval(0.9)
    assert np.mean((draws > lo) & (draws < hi)) == pytest.approx(0.9, abs=0.003)


def test_log_evidence_matches_multivariate_t_and_chain_rule():
    rng = np.random.default_rng(5)
    Phi, y = _design(9, rng), rng.normal(size=9)
    prior = _prior()
    marginal = scipy.stats.multivariate_t(
        loc=Phi @ prior.m, shape=prior.a / prior.b * (np.eye(9) + Phi @ prior.V @ Phi.T), df=prior.b
    )
    assert log_evidence(prior, Phi, y) == pytest.approx(marginal.logpdf(y), rel=1e-10)
    chain, current = 0.0, prior
    for i in range(9):
        chain += float(current.predictive(Phi[i]).logpdf(y[i]))
        current = current.update(Phi[i : i + 1], y[i : i + 1])
    assert log_evidence(prior, Phi, y) == pytest.approx(chain, rel=1e-10)


def test_log_evidence_matches_brute_force_monte_carlo():
    rng = np.random.default_rng(6)
    Phi, y = _design(2, rng), np.array([1.2, 0.7])
    prior = NIG.from_covariance(np.array([1.0, 0.2, 0.0, 0.0, 0.0, 0.0]), 0.3 * np.eye(6), a=2.0, b=8.0)
    beta, sigma2 = prior.sample(1_000_000, rng)
    resid = y - beta @ Phi.T
    lik = np.exp(-0.5 * np.sum(resid**2, axis=1) / sigma2) / (2 * np.pi * sigma2)
    assert log_evidence(prior, Phi, y) == pytest.approx(np.log(lik.mean()), abs=0.01)


def test_noninformative_is_ols_with_its_prediction_interval():
    rng = np.random.default_rng(7)
    Phi = _design(15, rng)
    y = Phi @ np.array([1, 2, -1, 0.5, 0.3, -0.2]) + rng.normal(0, 0.3, 15)
    post = noninformative_posterior(Phi, y)
    ols = sm.OLS(y, Phi).fit()
    np.testing.assert_allclose(post.m, ols.params, rtol=1e-9)
    assert post.a == pytest.approx(ols.ssr, rel=1e-9)
    assert post.b == 15 - 6
    x_new = SCALER.features(np.array([0.3, 0.9]), np.array([0.1, 0.6]))
    lo, hi = post.predictive(x_new).interval(0.95)
    frame = ols.get_prediction(x_new).summary_frame(alpha=0.05)
    np.testing.assert_allclose(lo, frame["obs_ci_lower"], rtol=1e-9)
    np.testing.assert_allclose(hi, frame["obs_ci_upper"], rtol=1e-9)


def test_student_t_moments_exist_only_for_enough_dof():
    t = StudentT(np.zeros(1), np.ones(1), 1.0)
    with pytest.raises(ImproperPosteriorError, match="dof > 1"):
        _ = t.mean
    with pytest.raises(ImproperPosteriorError, match="dof > 2"):
        _ = StudentT(np.zeros(1), np.ones(1), 2.0).variance
    np.testing.assert_allclose(StudentT(np.zeros(1), np.ones(1), 4.0).variance, 2.0)


def test_scaler_rejects_a_degenerate_range():
    with pytest.raises(ValueError, match="two distinct values"):
        FeatureScaler.from_data(np.array([0.4, 0.4]), np.array([0.0, 0.5]))


LOG_SCALER = FeatureScaler((0.1, 1.0), (0.0, 0.75), "log")


def test_log_features_map_log_scale_to_the_unit_interval_and_back():
    mid = math.sqrt(0.1 * 1.0)  # the geometric mean is the centre in log(s)
    np.testing.assert_allclose(LOG_SCALER.scaled_scale([0.1, mid, 1.0]), [-1.0, 0.0, 1.0], atol=1e-12)
    s = np.array([0.1, 0.15, 0.2, 0.4, 0.7, 1.0])
    np.testing.assert_allclose(LOG_SCALER.unscale_scale(LOG_SCALER.scaled_scale(s)), s, rtol=1e-12)
    with pytest.raises(ValueError, match="scales > 0"):
        LOG_SCALER.features(0.0, 0.3)
    with pytest.raises(ValueError, match="scales > 0"):
        FeatureScaler.from_data(np.array([0.0, 1.0]), np.array([0.0, 0.5]), "log")
    with pytest.raises(ValueError, match="scale feature must be one of linear, log"):
        FeatureScaler((0.1, 1.0), (0.0, 0.75), "sqrt")  # type: ignore[arg-type]


def test_log_features_reproduce_a_log_quadratic_surface_the_linear_ones_cannot():
    s, d = (v.ravel() for v in np.meshgrid([0.1, 0.15, 0.2, 0.4, 0.7, 1.0], [0.0, 0.25, 0.5, 0.75]))
    y = 1.0 - 0.5 * d - (np.log(s) - np.log(0.8) + 2.0 * d) ** 2  # peak at s = 0.8·e^(−2d)
    residual = {}
    for scaler in (SCALER, LOG_SCALER):
        Phi = scaler.features(s, d)
        beta = np.linalg.lstsq(Phi, y, rcond=None)[0]
        residual[scaler.scale_feature] = float(np.abs(Phi @ beta - y).max())
    assert residual["log"] < 1e-10 and residual["linear"] > 0.1


def test_scaler_json_round_trip_and_files_without_the_key_are_linear():
    assert FeatureScaler.from_json(LOG_SCALER.to_json()) == LOG_SCALER
    assert LOG_SCALER.to_json()["scale_feature"] == "log"
    old = {"scale": [0.1, 1.0], "latency_s": [0.0, 0.75]}  # every file written before the option
    assert SCALER.to_json() == old
    assert FeatureScaler.from_json(old) == SCALER and SCALER.scale_feature == "linear"
