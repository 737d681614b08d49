import numpy as np
import pandas as pd
import pytest
from modeling_synthetic import synthetic_trials

from modeling.bpr import NIG, FeatureScaler
from modeling.optimal import (
    Candidates,
    WPNormalisation,
    best_scales,
    direction,
    optimal_scale,
    weighted_performance,
)

SCALER = FeatureScaler((0.1, 1.0), (0.0, 0.75))
GRID = Candidates.grid([0.1, 0.15, 0.2, 0.4, 0.7, 1.0])


def _posterior(beta: np.ndarray, noise: float = 0.01) -> NIG:
    return NIG.from_covariance(beta, 1e-4 * np.eye(6), a=noise**2 * 100, b=100.0)


def test_direction_of_each_metric():
    assert direction("throughput") == direction("wp") == 1
    assert direction("total_error") == direction("osd") == -1
    with pytest.raises(ValueError, match="unknown metric"):
        direction("speed")


@pytest.mark.parametrize("sign", [1, -1])
def test_grid_search_equals_brute_force(sign: int):
    rng = np.random.default_rng(0)
    beta = rng.normal(size=(20, 6))
    delays = np.linspace(0, 0.75, 7)
    got = best_scales(beta, SCALER, sign, GRID, delays)
    for k in range(20):
        for j, d in enumerate(delays):
            means = [SCALER.features(s, d) @ beta[k] for s in GRID.scales]
            expected = GRID.scales[int(np.argmax(sign * np.array(means)))]
            assert got[k, j] == expected


@pytest.mark.parametrize("sign", [1, -1])
def test_interval_optimum_equals_dense_search(sign: int):
    rng = np.random.default_rng(1)
    beta = rng.normal(size=(50, 6))
    interval = Candidates(interval=(0.15, 0.9))
    delays = np.array([0.0, 0.3, 0.75])
    got = best_scales(beta, SCALER, sign, interval, delays)
    dense = np.linspace(0.15, 0.9, 20001)
    for k in range(50):
        for j, d in enumerate(delays):
            means = SCALER.features(dense, d) @ beta[k]
            best = dense[np.argmax(sign * means)]
            value = lambda s: sign * SCALER.features(s, d) @ beta[k]  # noqa: E731, B023
            assert value(got[k, j]) >= value(best) - 1e-9


def test_probabilities_concentrate_on_a_clear_optimum():
    # throughput peaking at scale 0.4 at every delay: μ = −(s − s0)² in scaled coordinates
    s0 = SCALER.scaled(0.4, 0.0)[0]
    beta = np.array([-(s0**2), 2 * s0, 0, -1, 0, 0])
    result = optimal_scale(_posterior(beta), SCALER, "throughput", GRID, 0.3)
    assert result.scale == 0.4
    assert sum(result.probabilities.values()) == pytest.approx(1.0)
    assert result.probabilities[0.4] > 0.99
    again = optimal_scale(_posterior(beta), SCALER, "throughput", GRID, 0.3)
    assert again.probabilities == result.probabilities  # fixed seed


def test_interval_result_has_quantiles_around_the_vertex():
    s0 = float(SCALER.scaled(0.33, 0.0)[0])
    beta = np.array([0, 2 * s0, 0, -1, 0, 0])
    result = optimal_scale(_posterior(beta), SCALER, "wp", Candidates(interval=(0.1, 1.0)), 0.5)
    assert result.scale == pytest.approx(0.33, abs=1e-9)
    assert result.quantiles[0.05] <= 0.33 <= result.quantiles[0.95]


def test_weighted_performance_uses_pooled_z_scores():
    frame = synthetic_trials(3)
    norm = WPNormalisation.pooled(frame)
    wp = weighted_performance(frame, 0.5, norm)
    z_tp = (frame["throughput"] - frame["throughput"].mean()) / frame["throughput"].std(ddof=0)
    z_err = (frame["total_error"] - frame["total_error"].mean()) / frame["total_error"].std(ddof=0)
    np.testing.assert_allclose(wp, 0.5 * z_tp - 0.5 * z_err)
    np.testing.assert_allclose(weighted_performance(frame, 0.0, norm), z_tp)
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        weighted_performance(frame, 1.5, norm)
    with pytest.raises(ValueError, match="at least 2 trials"):
        WPNormalisation.pooled(pd.DataFrame({"throughput": [1.0], "total_error": [2.0]}))


def test_interval_optimum_is_right_in_log_scale_coordinates():
    """A surface peaked at s*(d) = 0.8·e^(−2d), exactly quadratic in log(s): the vertex, unscaled."""
    log_scaler = FeatureScaler((0.1, 1.0), (0.0, 0.75), "log")
    s, d = (v.ravel() for v in np.meshgrid(GRID.scales, [0.0, 0.25, 0.5, 0.75]))
    y = 1.0 - 0.5 * d - (np.log(s) - np.log(0.8) + 2.0 * d) ** 2
    beta = np.linalg.lstsq(log_scaler.features(s, d), y, rcond=None)[0]
    delays = np.array([0.0, 0.2, 0.5, 0.75])
    got = best_scales(beta, log_scaler, 1, Candidates(interval=(0.1, 1.0)), delays)[0]
    np.testing.assert_allclose(got, 0.8 * np.exp(-2.0 * delays), rtol=1e-9)
    clipped = best_scales(beta, log_scaler, 1, Candidates(interval=(0.3, 0.6)), delays)[0]
    np.testing.assert_allclose(clipped, np.clip(0.8 * np.exp(-2.0 * delays), 0.3, 0.6), rtol=1e-9)
