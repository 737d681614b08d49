"""Study plans: which (latency, scale) cell each trial of a participant runs.

A plan is asked for the next cell after every measured trial, with the rows measured so far, and
answers ``None`` when the participant is done. It is deterministic given its configuration and
those rows, so a study interrupted after any trial resumes with exactly the cell it would have run.

``paper-2d`` is the paper's protocol: a practice block (not modelled), then the 24 cells of
latency {0, 0.25, 0.5, 0.75} s × scale {0.1, 0.15, 0.2, 0.4, 0.7, 1.0} in an order randomised per
participant from a recorded seed. The adaptive plan (``modeling.calibration``) picks each next cell
from the posterior instead.
"""

from __future__ import annotations

import hashlib
import math
from abc import ABC, abstractmethod
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np

if TYPE_CHECKING:
    from modeling.population import PopulationPrior

PLANS: tuple[str, ...] = ("paper-2d", "adaptive")
PAPER_LATENCIES_S: tuple[float, ...] = (0.0, 0.25, 0.5, 0.75)
PAPER_SCALES: tuple[float, ...] = (0.1, 0.15, 0.2, 0.4, 0.7, 1.0)

Row = Mapping[str, Any]  # a trials-table row (``modeling.trials``)


@dataclass(frozen=True, order=True)
class Cell:
    """One condition of the study: the emulated round-trip delay and the motion scale."""

    latency_s: float
    scale: float

    def __post_init__(self) -> None:
        if not (math.isfinite(self.latency_s) and 0.0 <= self.latency_s <= 10.0):
            raise ValueError(f"a cell's latency must be in [0, 10] s, got {self.latency_s}")
        if not (math.isfinite(self.scale) and 0.0 < self.scale <= 10.0):
            raise ValueError(f"a cell's scale must be in (0, 10], got {self.scale}")

    def label(self) -> str:
        """A file-name-safe label, as the authors named their trial files: ``l0.25s0.4``."""
        return f"l{self.latency_s:g}s{self.scale:g}"

    def to_json(self) -> list[float]:
        return [self.latency_s, self.scale]

    @classmethod
    def from_json(cls, value: Sequence[float]) -> Cell:
        latency_s, scale = value
        return cls(float(latency_s), float(scale))


# the paper's participants had a five-minute practice session; four trials at the grid's corners
# and middle show the clutch at a small scale and the overshoot of a long delay before any counts
DEFAULT_PRACTICE: tuple[Cell, ...] = (Cell(0.0, 1.0), Cell(0.0, 0.2), Cell(0.5, 0.4), Cell(0.75, 0.1))


def paper_grid() -> tuple[Cell, ...]:
    """The paper's 24 cells, latency-major."""
    return tuple(Cell(d, s) for d in PAPER_LATENCIES_S for s in PAPER_SCALES)


def participant_seed(participant: str) -> int:
    """A stable seed from a participant id (the same on every machine and Python version)."""
    return int.from_bytes(hashlib.sha256(participant.encode()).digest()[:4], "big")


def row_cell(row: Row) -> Cell:
    """The plan cell a trials-table row ran.

    The live study runner records the cell it asked for (``cell_latency_s``, ``cell_scale``) next
    to the measured round trip and scale, which differ from it by the network's and the clock's
    noise; rows without those columns (offline, or the authors' data) ran exactly their values.
    """
    if row.get("cell_latency_s") is not None and row.get("cell_scale") is not None:
        return Cell(float(row["cell_latency_s"]), float(row["cell_scale"]))
    return Cell(float(row["latency_s"]), float(row["scale"]))


class Plan(Protocol):
    """What a study runner asks of a plan."""

    name: str
    seed: int  # everything random in the plan comes from it; recorded with the study
    practice: tuple[Cell, ...]

    def next_cell(self, measured: Sequence[Row]) -> Cell | None:
        """The cell of the next measured trial after ``measured`` (in order), or None when done."""
        ...

    @property
    def planned_trials(self) -> int:
        """How many measured trials the plan runs (for progress displays)."""
        ...

    def to_json(self) -> dict[str, Any]: ...


class BudgetPlan(ABC):
    """A plan of ``budget`` measured trials, each one's cell picked by ``choose`` (the adaptive plan,
    the benchmarks' baselines): the budget is kept here, so all of them stop alike."""

    budget: int

    @property
    def planned_trials(self) -> int:
        return self.budget

    def next_cell(self, measured: Sequence[Row]) -> Cell | None:
        return self.choose(measured) if len(measured) < self.budget else None

    @abstractmethod
    def choose(self, measured: Sequence[Row]) -> Cell:
        """The next trial's cell after ``measured``, some of the budget being left."""


@dataclass(frozen=True)
class FixedOrderPlan:
    """Every cell once, in an order fixed up front (``paper-2d``: the paper's grid, shuffled)."""

    cells: tuple[Cell, ...]
    seed: int
    practice: tuple[Cell, ...] = ()
    name: str = "paper-2d"

    def __post_init__(self) -> None:
        if not self.cells:
            raise ValueError("a plan needs at least one cell")

    @classmethod
    def paper_2d(
        cls,
        seed: int,
        *,
        practice: Sequence[Cell] = DEFAULT_PRACTICE,
        grid: Sequence[Cell] | None = None,
    ) -> FixedOrderPlan:
        """The paper's grid (or ``grid``) in an order drawn from ``seed``."""
        cells = list(paper_grid() if grid is None else grid)
        order = np.random.default_rng(seed).permutation(len(cells))
        return cls(tuple(cells[i] for i in order), seed, tuple(practice))

    @property
    def planned_trials(self) -> int:
        return len(self.cells)

    def next_cell(self, measured: Sequence[Row]) -> Cell | None:
        return self.cells[len(measured)] if len(measured) < len(self.cells) else None

    def to_json(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "seed": self.seed,
            "practice": [c.to_json() for c in self.practice],
            "cells": [c.to_json() for c in self.cells],
        }


def make_plan(
    name: str,
    *,
    seed: int,
    practice: Sequence[Cell] = DEFAULT_PRACTICE,
    grid: Sequence[Cell] | None = None,
    budget: int | None = None,
    prior: PopulationPrior | None = None,
) -> Plan:
    """The study plan ``name`` (one of ``PLANS``): the one place a plan is built, live or offline.

    ``paper-2d`` runs every cell of ``grid`` (the paper's by default) once; ``adaptive`` runs
    ``budget`` trials chosen from the posterior of ``prior`` (the shipped population by default).
    """
    if name not in PLANS:
        raise ValueError(f"unknown plan {name!r}; plans: {', '.join(PLANS)}")
    if name == "paper-2d":
        if budget is not None:
            raise ValueError("a budget is for the adaptive plan; paper-2d runs every cell once")
        return FixedOrderPlan.paper_2d(seed, practice=practice, grid=grid)
    if budget is None:
        raise ValueError("the adaptive plan needs a budget: how many measured trials it may run")
    if budget < 1:
        raise ValueError(f"the budget must be at least 1 trial, got {budget}")
    # imported here: calibration loads scipy and pandas, which the fixed plans do not need
    from modeling.calibration import AdaptivePlan
    from modeling.population import PopulationPrior

    population = PopulationPrior.default() if prior is None else prior
    return AdaptivePlan.from_population(population, budget=budget, seed=seed, practice=practice, grid=grid)


@dataclass(frozen=True)
class Trial:
    """One trial of a session: its place in the session, its cell, and the seed of its targets."""

    index: int  # 0-based over the whole session, practice first
    cell: Cell
    practice: bool
    target_seed: int  # the follower's layout of targets (ring orientation and direction)

    def columns(self) -> dict[str, Any]:
        """What a trials-table row records of its trial besides the measurement (live and offline)."""
        return {
            "practice": int(self.practice),
            "cell_latency_s": self.cell.latency_s,
            "cell_scale": self.cell.scale,
            "target_seed": self.target_seed,
        }


def target_seed(plan_seed: int, index: int) -> int:
    """A different, reproducible target layout for every trial of a session."""
    return int(np.random.SeedSequence([plan_seed, index]).generate_state(1)[0])


def next_trial(plan: Plan, *, practice_done: int, measured: Sequence[Row]) -> Trial | None:
    """The session's next trial after ``practice_done`` practice trials and the ``measured`` rows.

    The one place that says the protocol's order, for the live study runner and offline studies
    alike: the practice block first, then whatever the plan chooses, until it says it is done.
    """
    if practice_done < len(plan.practice):
        cell = plan.practice[practice_done]
        return Trial(practice_done, cell, True, target_seed(plan.seed, practice_done))
    cell = plan.next_cell(measured)
    if cell is None:
        return None
    index = len(plan.practice) + len(measured)
    return Trial(index, cell, False, target_seed(plan.seed, index))
