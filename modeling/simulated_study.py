"""A whole study with simulated operators, offline: every participant's protocol on a simulated clock.

Each participant is a ``sim-operator`` user whose seed is drawn from the study's seed, named
``sim<seed>``; its plan (``modeling.plans.make_plan``) is seeded from that name as the live study
seeds a participant's, so one (users, seed) pair always gives the same participants, cell orders,
target layouts and rows, and ``telescale study run --participant sim<N> --operator sim:<N>`` runs
the cells of simulated participant sim<N> in the same order, on the same targets.
Every trial runs the live loop's code offline (``teleop_core.offline.simulate_cell``): the practice
block first, then the cells the plan chooses until it is done (``modeling.plans.next_trial``, the
order the live study runner follows too). Its rows carry the trial's columns as the live study's do
(``Trial.columns``: practice, plan cell, target seed), numbered in the session from 0.
Participants run in parallel worker processes; each is deterministic on its own, so the result
does not depend on the number of workers.
"""

from __future__ import annotations

import functools
import multiprocessing
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from modeling.plans import (
    DEFAULT_PRACTICE,
    Cell,
    Plan,
    Row,
    make_plan,
    next_trial,
    paper_grid,
    participant_seed,
)
from teleop_core.offline import simulate_cell  # imported before the workers fork, not in each

if TYPE_CHECKING:
    from modeling.population import PopulationPrior


@dataclass(frozen=True)
class Participant:
    """One simulated participant: its name in the trials table, its operator and its plan seed."""

    user: str
    operator_seed: int
    plan_seed: int


@dataclass(frozen=True)
class StudyConfig:
    users: int
    seed: int
    plan: str = "paper-2d"  # one of modeling.plans.PLANS
    budget: int | None = None  # measured trials per participant (adaptive plan only)
    practice: tuple[Cell, ...] = DEFAULT_PRACTICE
    grid: tuple[Cell, ...] = paper_grid()
    prior: PopulationPrior | None = None  # the adaptive plan's; None: the one shipped with Telescale
    operator_rate_hz: float | None = None  # None: the sim operator's default (250 Hz)

    def __post_init__(self) -> None:
        if self.users < 1:
            raise ValueError(f"a study needs at least 1 user, got {self.users}")
        if self.seed < 0:
            raise ValueError(f"the study seed must be ≥ 0, got {self.seed}")
        self.make_plan(0)  # the plan's own checks (its name, budget, cells), before any trial runs

    def participants(self) -> tuple[Participant, ...]:
        """The study's participants: distinct operator seeds drawn from ``seed``, named ``sim<seed>``."""
        seeds = np.random.default_rng(self.seed).choice(2**31, size=self.users, replace=False)
        participants = []
        for operator_seed in (int(s) for s in seeds):
            user = f"sim{operator_seed}"
            participants.append(Participant(user, operator_seed, participant_seed(user)))
        return tuple(participants)

    def make_plan(self, plan_seed: int) -> Plan:
        return make_plan(
            self.plan,
            seed=plan_seed,
            practice=self.practice,
            grid=self.grid,
            budget=self.budget,
            prior=self.prior,
        )


@dataclass(frozen=True)
class ParticipantResult:
    participant: Participant
    plan: dict[str, Any]  # the plan's JSON, as a live study records it
    rows: list[Row]  # the measured trials, in order; ``trial`` is the index in the session
    practice: list[Row]  # the practice trials, the same columns


def simulate_participant(participant: Participant, config: StudyConfig) -> ParticipantResult:
    """Run one participant's whole session offline."""
    plan = config.make_plan(participant.plan_seed)
    rows: list[Row] = []
    practice: list[Row] = []
    while (trial := next_trial(plan, practice_done=len(practice), measured=rows)) is not None:
        row = simulate_cell(
            participant.operator_seed,
            trial.cell,
            trial_seed=trial.target_seed,
            user=participant.user,
            trial_index=trial.index,
            operator_rate_hz=config.operator_rate_hz,
        )
        row = {**row, **trial.columns()}
        (practice if trial.practice else rows).append(row)
    return ParticipantResult(participant, plan.to_json(), rows, practice)


def simulate_study(
    config: StudyConfig,
    *,
    jobs: int = 1,
    progress: Callable[[Iterable[ParticipantResult]], Iterable[ParticipantResult]] = iter,
) -> list[ParticipantResult]:
    """Every participant, in ``jobs`` worker processes; results in participant order.

    ``progress`` wraps the results as they come in (in any order), e.g. in a progress bar; it is
    called once the workers have started, so a bar's thread is never forked into them.
    """
    if jobs < 1:
        raise ValueError(f"jobs must be ≥ 1, got {jobs}")
    participants = config.participants()
    work = functools.partial(simulate_participant, config=config)
    if jobs == 1 or len(participants) == 1:
        done = list(progress(map(work, participants)))
    else:
        # fork: the workers start with everything imported (spawn would re-import numpy, scipy, …)
        with multiprocessing.get_context("fork").Pool(min(jobs, len(participants))) as pool:
            done = list(progress(pool.imap_unordered(work, participants)))
    by_user = {result.participant.user: result for result in done}
    return [by_user[p.user] for p in participants]
