"""The paper's figures as PNG files (matplotlib, Agg backend: no display needed)."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
import pandas as pd
from matplotlib.patches import Rectangle

from modeling.optimal import direction

HEATMAP_METRICS = (
    ("throughput", "throughput (bits/s)"),
    ("total_error", "total error (px)"),
    ("wp", "WP (z)"),
)


def user_heatmaps(frame: pd.DataFrame, user: str, path: Path) -> None:
    """Throughput, total error and WP over (latency, scale), best cell per latency outlined in red."""
    own = frame[frame["user"] == user]
    fig, axes = plt.subplots(1, len(HEATMAP_METRICS), figsize=(15, 4), constrained_layout=True)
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
    fig.savefig(path, dpi=110)
    plt.close(fig)


def optimal_vs_latency(optimal: pd.DataFrame, path: Path) -> None:
    """Mean ± SD over users of s*(d): the model's and the best tested cell's."""
    fig, ax = plt.subplots(figsize=(5, 4), constrained_layout=True)
    for column, label, marker in (
        ("s_star_model", "model (BPR, informative)", "o"),
        ("s_star_data", "best cell", "s"),
    ):
        stats = optimal.groupby("latency_s")[column].agg(["mean", "std"])
        ax.errorbar(stats.index, stats["mean"], yerr=stats["std"], marker=marker, capsize=4, label=label)
    ax.set(xlabel="latency (s)", ylabel="optimal scale (WP)", title="Optimal scale vs latency (mean ± SD)")
    ax.legend()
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
