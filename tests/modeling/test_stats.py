import itertools

import numpy as np
import pandas as pd
import pytest
import scipy.stats
from modeling_synthetic import synthetic_trials
from statsmodels.stats.multitest import multipletests

from modeling.stats import (
    MIXED_FORMULA,
    StatsError,
    anova_repeated_measures,
    anova_two_way,
    holm,
    mixed_model,
    paired_ttests,
)


def test_holm_matches_statsmodels():
    p = np.random.default_rng(0).uniform(0, 0.2, 15)
    np.testing.assert_allclose(holm(p), multipletests(p, method="holm")[1])
    with_nan = np.array([0.01, np.nan, 0.04])
    np.testing.assert_allclose(holm(with_nan), [0.02, np.nan, 0.04])


def test_paired_ttests_match_scipy_and_hand_effect_size():
    frame = synthetic_trials(6)
    table = paired_ttests(frame, "total_error", alternative="less")
    row = table[(table["latency_s"] == 0.5) & (table["scale"] == 0.2)].iloc[0]
    a = frame[(frame["latency_s"] == 0.5) & (frame["scale"] == 0.2)].sort_values("user")["total_error"]
    b = frame[(frame["latency_s"] == 0.5) & (frame["scale"] == 1.0)].sort_values("user")["total_error"]
    expected = scipy.stats.ttest_rel(a.to_numpy(), b.to_numpy(), alternative="less")
    assert row["t"] == pytest.approx(expected.statistic)
    assert row["p"] == pytest.approx(expected.pvalue)
    diff = a.to_numpy() - b.to_numpy()
    assert row["d_z"] == pytest.approx(diff.mean() / diff.std(ddof=1))
    assert row["n_users"] == 6 and row["df"] == 5
    np.testing.assert_allclose(table["p_holm"], holm(table["p"].to_numpy()))
    assert len(table) == 4 * 5  # every scale but the reference, at every latency


def test_two_way_anova_matches_a_hand_computation_on_a_balanced_design():
    rng = np.random.default_rng(1)
    rows = [
        {"user": f"u{r}", "latency_s": lat, "scale": s, "y": lat * 2 + s + lat * s + rng.normal()}
        for lat, s, r in itertools.product([0.0, 0.5, 1.0], [0.2, 0.6], range(4))
    ]
    frame = pd.DataFrame(rows)
    table = anova_two_way(frame, "y").set_index("term")
    y = frame["y"]
    grand = y.mean()
    cell = frame.groupby(["latency_s", "scale"])["y"].transform("mean")
    lat_mean = frame.groupby("latency_s")["y"].transform("mean")
    scale_mean = frame.groupby("scale")["y"].transform("mean")
    ss = {
        "latency": ((lat_mean - grand) ** 2).sum(),
        "scale": ((scale_mean - grand) ** 2).sum(),
        "latency:scale": ((cell - lat_mean - scale_mean + grand) ** 2).sum(),
        "residual": ((y - cell) ** 2).sum(),
    }
    dof = {"latency": 2, "scale": 1, "latency:scale": 2, "residual": 18}
    for term in ss:
        assert table.loc[term, "sum_sq"] == pytest.approx(ss[term])
        assert table.loc[term, "df"] == dof[term]
    f_latency = (ss["latency"] / 2) / (ss["residual"] / 18)
    assert table.loc["latency", "F"] == pytest.approx(f_latency)
    assert table.loc["latency", "p"] == pytest.approx(scipy.stats.f.sf(f_latency, 2, 18))
    assert list(table.index) == ["latency", "scale", "latency:scale", "residual"]


def test_anova_needs_replicates_and_a_real_column():
    one_user = synthetic_trials(1)
    with pytest.raises(StatsError, match="no residual degrees of freedom"):
        anova_two_way(one_user, "throughput")
    with pytest.raises(StatsError, match="no column 'speed'"):
        anova_two_way(synthetic_trials(2), "speed")


def test_repeated_measures_uses_complete_users_only():
    frame = synthetic_trials(5)
    incomplete = frame[~((frame["user"] == "u4") & (frame["scale"] == 0.1) & (frame["latency_s"] == 0.0))]
    table, users = anova_repeated_measures(incomplete, "throughput")
    assert users == ["u0", "u1", "u2", "u3"]
    assert list(table["term"]) == ["latency", "scale", "latency:scale"]
    assert table.set_index("term").loc["latency", "den_df"] == 3 * 3


def _random_intercept_trials(
    n_users: int, *, user_sd: float, noise_sd: float, drop: float, seed: int
) -> tuple[pd.DataFrame, dict[tuple[float, float], float]]:
    """y = cell effect + user intercept + noise; a fraction `drop` of the trials removed at random."""
    rng = np.random.default_rng(seed)
    truth = {
        (d, s): 2.0 - 1.5 * d + 0.8 * s - 2.0 * d * s for d in (0.0, 0.25, 0.5, 0.75) for s in (0.1, 0.4, 1.0)
    }
    rows = []
    for u in range(n_users):
        intercept = rng.normal(0.0, user_sd)
        for (d, s), mean in truth.items():
            rows.append(
                {"user": f"u{u}", "latency_s": d, "scale": s, "y": mean + intercept + rng.normal(0, noise_sd)}
            )
    frame = pd.DataFrame(rows)
    return frame[rng.random(len(frame)) >= drop].reset_index(drop=True), truth


def test_mixed_model_recovers_a_known_user_variance_with_incomplete_users():
    frame, truth = _random_intercept_trials(40, user_sd=0.8, noise_sd=0.4, drop=0.1, seed=2)
    fit = mixed_model(frame, "y")
    assert fit.converged and len(fit.users) == 40 and len(fit.incomplete_users) > 10
    assert fit.user_variance == pytest.approx(0.8**2, rel=0.35)
    assert fit.residual_variance == pytest.approx(0.4**2, rel=0.15)
    assert fit.icc == pytest.approx(0.64 / 0.8, abs=0.1)
    cells = fit.cell_means.set_index(["latency_s", "scale"])["mean"]
    expected = pd.Series(truth).reindex(cells.index)
    np.testing.assert_allclose(cells, expected, atol=0.35)  # ± user-mean noise 0.8/√40 plus cell noise
    assert list(fit.terms["term"]) == ["latency", "scale", "latency:scale"]
    assert list(fit.terms["df"]) == [3, 2, 6]
    table = fit.to_frame()
    assert set(table["kind"]) == {"wald", "fixed", "variance"}
    assert table.set_index("term").loc["user", "estimate"] == fit.user_variance


def test_mixed_model_equals_ols_on_a_balanced_design():
    """With every user in every cell once, the GLS fixed effects of a random-intercept model are OLS."""
    import statsmodels.formula.api as smf

    frame, _ = _random_intercept_trials(8, user_sd=0.5, noise_sd=0.3, drop=0.0, seed=3)
    fit = mixed_model(frame, "y")
    data = frame.rename(columns={"latency_s": "latency"})
    ols = smf.ols(MIXED_FORMULA, data=data).fit()
    np.testing.assert_allclose(fit.fixed["estimate"], ols.params.to_numpy(), rtol=1e-6, atol=1e-9)
    assert fit.incomplete_users == ()
    cells = fit.cell_means
    np.testing.assert_allclose(cells["mean"], cells["raw_mean"], atol=1e-9)


def test_mixed_model_needs_three_users_and_every_cell():
    frame, _ = _random_intercept_trials(2, user_sd=0.5, noise_sd=0.3, drop=0.0, seed=4)
    with pytest.raises(StatsError, match="at least 3 users"):
        mixed_model(frame, "y")
    frame, _ = _random_intercept_trials(4, user_sd=0.5, noise_sd=0.3, drop=0.0, seed=4)
    hole = frame[~((frame["latency_s"] == 0.5) & (frame["scale"] == 0.4))]
    with pytest.raises(StatsError, match="1 of 12 cells have no data"):
        mixed_model(hole, "y")
