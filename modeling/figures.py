"""The paper's figures as PNG files (matplotlib, Agg backend: no display needed)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
import pandas as pd
from matplotlib.axes import Axes
from matplotlib.figure import Figure
from matplotlib.patches import Rectangle

from modeling.optimal import WP, WPNormalisation, direction, weighted_performance

if TYPE_CHECKING:
    from modeling.model_file import ScaleModel
    from modeling.population import PopulationPrior

REPORT_DELAYS = 31  # points of the s*(d) curve over the model's delay range
REPORT_SAMPLES = 2000  # posterior draws per delay for P(best) / the s* quantiles

HEATMAP_METRICS = (
    ("throughput", "throughput (bits/s)"),
    ("total_error", "total error (px)"),
    ("wp", "WP (z)"),
)


def user_heatmaps(frame: pd.DataFrame, user: str, path: Path) -> None:
    """Throughput, total error and WP over (latency, scale), best cell per latency outlined in red."""
    fig, axes = plt.subplots(1, len(HEATMAP_METRICS), figsize=(15, 4), constrained_layout=True)
    _draw_heatmaps(fig, axes, frame[frame["user"] == user], user)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _draw_heatmaps(fig: Figure, axes: Sequence[Axes], own: pd.DataFrame, user: str) -> None:
    """One heatmap per ``HEATMAP_METRICS`` entry of one user's rows (which carry a "wp" column)."""
    for ax, (metric, label) in zip(axes, HEATMAP_METRICS, strict=True):
        grid = own.pivot_table(index="latency_s", columns="scale", values=metric, aggfunc="mean")
        values = grid.to_numpy()
        image = ax.imshow(values, cmap="viridis", aspect="auto", origin="lower")
        ax.set_xticks(range(grid.shape[1]), [f"{s:g}" for s in grid.columns])
        ax.set_yticks(range(grid.shape[0]), [f"{d:g}" for d in grid.index])
        ax.set(xlabel="scale", ylabel="latency (s)", title=f"{user}: {label}")
        for (i, j), value in np.ndenumerate(values):
            if np.isfinite(value):
                ax.text(j, i, f"{value:.2g}", ha="center", va="center", fontsize=7, color="w")
        for i, row in enumerate(values):
            if np.isfinite(row).any():
                j = int(np.nanargmax(direction(metric) * row))
                ax.add_patch(Rectangle((j - 0.5, i - 0.5), 1, 1, fill=False, edgecolor="red", linewidth=2.5))
        fig.colorbar(image, ax=ax, shrink=0.8)


def participant_report(
    frame: pd.DataFrame, model: ScaleModel, path: Path, *, prior: PopulationPrior | None = None
) -> None:
    """One page: the participant's heatmaps over (latency, scale) and their s*(d) with its uncertainty.

    frame holds the participant's trials (rows of other users are ignored). WP is computed as the
    model sees it (its w and normalisation; w = 0.5 pooled over the participant for other metrics).
    Below the heatmaps, s*(d) of the posterior mean over the model's delay range: on a grid of
    candidates over P(scale is best | data) shaded per delay, on an interval with its 5–95 % band;
    the best tested cell per latency, and with ``prior`` the population's s*(d) for comparison.
    """
    own = frame[frame["user"].astype(str) == model.user]
    if own.empty:
        raise ValueError(f"the frame has no trials of user {model.user!r}")
    if prior is not None and prior.metric != model.metric:
        raise ValueError(f"the prior is for metric {prior.metric!r}, the model for {model.metric!r}")
    if model.normalisation is not None and model.w is not None:
        w, norm = model.w, model.normalisation
    else:
        w, norm = 0.5, WPNormalisation.pooled(own)
    own = own.assign(**{WP: weighted_performance(own, w, norm)})
    fig, axes = plt.subplot_mosaic(
        [[m for m, _ in HEATMAP_METRICS], ["curve"] * len(HEATMAP_METRICS)],
        figsize=(15, 9),
        constrained_layout=True,
    )
    _draw_heatmaps(fig, [axes[m] for m, _ in HEATMAP_METRICS], own, model.user)
    _draw_optimal_curve(fig, axes["curve"], own, model, prior)
    metric = f"{model.metric} (w = {model.w:g})" if model.w is not None else model.metric
    fig.suptitle(
        f"{model.user}: {len(own)} trials, task {model.task}, metric {metric}, "
        f"prior: {_prior_summary(model.prior)}",
        fontsize=13,
    )
    fig.savefig(path, dpi=100)
    plt.close(fig)


def _draw_optimal_curve(
    fig: Figure, ax: Axes, own: pd.DataFrame, model: ScaleModel, prior: PopulationPrior | None
) -> None:
    lo, hi = model.delay_range_s
    delays = np.linspace(lo, hi, REPORT_DELAYS if hi > lo else 1)
    results = [model.optimal(float(d), n_samples=REPORT_SAMPLES) for d in delays]
    cells = own.pivot_table(index="latency_s", columns="scale", values=model.metric, aggfunc="mean")
    best_index = np.nanargmax(direction(model.metric) * cells.to_numpy(), axis=1)
    best_tested = cells.columns.to_numpy(float)[best_index]
    grid = None if model.candidates.scales is None else np.asarray(model.candidates.scales)

    def position(scales: np.ndarray) -> np.ndarray:
        # a grid is drawn on a categorical axis (it is far from uniform: 0.1, 0.15, 0.2, 0.4, …)
        return scales if grid is None else np.searchsorted(grid, scales)

    if grid is not None:
        p_best = np.array([[r.probabilities[s] for s in grid] for r in results]).T  # type: ignore[index]
        half_step = (delays[1] - delays[0]) / 2 if len(delays) > 1 else 0.05
        image = ax.imshow(
            p_best, cmap="Blues", vmin=0, vmax=1, aspect="auto", origin="lower", interpolation="nearest",
            extent=(lo - half_step, hi + half_step, -0.5, len(grid) - 0.5),
        )  # fmt: skip
        fig.colorbar(image, ax=ax, shrink=0.8, label="P(scale is best | data)")
        ax.set_yticks(range(len(grid)), [f"{s:g}" for s in grid])
        on_grid = np.isin(best_tested, grid)  # a tested scale outside the grid has no place on the axis
    else:
        q05, q95 = (np.array([r.quantiles[q] for r in results]) for q in (0.05, 0.95))  # type: ignore[index]
        ax.fill_between(delays, q05, q95, color="tab:blue", alpha=0.2, label="5–95 % posterior band of s*")
        on_grid = np.ones(len(best_tested), dtype=bool)
    s_star = np.array([r.scale for r in results])
    ax.plot(delays, position(s_star), "-", color="tab:orange", lw=2.5, label="s* (posterior mean surface)")
    ax.plot(
        cells.index[on_grid], position(best_tested[on_grid]), "s", color="red", ms=8, label="best tested cell"
    )
    if prior is not None:
        population = prior.optimal_scales(delays, model.candidates)
        ax.plot(delays, position(population), "--", color="0.3", lw=2, label=f"population: {prior.source}")
    ax.set(xlabel="latency (s)", ylabel="optimal scale", title=f"optimal scale s*(d) for {model.metric}")
    ax.legend(fontsize=8, loc="upper right")


def _prior_summary(description: dict[str, Any]) -> str:
    kind = description.get("kind", "unknown")
    if kind == "population":
        return f"population, {description.get('source', '')}"
    if kind == "informative":
        return f"informative, from {len(description.get('users', []))} other users"
    return str(kind)


def optimal_vs_latency(optimal: pd.DataFrame, probabilities: pd.DataFrame, path: Path) -> None:
    """s*(d) across users (mean ± SD) and within each user (posterior), side by side.

    Left: mean ± SD over users of the model's s* and of the best tested cell; behind them, each user's
    5–95 % posterior interval of s* (thin bars, dot at s*). Right: P(scale is best | data), averaged
    over users, per latency and candidate scale.
    """
    fig, (ax, ax_p) = plt.subplots(1, 2, figsize=(11, 4.2), constrained_layout=True)
    users = sorted(optimal["user"].unique())
    latencies = np.sort(optimal["latency_s"].unique())
    step = np.min(np.diff(latencies)) if len(latencies) > 1 else 1.0
    offsets = np.linspace(-0.25, 0.25, len(users)) * step
    for offset, user in zip(offsets, users, strict=True):
        own = optimal[optimal["user"] == user].sort_values("latency_s")
        x = own["latency_s"] + offset
        below = own["s_star_model"] - own["s_star_q05"]
        above = own["s_star_q95"] - own["s_star_model"]
        ax.errorbar(x, own["s_star_model"], yerr=[below, above], fmt=".", color="0.65", lw=1, ms=4, zorder=1)
    ax.plot([], [], ".", color="0.65", label="each user: s* and 90 % posterior interval")
    for column, label, marker in (
        ("s_star_model", "model (BPR, informative): mean ± SD", "o"),
        ("s_star_data", "best cell: mean ± SD", "s"),
    ):
        stats = optimal.groupby("latency_s")[column].agg(["mean", "std"])
        ax.errorbar(
            stats.index, stats["mean"], yerr=stats["std"], marker=marker, capsize=4, label=label, zorder=2
        )
    ax.set(xlabel="latency (s)", ylabel="optimal scale (WP)", title="Optimal scale vs latency")
    ax.legend(fontsize=7)
    grid = probabilities.groupby(["scale", "latency_s"])["p_best"].sum().unstack("latency_s")
    grid = grid / optimal.groupby("latency_s")["user"].nunique()  # mean over the users at each latency
    image = ax_p.imshow(grid.to_numpy(), cmap="Blues", vmin=0, vmax=1, aspect="auto", origin="lower")
    for (i, j), p in np.ndenumerate(grid.to_numpy()):
        if np.isfinite(p):
            ax_p.text(j, i, f"{p:.2f}", ha="center", va="center", fontsize=7, color="w" if p > 0.5 else "k")
    ax_p.set_xticks(range(grid.shape[1]), [f"{d:g}" for d in grid.columns])
    ax_p.set_yticks(range(grid.shape[0]), [f"{s:g}" for s in grid.index])
    ax_p.set(xlabel="latency (s)", ylabel="scale", title="P(scale is best | data), mean over users")
    fig.colorbar(image, ax=ax_p, shrink=0.8)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def ttest_grid(tests: dict[str, pd.DataFrame], path: Path) -> None:
    """Holm-adjusted p of each scale vs 1.0 per latency; * marks p_holm < 0.05, (raw p in brackets)."""
    fig, axes = plt.subplots(
        1, len(tests), figsize=(5 * len(tests), 4), constrained_layout=True, squeeze=False
    )
    for ax, (metric, table) in zip(axes[0], tests.items(), strict=True):
        grid = table.pivot(index="latency_s", columns="scale", values="p_holm")
        raw = table.pivot(index="latency_s", columns="scale", values="p")
        ax.imshow(np.log10(grid.to_numpy()), cmap="magma", vmin=-4, vmax=0, aspect="auto", origin="lower")
        for (i, j), p in np.ndenumerate(grid.to_numpy()):
            if np.isfinite(p):
                mark = "*" if p < 0.05 else ""
                ax.text(
                    j,
                    i,
                    f"{p:.3f}{mark}\n({raw.iat[i, j]:.3f})",
                    ha="center",
                    va="center",
                    fontsize=6,
                    color="c",
                )
        ax.set_xticks(range(grid.shape[1]), [f"{s:g}" for s in grid.columns])
        ax.set_yticks(range(grid.shape[0]), [f"{d:g}" for d in grid.index])
        alternative = "<" if metric != "wp" else ">"
        ax.set(xlabel="scale", ylabel="latency (s)", title=f"{metric}: H_A μ_s {alternative} μ_1.0 (Holm p)")
    fig.savefig(path, dpi=110)
    plt.close(fig)


def mse_curve(curves: dict[str, pd.DataFrame], path: Path) -> None:
    """Leave-one-user-out test MSE vs training points, informative vs noninformative prior."""
    fig, axes = plt.subplots(
        1, len(curves), figsize=(5 * len(curves), 4), constrained_layout=True, squeeze=False
    )
    for ax, (metric, table) in zip(axes[0], curves.items(), strict=True):
        ax.semilogy(table["n_train"], table["mse_informative"], "o-", label="informative prior")
        ax.semilogy(table["n_train"], table["mse_noninformative"], "s-", label="noninformative prior")
        undefined = table.loc[table["mse_noninformative"].isna(), "n_train"]
        if len(undefined):
            ax.axvspan(
                undefined.min() - 0.5, undefined.max() + 0.5, color="0.9", label="noninformative undefined"
            )
        ax.set(xlabel="training points", ylabel="test MSE", title=f"{metric}: leave-one-user-out")
        ax.legend()
    fig.savefig(path, dpi=110)
    plt.close(fig)
