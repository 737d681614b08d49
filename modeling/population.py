"""A population prior in a file: fitted once from many users, then used to fit each new participant.

The prior is the empirical-Bayes NIG of ``modeling.priors`` fitted on every user of a trials table
(``fit_population_prior``), saved with everything needed to put a new participant's trials into the
same units: the feature scaling (the prior's m and V are coefficients of the scaled features) and,
for WP, the population's z-score constants. ``fit_participant`` turns one participant's trials into
a ``ScaleModel`` whose posterior is that prior updated with their trials: the same computation as
``fitting.fit_user_model`` with the prior read from the file instead of refitted on the table's
other users.

The package ships the prior of the published MotionScaling 2-D study (``PopulationPrior.default()``,
``modeling/data/population_prior.json``). To regenerate it (``scripts/fit_population_prior.sh``)::

    telescale import motionscaling-tables ../shared/data/motionscaling/2d --out published.csv
    telescale prior fit published.csv --source "published MotionScaling 2D data" \\
        --out modeling/data/population_prior.json
"""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from modeling.bpr import NIG, FeatureScaler, ImproperPosteriorError, ScaleFeature
from modeling.fitting import FitError, prepare
from modeling.model_file import ScaleModel, nig_from_json, nig_to_json
from modeling.optimal import WP, Candidates, WPNormalisation, best_scales, design, direction
from modeling.priors import DEFAULT_REGULARISERS, fit_informative_prior
from modeling.trials import write_text_atomic

PRIOR_FORMAT = "telescale-population-prior"
PRIOR_VERSION = 1
DEFAULT_PRIOR_FILE = "population_prior.json"  # in the package folder modeling/data/
SHIPPED_PRIOR = "default"  # the name a --prior-file argument gives the prior shipped with the package


class PriorFileError(ValueError):
    """A population prior file that cannot be used; the message names the file and the problem."""


@dataclass(frozen=True)
class PopulationPrior:
    """An informative prior over users of one task and metric, in its own feature scaling and units."""

    task: str  # follower backend of the trials, "cursor2d" for the published data
    metric: str  # "wp", "throughput", "total_error", …
    w: float | None  # WP weight of error (None unless metric == "wp")
    normalisation: WPNormalisation | None  # WP z-score constants pooled over the population
    scaler: FeatureScaler  # the feature scaling the prior's m, V are expressed in
    prior: NIG
    candidates: Candidates  # the scales every population user was tested at: s* is searched there
    users: tuple[str, ...]
    regulariser: float  # the λ chosen by leave-one-user-out predictive MSE
    source: str  # e.g. "published MotionScaling 2D data (7 users)"
    latencies_s: tuple[float, ...]  # the latencies the population was tested at (for summaries)

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> PopulationPrior:
        """Read and validate a prior file; raises ``PriorFileError`` naming the file and the problem."""
        path = Path(path)
        try:
            obj = json.loads(path.read_text(), parse_constant=_reject_non_finite)
        except FileNotFoundError:
            raise PriorFileError(f"{path}: no such population prior file") from None
        except (OSError, UnicodeDecodeError, ValueError) as exc:
            raise PriorFileError(f"{path}: not a readable JSON population prior file ({exc})") from None
        if not isinstance(obj, dict) or obj.get("format") != PRIOR_FORMAT:
            raise PriorFileError(
                f'{path}: not a Telescale population prior (expected "format": {PRIOR_FORMAT!r}); '
                "make one with 'telescale prior fit'"
            )
        if obj.get("version") != PRIOR_VERSION:
            raise PriorFileError(
                f"{path}: population prior version {obj.get('version')!r}, this Telescale reads version "
                f"{PRIOR_VERSION}; refit it with 'telescale prior fit'"
            )
        try:
            return cls._from_json(obj)
        except KeyError as exc:
            raise PriorFileError(f"{path}: malformed population prior (missing field {exc})") from None
        except (TypeError, ValueError, IndexError) as exc:
            raise PriorFileError(f"{path}: malformed population prior ({exc})") from None

    def save(self, path: str | os.PathLike[str]) -> None:
        write_text_atomic(Path(path), json.dumps(self.to_json(), indent=1, allow_nan=False) + "\n")

    @classmethod
    def default(cls) -> PopulationPrior:
        """The prior shipped with the package: the published 2-D study, cursor2d, WP with w = 0.5."""
        with resources.as_file(resources.files("modeling") / "data" / DEFAULT_PRIOR_FILE) as path:
            return cls.load(path)

    @classmethod
    def resolve(cls, arg: str | os.PathLike[str] | None) -> PopulationPrior:
        """The prior a --prior-file argument names (``prior_file_path``): its file, or the shipped one."""
        path = prior_file_path(arg)
        return cls.default() if path is None else cls.load(path)

    def values(self, frame: pd.DataFrame) -> tuple[np.ndarray, np.ndarray]:
        """(Φ, y) of the rows of frame (one participant's trials) in this prior's units.

        WP is z-scored with the population's constants, never the participant's own: the prior's m
        predicts WP in those units, and a participant's few trials would give noisy, biased constants
        (all slow, say, would still centre at 0) that make their WP incomparable with the prior.
        """
        return design(
            frame, self.scaler, self.metric, w=self.w or 0.0, norm=self.normalisation
        )  # only WP reads w

    def optimal_scales(self, delay_s: np.ndarray, candidates: Candidates | None = None) -> np.ndarray:
        """s*(d) of the population's mean surface (the prior's m) at each delay."""
        chosen = candidates or self.candidates
        return best_scales(self.prior.m, self.scaler, direction(self.metric), chosen, delay_s)[0]

    def describe(self) -> dict[str, Any]:
        """The provenance a participant's model file keeps in its ``prior`` field."""
        return {
            "kind": "population",
            "source": self.source,
            "task": self.task,
            "users": list(self.users),
            "regulariser": self.regulariser,
            "regulariser_chosen_by": "leave-one-user-out predictive MSE",
            **nig_to_json(self.prior),
        }

    def to_json(self) -> dict[str, Any]:
        return {
            "format": PRIOR_FORMAT,
            "version": PRIOR_VERSION,
            "source": self.source,
            "task": self.task,
            "metric": self.metric,
            "w": self.w,
            "normalisation": None if self.normalisation is None else self.normalisation.to_json(),
            "feature_scaling": self.scaler.to_json(),
            "prior": nig_to_json(self.prior),
            "candidates": self.candidates.to_json(),
            "users": list(self.users),
            "latencies_s": list(self.latencies_s),
            "regulariser": self.regulariser,
        }

    @classmethod
    def _from_json(cls, obj: dict[str, Any]) -> PopulationPrior:
        task, metric = obj["task"], obj["metric"]
        if not isinstance(task, str) or not task:
            raise ValueError(f"task must be a follower name, got {task!r}")
        direction(metric)
        w, normalisation = obj["w"], obj["normalisation"]
        if metric == WP:
            if not (isinstance(w, int | float) and 0.0 <= w <= 1.0) or normalisation is None:
                raise ValueError(f"metric 'wp' needs w in [0, 1] and a normalisation, got w = {w!r}")
            normalisation = WPNormalisation.from_json(normalisation)
            if min(normalisation.throughput_sd, normalisation.total_error_sd) <= 0:
                raise ValueError("normalisation standard deviations must be > 0")
        elif w is not None or normalisation is not None:
            raise ValueError(f"w and normalisation must be null for metric {metric!r}")
        prior = nig_from_json(obj["prior"], what="prior")
        try:
            prior.require_proper()
        except ImproperPosteriorError as exc:
            raise ValueError(f"the prior is not a proper NIG: {exc}") from None
        users = obj["users"]
        if not isinstance(users, list) or len(users) < 2 or not all(isinstance(u, str) for u in users):
            raise ValueError(f"users must be a list of at least 2 names, got {users!r}")
        regulariser = float(obj["regulariser"])
        if not regulariser > 0:
            raise ValueError(f"regulariser must be > 0, got {regulariser}")
        source, latencies_s = obj["source"], obj["latencies_s"]
        if not isinstance(source, str):
            raise ValueError(f"source must be a text describing the data, got {source!r}")
        if not (
            isinstance(latencies_s, list)
            and latencies_s
            and all(isinstance(d, int | float) and not isinstance(d, bool) for d in latencies_s)
        ):
            raise ValueError(f"latencies_s must be a non-empty list of delays in s, got {latencies_s!r}")
        return cls(
            task=task,
            metric=metric,
            w=None if w is None else float(w),
            normalisation=normalisation,
            scaler=FeatureScaler.from_json(obj["feature_scaling"]),
            prior=prior,
            candidates=Candidates.from_json(obj["candidates"]),
            users=tuple(users),
            regulariser=regulariser,
            source=source,
            latencies_s=tuple(float(d) for d in latencies_s),
        )


def prior_file_path(arg: str | os.PathLike[str] | None) -> Path | None:
    """The file a --prior-file argument names; None for the shipped prior (no argument, or 'default')."""
    if arg is None or os.fspath(arg) == SHIPPED_PRIOR:
        return None
    return Path(arg)


def fit_population_prior(
    frame: pd.DataFrame,
    *,
    metric: str = WP,
    w: float = 0.5,
    task: str = "cursor2d",
    source: str = "",
    regularisers: Sequence[float] = DEFAULT_REGULARISERS,
    scale_feature: ScaleFeature = "linear",
) -> PopulationPrior:
    """The empirical-Bayes prior of every user in frame, with its scaling and normalisation.

    Raises ``FitError`` for too few users or a table that gives no WP normalisation. ``source``
    (default: "N users of <task>") is stored as the prior's provenance, with the user count appended.
    ``scale_feature`` (linear or log scale) is stored in the feature scaling, so every participant
    fitted against the prior uses it.
    """
    data = prepare(frame, metric, w=w, scale_feature=scale_feature)
    if len(data.users) < 2:
        raise FitError(
            f"a population prior needs at least 2 users, the table has {len(data.users)} "
            f"({', '.join(data.users) or 'none'})"
        )
    try:
        fitted = fit_informative_prior(data.datasets(data.users), regularisers=regularisers)
    except ValueError as exc:
        raise FitError(str(exc)) from None
    # s* is searched only at the scales every population user was tested at: elsewhere the prior
    # extrapolates for some of them
    shared_scales = set.intersection(*(set(g["scale"].astype(float)) for g in data.frames.values()))
    if not shared_scales:
        raise FitError("the users share no tested scale, so the prior has no common scale grid")
    users_note = f"{len(data.users)} users"
    return PopulationPrior(
        task=task,
        metric=metric,
        w=data.w,
        normalisation=data.normalisation,
        scaler=data.scaler,
        prior=fitted.prior,
        candidates=Candidates.grid(sorted(shared_scales)),
        users=data.users,
        regulariser=fitted.regulariser,
        source=f"{source} ({users_note})" if source else f"{users_note} of {task}",
        latencies_s=tuple(float(d) for d in np.unique(frame["latency_s"].to_numpy(float))),
    )


def fit_participant(
    frame: pd.DataFrame, user: str, prior: PopulationPrior, *, candidates: Candidates | None = None
) -> ScaleModel:
    """One participant's model: the population prior updated with their trials (rows of user in frame).

    The model's delay range is the hull of the participant's tested latencies and the population's:
    inside the population's range the posterior is constrained by the population's trials even at
    latencies the participant was not tested at (that is what the prior is for), and beyond it the
    participant's own trials support it. Outside both the gateway clamps. ``candidates`` defaults to
    the prior's scale grid.
    """
    own = frame[frame["user"].astype(str) == user]
    if own.empty:
        users = ", ".join(sorted(frame["user"].astype(str).unique())) or "none"
        raise FitError(f"unknown user {user!r}; the table has users {users}")
    try:
        Phi, y = prior.values(own)
        posterior = prior.prior.update(Phi, y)
    except ValueError as exc:
        raise FitError(f"user {user!r} ({len(own)} trials): {exc}") from None
    delays = own["latency_s"].to_numpy(float)
    lo, hi = prior.scaler.delay_range_s
    return ScaleModel.build(
        user=user,
        task=prior.task,
        metric=prior.metric,
        w=prior.w,
        normalisation=prior.normalisation,
        scaler=prior.scaler,
        prior=prior.describe(),
        posterior=posterior,
        candidates=candidates or prior.candidates,
        delay_range_s=(min(lo, float(delays.min())), max(hi, float(delays.max()))),
        n_points=len(own),
    )


def _reject_non_finite(constant: str) -> float:
    raise ValueError(f"non-finite number {constant} (every value of a prior file must be finite)")


__all__ = [
    "DEFAULT_PRIOR_FILE",
    "PRIOR_FORMAT",
    "PRIOR_VERSION",
    "SHIPPED_PRIOR",
    "PopulationPrior",
    "PriorFileError",
    "fit_participant",
    "fit_population_prior",
    "prior_file_path",
]
