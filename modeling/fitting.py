"""From a trials table to a per-user ``ScaleModel``: metric values, feature scaling, prior, posterior."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import pandas as pd

from modeling.bpr import NIG, FeatureScaler, ImproperPosteriorError, ScaleFeature
from modeling.model_file import ScaleModel
from modeling.optimal import WP, Candidates, WPNormalisation, design, direction
from modeling.priors import DEFAULT_REGULARISERS, fit_informative_prior, noninformative_posterior

PRIORS: tuple[str, ...] = ("informative", "noninformative")


class FitError(ValueError):
    """Data that cannot give a model; the message names the user and the reason."""


@dataclass(frozen=True)
class PreparedData:
    """Every user's design and metric values in one shared feature scaling and normalisation."""

    metric: str
    w: float | None
    normalisation: WPNormalisation | None
    scaler: FeatureScaler
    users: tuple[str, ...]
    features: dict[str, np.ndarray]  # user → Φ (N, 6)
    values: dict[str, np.ndarray]  # user → y (N,)
    frames: dict[str, pd.DataFrame]

    def datasets(self, users: Sequence[str]) -> list[tuple[np.ndarray, np.ndarray]]:
        return [(self.features[u], self.values[u]) for u in users]


def prepare(
    frame: pd.DataFrame,
    metric: str,
    *,
    w: float = 0.5,
    reference: pd.DataFrame | None = None,
    scale_feature: ScaleFeature = "linear",
) -> PreparedData:
    """Every user's (Φ, y), with one feature scaling and one WP normalisation.

    Feature scaling spans the design of the whole frame (inputs only); ``scale_feature`` is
    ``FeatureScaler``'s (linear: the paper). WP z-scores are pooled over reference (default: the
    whole frame, i.e. all training users).
    """
    try:
        direction(metric)
        if metric == WP and not 0.0 <= w <= 1.0:
            raise ValueError(f"w must be in [0, 1], got {w}")
        normalisation = (
            WPNormalisation.pooled(frame if reference is None else reference) if metric == WP else None
        )
        scaler = FeatureScaler.from_data(
            frame["scale"].to_numpy(float), frame["latency_s"].to_numpy(float), scale_feature
        )
    except ValueError as exc:
        raise FitError(str(exc)) from None
    frames = {str(u): g for u, g in frame.groupby("user", sort=True)}
    designs = {u: design(g, scaler, metric, w=w, norm=normalisation) for u, g in frames.items()}
    features = {u: Phi for u, (Phi, _) in designs.items()}
    values = {u: y for u, (_, y) in designs.items()}
    return PreparedData(
        metric, w if metric == WP else None, normalisation, scaler, tuple(frames), features, values, frames
    )


def posterior_for(
    data: PreparedData,
    user: str,
    *,
    prior: str,
    prior_users: Sequence[str] | None = None,
    regularisers: Sequence[float] = DEFAULT_REGULARISERS,
) -> tuple[NIG, dict[str, object]]:
    """The user's posterior and a JSON description of its prior (informative: fitted on prior_users)."""
    if user not in data.users:
        raise FitError(f"unknown user {user!r}; the table has users {', '.join(data.users)}")
    if prior not in PRIORS:
        raise FitError(f"unknown prior {prior!r}; choose one of {', '.join(PRIORS)}")
    Phi, y = data.features[user], data.values[user]
    try:
        if prior == "noninformative":
            return noninformative_posterior(Phi, y), {"kind": "noninformative"}
        others = [u for u in (prior_users if prior_users is not None else data.users) if u != user]
        if len(others) < 2:
            raise FitError(
                f"user {user!r}: the informative prior needs at least 2 other users in the table, got "
                f"{len(others)} ({', '.join(others) or 'none'}); use --prior noninformative"
            )
        fitted = fit_informative_prior(data.datasets(others), regularisers=regularisers)
        description = {
            "kind": "informative",
            "users": others,
            "regulariser": fitted.regulariser,
            "regulariser_chosen_by": "leave-one-user-out predictive MSE",
            "held_out_mse": {str(k): v for k, v in fitted.held_out_mse.items()},
            "held_out_nll": {str(k): v for k, v in fitted.held_out_nll.items()},
            "m": fitted.prior.m.tolist(),
            "V": fitted.prior.V.tolist(),
            "a": fitted.prior.a,
            "b": fitted.prior.b,
        }
        return fitted.prior.update(Phi, y), description
    except ImproperPosteriorError as exc:
        raise FitError(f"user {user!r} ({len(y)} points): {exc}") from None


def fit_user_model(
    frame: pd.DataFrame,
    user: str,
    *,
    metric: str,
    task: str = "cursor2d",
    w: float = 0.5,
    prior: str = "informative",
    candidates: Candidates | None = None,
    scale_feature: ScaleFeature = "linear",
) -> ScaleModel:
    """Fit one user's model (informative prior from every other user in the frame).

    ``task`` is the follower backend the trials were run on; the gateway refuses a model of another.
    ``scale_feature``: the surface is a quadratic in the scale ("linear", the paper) or in its log.
    """
    data = prepare(frame, metric, w=w, scale_feature=scale_feature)
    posterior, description = posterior_for(data, user, prior=prior)
    own = data.frames[user]
    delays = own["latency_s"].to_numpy(float)
    return ScaleModel.build(
        user=user,
        task=task,
        metric=metric,
        w=data.w,
        normalisation=data.normalisation,
        scaler=data.scaler,
        prior=description,
        posterior=posterior,
        candidates=candidates or Candidates.grid(own["scale"].unique()),
        delay_range_s=(float(delays.min()), float(delays.max())),
        n_points=len(own),
    )
