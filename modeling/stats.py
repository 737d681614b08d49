"""The paper's statistics, corrected (ERRATA): paired one-sided t-tests with Holm and d_z; ANOVAs.

``anova_two_way`` is the paper's between-subjects table ``y ~ C(latency) * C(scale)`` with type-II
sums of squares. The design is repeated measures (every user runs every cell), so two analyses sit
beside it: ``anova_repeated_measures`` (within-subjects, on the users who ran the complete common
grid) and ``mixed_model`` (a random intercept per user, on every user and cell, incomplete ones too).
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np
import pandas as pd
import scipy.stats

ANOVA_TERMS = {"C(latency)": "latency", "C(scale)": "scale", "C(latency):C(scale)": "latency:scale"}
ALTERNATIVES = {"throughput": "less", "total_error": "less", "wp": "greater"}  # as in the paper's Fig. 4


class StatsError(ValueError):
    """A table that cannot support the requested analysis; the message says why."""


def holm(p_values: np.ndarray) -> np.ndarray:
    """Holm step-down adjusted p-values (NaN entries are left out and stay NaN)."""
    p = np.asarray(p_values, dtype=float)
    adjusted = np.full_like(p, np.nan)
    finite = np.flatnonzero(np.isfinite(p))
    order = finite[np.argsort(p[finite], kind="stable")]
    factors = len(order) - np.arange(len(order))
    adjusted[order] = np.minimum(np.maximum.accumulate(p[order] * factors), 1.0)
    return adjusted


def paired_ttests(
    frame: pd.DataFrame, column: str, *, alternative: str, reference_scale: float = 1.0
) -> pd.DataFrame:
    """One-sided paired t-test of every scale against reference_scale at each latency, over users.

    alternative is about (scale − reference): 'less' tests H_A: μ_scale < μ_reference. Cells a user
    ran more than once are averaged first, so each user contributes one pair.
    """
    if alternative not in ("less", "greater", "two-sided"):
        raise ValueError(f"alternative must be 'less', 'greater' or 'two-sided', got {alternative!r}")
    cells = frame.groupby(["latency_s", "scale", "user"])[column].mean().unstack("user")
    rows = []
    for latency_s in sorted(frame["latency_s"].unique()):
        if (latency_s, reference_scale) not in cells.index:
            continue
        reference = cells.loc[(latency_s, reference_scale)]
        for scale in sorted(cells.loc[latency_s].index):
            if scale == reference_scale:
                continue
            diff = (cells.loc[(latency_s, scale)] - reference).dropna().to_numpy()
            n_users = len(diff)
            sd = diff.std(ddof=1) if n_users >= 2 else np.nan
            if n_users >= 2 and sd > 0:
                test = scipy.stats.ttest_1samp(diff, 0.0, alternative=alternative)
                t, p, d_z = float(test.statistic), float(test.pvalue), float(diff.mean() / sd)
            else:
                t = p = d_z = np.nan
            rows.append(
                {
                    "latency_s": latency_s,
                    "scale": scale,
                    "n_users": n_users,
                    "mean_diff": float(diff.mean()) if n_users else np.nan,
                    "t": t,
                    "df": n_users - 1,
                    "p": p,
                    "d_z": d_z,
                }
            )
    table = pd.DataFrame(rows)
    if table.empty:
        raise StatsError(f"no latency has the reference scale {reference_scale} for column {column!r}")
    table.insert(len(table.columns) - 1, "p_holm", holm(table["p"].to_numpy()))
    return table


def anova_two_way(frame: pd.DataFrame, column: str) -> pd.DataFrame:
    """Rows term, sum_sq, df, F, p for latency, scale, latency:scale, residual (type-II SS)."""
    import statsmodels.formula.api as smf
    from statsmodels.stats.anova import anova_lm

    data = _long(frame, column)
    model = smf.ols("y ~ C(latency) * C(scale)", data=data).fit()
    if model.df_resid < 1:
        raise StatsError(
            f"column {column!r}: no residual degrees of freedom (one observation per latency×scale "
            "cell); the two-way ANOVA needs replicates, e.g. several users"
        )
    with warnings.catch_warnings():
        # statsmodels warns on rank-deficient interaction columns of unbalanced designs; df stays right
        warnings.simplefilter("ignore")
        table = anova_lm(model, typ=2)
    table = table.rename(index={**ANOVA_TERMS, "Residual": "residual"})
    table = table.rename(columns={"PR(>F)": "p"}).reset_index(names="term")
    return table[["term", "sum_sq", "df", "F", "p"]]


def anova_repeated_measures(frame: pd.DataFrame, column: str) -> tuple[pd.DataFrame, list[str]]:
    """Within-subjects two-way ANOVA (statsmodels AnovaRM) and the users it used.

    Uses the latencies and scales that at least half the users ran, and the users who ran every
    cell of that grid (a repeated-measures ANOVA needs complete data per subject).
    """
    from statsmodels.stats.anova import AnovaRM

    data = _long(frame, column)
    latencies, scales, complete = _common_grid(data)
    grid = data[data["latency"].isin(latencies) & data["scale"].isin(scales)]
    if len(complete) < 2 or len(latencies) < 2 or len(scales) < 2:
        raise StatsError(
            f"column {column!r}: a repeated-measures ANOVA needs at least 2 users with a complete grid of "
            f"≥2 latencies × ≥2 scales; found {len(complete)} complete user(s)"
        )
    fit = AnovaRM(
        grid[grid["user"].isin(complete)], "y", "user", within=["latency", "scale"], aggregate_func="mean"
    ).fit()
    table = fit.anova_table.rename(
        columns={"F Value": "F", "Num DF": "num_df", "Den DF": "den_df", "Pr > F": "p"}
    )
    return table.reset_index(names="term"), complete


MIXED_FORMULA = "y ~ C(latency, Sum) * C(scale, Sum)"
_MIXED_TERMS = {
    "C(latency, Sum)": "latency",
    "C(scale, Sum)": "scale",
    "C(latency, Sum):C(scale, Sum)": "latency:scale",
}


@dataclass(frozen=True)
class MixedModelFit:
    """Linear mixed model y ~ C(latency) * C(scale) + (1 | user), REML (statsmodels MixedLM).

    Factors use sum-to-zero coding, so a fixed-effect coefficient is a deviation from the grand mean
    and each Wald test of a term is averaged over the other factor (type-III); with treatment coding
    "latency" would test latency only at the reference scale.
    """

    terms: pd.DataFrame  # term, chi2, df, p: Wald tests of latency, scale, latency:scale
    fixed: pd.DataFrame  # term, estimate, se, z, p: the fixed-effect coefficients
    cell_means: pd.DataFrame  # latency_s, scale, n_obs, mean (fixed part), raw_mean (OLS cell mean)
    user_variance: float  # variance of the per-user random intercept
    residual_variance: float
    users: tuple[str, ...]
    incomplete_users: tuple[str, ...]  # users the repeated-measures ANOVA drops (see _common_grid)
    converged: bool
    warnings: tuple[str, ...]

    @property
    def icc(self) -> float:
        """Share of the variance (after the fixed effects) that is between users."""
        return self.user_variance / (self.user_variance + self.residual_variance)

    def to_frame(self) -> pd.DataFrame:
        """One tidy table (kind = wald | fixed | variance) for CSV output."""
        wald = self.terms.rename(columns={"chi2": "statistic"}).assign(kind="wald")
        fixed = self.fixed.rename(columns={"z": "statistic"}).assign(kind="fixed")
        variance = pd.DataFrame(
            {
                "kind": "variance",
                "term": ["user", "residual", "icc"],
                "estimate": [self.user_variance, self.residual_variance, self.icc],
            }
        )
        columns = ["kind", "term", "estimate", "se", "statistic", "df", "p"]
        return pd.concat([wald, fixed, variance], ignore_index=True).reindex(columns=columns)


def mixed_model(frame: pd.DataFrame, column: str) -> MixedModelFit:
    """Random-intercept mixed model on every user and trial (cells a user ran twice count twice)."""
    import statsmodels.formula.api as smf

    data = _long(frame, column)
    users = tuple(sorted(data["user"].unique()))
    if len(users) < 3:
        raise StatsError(
            f"column {column!r}: a mixed model needs at least 3 users to estimate the between-user "
            f"variance, got {len(users)}"
        )
    n_fixed = data["latency"].nunique() * data["scale"].nunique()
    n_cells = len(data[["latency", "scale"]].drop_duplicates())
    if n_cells < n_fixed:
        raise StatsError(
            f"column {column!r}: the latency×scale interaction needs every cell observed at least once; "
            f"{n_fixed - n_cells} of {n_fixed} cells have no data"
        )
    incomplete = tuple(sorted(set(users) - set(_common_grid(data)[2])))
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        result = smf.mixedlm(MIXED_FORMULA, data, groups=data["user"]).fit(reml=True)
        wald = result.wald_test_terms(skip_single=False, scalar=True).table
    messages = tuple(dict.fromkeys(str(w.message).splitlines()[0] for w in caught))
    terms = pd.DataFrame(
        {
            "term": [_MIXED_TERMS[name] for name in _MIXED_TERMS],
            "chi2": [float(wald.loc[name, "statistic"]) for name in _MIXED_TERMS],
            "df": [int(wald.loc[name, "df_constraint"]) for name in _MIXED_TERMS],
            "p": [float(wald.loc[name, "pvalue"]) for name in _MIXED_TERMS],
        }
    )
    names = list(result.fe_params.index)
    fixed = pd.DataFrame(
        {
            "term": [_readable(name) for name in names],
            "estimate": result.fe_params.to_numpy(float),
            "se": result.bse_fe.to_numpy(float),
            "z": result.tvalues[names].to_numpy(float),
            "p": result.pvalues[names].to_numpy(float),
        }
    )
    grouped = data.groupby(["latency", "scale"])["y"]
    cells = grouped.agg(n_obs="size", raw_mean="mean").reset_index()
    cells["mean"] = np.asarray(result.predict(cells[["latency", "scale"]]), dtype=float)
    cells = cells.rename(columns={"latency": "latency_s"})[
        ["latency_s", "scale", "n_obs", "mean", "raw_mean"]
    ]
    return MixedModelFit(
        terms=terms,
        fixed=fixed,
        cell_means=cells,
        user_variance=float(np.asarray(result.cov_re)[0, 0]),
        residual_variance=float(result.scale),
        users=users,
        incomplete_users=incomplete,
        converged=bool(result.converged),
        warnings=messages,
    )


def _common_grid(data: pd.DataFrame) -> tuple[list[float], list[float], list[str]]:
    """Latencies and scales that at least half the users ran, and the users who ran all those cells."""
    n_users = data["user"].nunique()
    latencies = [v for v, g in data.groupby("latency") if g["user"].nunique() * 2 >= n_users]
    scales = [v for v, g in data.groupby("scale") if g["user"].nunique() * 2 >= n_users]
    grid = data[data["latency"].isin(latencies) & data["scale"].isin(scales)]
    n_cells = grid.groupby("user")[["latency", "scale"]].apply(lambda g: len(g.drop_duplicates()))
    complete = sorted(n_cells.index[n_cells == len(latencies) * len(scales)])
    return latencies, scales, complete


def _readable(name: str) -> str:
    """'C(latency, Sum)[S.0.25]:C(scale, Sum)[S.0.4]' → 'latency[0.25]:scale[0.4]'."""
    for factor in ("latency", "scale"):
        name = name.replace(f"C({factor}, Sum)[S.", f"{factor}[")
    return name


def _long(frame: pd.DataFrame, column: str) -> pd.DataFrame:
    if column not in frame.columns:
        raise StatsError(f"no column {column!r}; the table has {', '.join(map(str, frame.columns))}")
    values = pd.to_numeric(frame[column], errors="coerce")
    if not np.all(np.isfinite(values.to_numpy(float))):
        raise StatsError(f"column {column!r} has non-numeric or non-finite values")
    return pd.DataFrame(
        {
            "y": values.to_numpy(float),
            "latency": frame["latency_s"],
            "scale": frame["scale"],
            "user": frame["user"].astype(str),
        }
    )
