"""The paper's two modeling claims, from the authors' published tables (shared/data/motionscaling)."""

from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from modeling.fitting import fit_user_model
from modeling.louo import louo_curve
from modeling.optimal import WPNormalisation, weighted_performance
from modeling.published import load_published, published_dir
from modeling.stats import MIXED_FORMULA, mixed_model

SHARED = Path(__file__).resolve().parents[2].parent / "shared"
DATA = published_dir(SHARED)
pytestmark = pytest.mark.skipif(
    not DATA.is_dir(),
    reason=f"published MotionScaling data not found at {DATA} (clone shared/ beside the repo)",
)


@pytest.fixture(scope="module")
def published() -> pd.DataFrame:
    return load_published(DATA)


def test_loader_maps_the_published_columns(published: pd.DataFrame):
    assert sorted(published["user"].unique()) == [
        "colin",
        "jason",
        "lizzie2",
        "shreya",
        "sujaan",
        "xiao",
        "yutong",
    ]
    assert len(published) == 5 * 24 + 28 + 22
    np.testing.assert_allclose(published["total_error"], published["osd"] + published["target_error"])
    assert published["throughput_nominal"].gt(0).all()


def test_optimal_wp_scale_falls_with_delay(published: pd.DataFrame):
    models = [fit_user_model(published, user, metric="wp") for user in published["user"].unique()]
    at_0, at_075 = np.array([[model.optimal_scale(d).scale for d in (0.0, 0.75)] for model in models]).T
    assert at_075.mean() < at_0.mean()
    assert np.all(at_075 <= at_0)
    # the same trend in the raw cells: the best tested scale per user and latency
    frame = published.assign(wp=weighted_performance(published, 0.5, WPNormalisation.pooled(published)))
    best = frame.loc[frame.groupby(["user", "latency_s"])["wp"].idxmax()]
    by_latency = best.groupby("latency_s")["scale"].mean()
    assert by_latency[0.75] < by_latency[0.0]


def test_informative_prior_beats_noninformative_at_small_n(published: pd.DataFrame):
    summary, _ = louo_curve(published, "wp", n_repeats=20)
    small = summary[summary["n_train"].between(7, 10)]
    assert small["mse_noninformative"].notna().all()
    assert (small["mse_informative"] < small["mse_noninformative"]).all()
    assert summary.loc[summary["n_train"] <= 6, "mse_noninformative"].isna().all()


@pytest.mark.parametrize("metric", ["throughput", "total_error", "wp"])
def test_mixed_model_agrees_with_the_ols_anova_on_all_users(published: pd.DataFrame, metric: str):
    import statsmodels.formula.api as smf

    frame = published.assign(wp=weighted_performance(published, 0.5, WPNormalisation.pooled(published)))
    fit = mixed_model(frame, metric)
    assert fit.converged and len(fit.users) == 7
    assert fit.incomplete_users == ("lizzie2",)  # 22 of the 24 common cells: kept, unlike in AnovaRM
    assert fit.user_variance > 0 and fit.residual_variance > 0
    data = frame.rename(columns={"latency_s": "latency", metric: "y"})
    ols = smf.ols(MIXED_FORMULA, data=data).fit()
    clear = np.abs(ols.tvalues.to_numpy()) > 2  # effects the OLS ANOVA resolves
    assert clear.sum() >= 5
    np.testing.assert_array_equal(
        np.sign(fit.fixed["estimate"].to_numpy()[clear]), np.sign(ols.params.to_numpy()[clear])
    )
    # the fixed-effect cell means track the OLS ANOVA's (raw) cell means
    cells = fit.cell_means
    assert np.corrcoef(cells["mean"], cells["raw_mean"])[0, 1] > 0.95
