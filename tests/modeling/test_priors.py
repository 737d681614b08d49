import numpy as np
import pytest
import scipy.optimize

from modeling import priors
from modeling.bpr import FeatureScaler, ImproperPosteriorError, log_evidence
from modeling.priors import fit_informative_prior, noninformative, noninformative_posterior

SCALER = FeatureScaler((0.1, 1.0), (0.0, 0.75))
S, D = np.meshgrid([0.1, 0.15, 0.2, 0.4, 0.7, 1.0], [0.0, 0.25, 0.5, 0.75])
PHI = SCALER.features(S.ravel(), D.ravel())
BETA = np.array([2.0, 1.0, -1.0, -0.5, -0.3, 0.2])


def _users(
    n_users: int, *, spread: float, noise: float, seed: int = 0
) -> list[tuple[np.ndarray, np.ndarray]]:
    rng = np.random.default_rng(seed)
    return [
        (PHI, PHI @ (BETA + rng.normal(0, spread, 6)) + rng.normal(0, noise, len(PHI)))
        for _ in range(n_users)
    ]


def test_noninformative_needs_seven_points():
    with pytest.raises(ImproperPosteriorError, match="at least 7 points"):
        noninformative_posterior(PHI[:6], np.arange(6.0))


def test_noninformative_needs_an_identifiable_design():
    two_latencies = D.ravel() <= 0.25
    with pytest.raises(ImproperPosteriorError, match="cannot identify"):
        noninformative_posterior(PHI[two_latencies], np.arange(float(two_latencies.sum())))


def test_noninformative_has_no_evidence():
    with pytest.raises(ImproperPosteriorError, match="undefined"):
        log_evidence(noninformative(), PHI, np.ones(len(PHI)))


def test_objective_gradient_is_exact():
    stats = priors._SufficientStats.of(_users(6, spread=0.3, noise=0.2))
    theta = priors._initial_theta(stats) + np.random.default_rng(1).normal(0, 0.2, priors._N_THETA)
    value = lambda t: priors._negative_objective(t, stats, 0.3)[0]  # noqa: E731
    grad = lambda t: priors._negative_objective(t, stats, 0.3)[1]  # noqa: E731
    assert scipy.optimize.check_grad(value, grad, theta) < 1e-5 * np.linalg.norm(grad(theta))


def test_objective_is_the_sum_of_exact_log_evidences():
    datasets = _users(3, spread=0.3, noise=0.2)
    stats = priors._SufficientStats.of(datasets)
    theta = priors._initial_theta(stats)
    m, a, b, chol = priors._unpack(theta)
    from modeling.bpr import NIG

    prior = NIG.from_covariance(m, chol @ chol.T, a, b)
    expected = [log_evidence(prior, Phi, y) for Phi, y in datasets]
    np.testing.assert_allclose(priors._log_evidences(theta, stats), expected, rtol=1e-9)


def test_informative_prior_recovers_the_population():
    fitted = fit_informative_prior(_users(12, spread=0.2, noise=0.1, seed=2))
    prior = fitted.prior
    np.testing.assert_allclose(prior.m, BETA, atol=0.2)
    # E[σ²] = a / (b − 2) for 1/σ² ~ Gamma(b/2, a/2)
    assert prior.a / (prior.b - 2) == pytest.approx(0.1**2, rel=0.3)
    assert np.all(np.linalg.eigvalsh(prior.V) > 0)
    assert fitted.regulariser in priors.DEFAULT_REGULARISERS
    assert set(fitted.held_out_mse) == set(fitted.held_out_nll) == set(priors.DEFAULT_REGULARISERS)
    assert fitted.held_out_mse[fitted.regulariser] == min(fitted.held_out_mse.values())


def test_regulariser_score_is_the_leave_one_user_out_predictive_mse():
    """Recompute the criterion independently: refit on the others, NIG.update per subset, test MSE."""
    datasets = _users(4, spread=0.3, noise=0.2, seed=5)
    lam, n_subsets = 0.1, 3
    fitted = fit_informative_prior(datasets, regularisers=(lam,), n_subsets=n_subsets, seed=7)
    rng = np.random.default_rng(7)
    masks = [priors._selection_masks(len(y), n_subsets, rng) for _, y in datasets]
    per_user = []
    for u, (Phi, y) in enumerate(datasets):
        assert masks[u].shape == ((len(y) - 2) * n_subsets, len(y))
        assert sorted(set(masks[u].sum(axis=1))) == list(range(1, len(y) - 1))
        prior = fit_informative_prior(datasets[:u] + datasets[u + 1 :], regularisers=(lam,)).prior
        errors = []
        for train in masks[u]:
            post = prior.update(Phi[train], y[train])
            errors.append(np.mean((y[~train] - Phi[~train] @ post.m) ** 2))
        per_user.append(np.mean(errors))
    assert fitted.held_out_mse[lam] == pytest.approx(np.mean(per_user), rel=2e-3)


def test_regulariser_follows_how_much_users_differ():
    """Users far apart (relative to noise) get a loose prior, near-identical users a tight one."""
    apart = fit_informative_prior(_users(5, spread=0.3, noise=0.2, seed=8), n_subsets=3)
    alike = fit_informative_prior(_users(5, spread=0.02, noise=0.2, seed=8), n_subsets=3)
    assert apart.regulariser == max(priors.DEFAULT_REGULARISERS)
    assert alike.regulariser == min(priors.DEFAULT_REGULARISERS)
    # V is σ²-relative: compare the prior covariance of β itself, σ²V with E[σ²] = a/(b − 2)
    cov = lambda p: np.trace(p.V) * p.a / (p.b - 2)  # noqa: E731
    assert cov(apart.prior) > 5 * cov(alike.prior)


def test_informative_prior_is_equivariant_in_the_units_of_y():
    datasets = _users(4, spread=0.3, noise=0.2, seed=3)
    base = fit_informative_prior(datasets, regularisers=(0.1,)).prior
    scaled = fit_informative_prior([(Phi, 10 * y + 5) for Phi, y in datasets], regularisers=(0.1,)).prior
    np.testing.assert_allclose(scaled.m[1:], 10 * base.m[1:], rtol=1e-3, atol=1e-3)
    assert scaled.m[0] == pytest.approx(10 * base.m[0] + 5, rel=1e-3)
    assert scaled.a == pytest.approx(100 * base.a, rel=1e-3)
    np.testing.assert_allclose(scaled.V, base.V, rtol=1e-3, atol=1e-5)


def test_informative_prior_beats_noninformative_on_a_new_user_with_few_points():
    datasets = _users(8, spread=0.2, noise=0.2, seed=4)
    prior = fit_informative_prior(datasets[1:]).prior
    Phi, y = datasets[0]
    train = np.array([0, 5, 9, 13, 18, 23, 2, 20])
    test = np.setdiff1d(np.arange(len(y)), train)
    informed = prior.update(Phi[train], y[train])
    flat = noninformative_posterior(Phi[train], y[train])
    mse = lambda post: np.mean((Phi[test] @ post.m - y[test]) ** 2)  # noqa: E731
    assert mse(informed) < mse(flat)


def test_informative_prior_needs_two_users_and_positive_regularisers():
    with pytest.raises(ValueError, match="at least 2 other users"):
        fit_informative_prior(_users(1, spread=0.2, noise=0.1))
    with pytest.raises(ValueError, match="> 0"):
        fit_informative_prior(_users(3, spread=0.2, noise=0.1), regularisers=(0.0,))
    with pytest.raises(ValueError, match=r"one user with ≥ 3 points .* have \[2, 1\]"):
        fit_informative_prior([(PHI[:2], np.ones(2)), (PHI[:1], np.ones(1))])


def test_users_too_small_to_hold_out_still_inform_the_prior():
    big = _users(3, spread=0.2, noise=0.1, seed=9)
    fitted = fit_informative_prior([(PHI[:2], np.array([2.0, 2.1])), *big], n_subsets=2)
    without = fit_informative_prior(big, n_subsets=2)
    assert fitted.prior.m[0] != pytest.approx(without.prior.m[0], rel=1e-6)
    assert set(fitted.held_out_mse) == set(priors.DEFAULT_REGULARISERS)
