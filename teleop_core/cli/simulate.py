"""``telescale simulate-study``: the whole protocol with simulated operators, offline, then its analysis.

telescale simulate-study --users 10 --seed 0 --out study/
telescale simulate-study --users 5 --seed 1 --plan adaptive --budget 12 --out adaptive/

Writes ``trials.csv`` (the measured trials), ``practice.csv`` (the practice block, the same
columns; not modelled), ``simulated_study.json`` (the participants, their seeds and plans, the
options) and ``analysis/`` (``telescale analyze`` of the trials table). The plan flags are those
of ``telescale study run``, and a participant's plan is seeded from its name as there, so
``telescale study run --participant sim<N> --operator sim:<N>`` with the same plan flags runs
simulated participant sim<N>'s cells live, in the same order.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import shutil
import sys
import time
from pathlib import Path
from typing import Any

from modeling.plans import PLANS
from teleop_core.cli import UserError
from teleop_core.cli.study import add_protocol_arguments, float_list

log = logging.getLogger(__name__)

METADATA_FILE = "simulated_study.json"  # not study.json: a live study's, of another format
OUTPUTS = ("trials.csv", "practice.csv", METADATA_FILE, "analysis")
# The paper's game sampled the mouse at ~93 Hz; the sim operator's live default is 250 Hz. At 100 Hz
# a study simulates ~3× faster and the metrics do not move: over 96 paired trials (4 users × 24
# cells, benchmarks/simulate_study.py --users 4 --rates 250,100) throughput −0.006 ± 0.13 bit/s of
# 1.49, movement time +0.02 ± 0.14 s of 2.8, total error −0.2 ± 3.1 px of 30.2 (mean paired Δ ± SD).
OPERATOR_RATE_HZ = 100.0
QUIET_LOGGERS = ("teleop_core.gateway_core", "teleop_core.follower_core")
MIN_USERS = 3  # the analysis's paired tests and informative priors need other users


def register(subparsers: Any, parent: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    p = subparsers.add_parser(
        "simulate-study",
        parents=[parent],
        help="run a whole study with simulated operators offline, then analyze it",
        description="Every simulated participant runs the protocol (practice block, then the plan's "
        "cells) through the live loop's code on a simulated clock, without waiting in real time. "
        f"Writes trials.csv, practice.csv, {METADATA_FILE} and the analysis (as 'telescale analyze') "
        "into the output folder. A participant simN's plan is seeded from its name, as 'telescale "
        "study run --participant simN --operator sim:N' seeds it: with the same plan flags both run "
        "the same cells in the same order.",
        epilog="example: telescale simulate-study --users 10 --seed 0 --out study/",
    )
    p.add_argument("--users", type=int, required=True, help=f"simulated participants (≥ {MIN_USERS})")
    p.add_argument(
        "--seed", type=int, required=True, help="study seed: which simulated participants (simN) take part"
    )
    p.add_argument("--out", type=Path, required=True, help="output folder (new or empty)")
    p.add_argument(
        "--plan",
        choices=PLANS,
        default="paper-2d",
        help="paper-2d: every cell once in a per-participant order; adaptive: each next cell chosen from the "
        "posterior, --budget trials (default: paper-2d)",
    )
    p.add_argument(
        "--budget", type=int, metavar="N", help="measured trials per participant (--plan adaptive)"
    )
    add_protocol_arguments(p)
    p.add_argument(
        "--prior-file",
        type=Path,
        metavar="FILE|default",
        help="population prior of --plan adaptive ('telescale prior fit'; default: 'default', the one "
        "shipped with Telescale)",
    )
    p.add_argument(
        "--jobs",
        type=int,
        default=os.cpu_count() or 1,
        help="worker processes, for the simulation and the analysis (default: the CPU count)",
    )
    # analyze's default: the subsets of one n are solved as one batch, so fewer barely save time
    p.add_argument(
        "--repeats", type=int, default=50, help="random subsets per n in leave-one-user-out (default 50)"
    )
    p.add_argument("--w", type=float, default=0.5, help="weight of error in WP (default 0.5)")
    p.add_argument(
        "--operator-rate-hz",
        type=float,
        default=OPERATOR_RATE_HZ,
        help=f"sample the simulated operators at this rate (default {OPERATOR_RATE_HZ:g}; live: 250)",
    )
    p.add_argument(
        "--force",
        action="store_true",
        help=f"replace this command's outputs ({', '.join(OUTPUTS)}) in a non-empty folder",
    )
    p.set_defaults(handler=run_simulate_study)
    return {"simulate-study": p}


def run_simulate_study(args: argparse.Namespace) -> int:
    config = _study_config(args)
    if args.jobs < 1:
        raise UserError(f"--jobs must be ≥ 1, got {args.jobs}")
    if args.repeats < 1:
        raise UserError(f"--repeats must be ≥ 1, got {args.repeats}")
    if not 0.0 <= args.w <= 1.0:
        raise UserError(f"--w must be in [0, 1], got {args.w}")
    out: Path = args.out
    _prepare_out(out, force=args.force)
    # imported once the input is known to be good: the analysis's imports take seconds
    from modeling.analysis import AnalysisError, analyze
    from modeling.population import prior_file_path
    from modeling.simulated_study import simulate_study
    from modeling.trials import read_trials, write_text_atomic, write_trials
    from teleop_core.cli.analysis import _progress
    from teleop_core.offline import OfflineError

    started_s = time.monotonic()
    if not log.isEnabledFor(logging.DEBUG):
        # the cores log every trial's start ("following …", "scale …"): thousands of lines in a
        # study; their warnings (a follower holding) still show
        for name in QUIET_LOGGERS:
            logging.getLogger(name).setLevel(logging.WARNING)
    log.info(
        "simulating %d users (seed %d, plan %s%s), %d jobs, operator at %s Hz",
        config.users,
        config.seed,
        config.plan,
        "" if config.budget is None else f", budget {config.budget}",
        args.jobs,
        f"{config.operator_rate_hz:g}",
    )

    def progress(results: Any) -> Any:
        from tqdm import tqdm

        return tqdm(results, total=config.users, unit="user", file=sys.stderr, leave=False)

    try:
        results = simulate_study(config, jobs=args.jobs, progress=progress)
    except OfflineError as exc:  # a trial that did not end within the simulated time limit
        raise UserError(f"the simulation failed: {exc}") from None
    simulated_s = time.monotonic() - started_s
    rows = [row for result in results for row in result.rows]
    practice = [row for result in results for row in result.practice]
    write_trials(rows, out / "trials.csv")
    write_trials(practice, out / "practice.csv")
    prior_path = prior_file_path(args.prior_file)  # None: the shipped prior, as a live study records it
    study = {
        "format": "telescale-simulated-study",
        "version": 1,
        "users": config.users,
        "seed": config.seed,
        "plan": config.plan,
        "budget": config.budget,
        "practice": [cell.to_json() for cell in config.practice],
        "grid": [cell.to_json() for cell in config.grid],
        "prior": None
        if config.prior is None
        else {
            "path": None if prior_path is None else str(prior_path.resolve()),
            "source": config.prior.source,
        },
        "operator": "sim-operator",
        "operator_rate_hz": config.operator_rate_hz,
        "task": "cursor2d",
        "analysis": {"w": args.w, "repeats": args.repeats},
        "participants": [
            {
                "user": r.participant.user,
                "operator_seed": r.participant.operator_seed,
                "plan_seed": r.participant.plan_seed,
                "trials": len(r.rows),
                "practice_trials": len(r.practice),
                "plan": r.plan,
            }
            for r in results
        ],
    }
    write_text_atomic(out / METADATA_FILE, json.dumps(study, indent=1) + "\n")
    log.info(
        "simulated %d trials (+%d practice) of %d users in %.1f s; wrote %s",
        len(rows),
        len(practice),
        config.users,
        simulated_s,
        out / "trials.csv",
    )
    analysis_started_s = time.monotonic()
    try:
        written = analyze(
            read_trials(out / "trials.csv"),
            out / "analysis",
            w=args.w,
            n_repeats=args.repeats,
            jobs=args.jobs,
            progress=_progress,
        )
    except AnalysisError as exc:
        # e.g. an adaptive plan's small budget leaves cells the analysis needs untried
        raise UserError(f"wrote {out / 'trials.csv'}, but its analysis failed: {exc}") from None
    log.info("analysed in %.1f s", time.monotonic() - analysis_started_s)
    print(
        f"wrote {out / 'trials.csv'} ({len(rows)} trials of {config.users} users), practice.csv, "
        f"{METADATA_FILE} and {len(written)} analysis files in {out / 'analysis'} "
        f"({time.monotonic() - started_s:.0f} s)"
    )
    return 0


def _study_config(args: argparse.Namespace) -> Any:
    if args.users < MIN_USERS:
        raise UserError(
            f"--users must be ≥ {MIN_USERS}: the analysis (paired tests, informative priors) needs at "
            f"least {MIN_USERS} users, got {args.users}"
        )
    if args.seed < 0:
        raise UserError(f"--seed must be ≥ 0, got {args.seed}")
    if not 1.0 <= args.operator_rate_hz <= 10_000.0:
        raise UserError(f"--operator-rate-hz must be in [1, 10000] Hz, got {args.operator_rate_hz}")
    if args.prior_file is not None and args.plan != "adaptive":
        raise UserError(f"--prior-file is for --plan adaptive; plan {args.plan} does not use a prior")
    # the live study's own checks of these flags (it loads the loop; so does the simulation)
    from modeling.population import prior_file_path
    from modeling.simulated_study import StudyConfig
    from teleop_core.study import build_grid, load_prior, practice_cells

    try:
        grid = build_grid(float_list(args.latencies, "--latencies"), float_list(args.scales, "--scales"))
        practice = practice_cells(args.practice)
        prior = None
        if args.plan == "adaptive":
            prior = load_prior(prior_file_path(args.prior_file), follower="cursor2d", metric=None)
        return StudyConfig(
            users=args.users,
            seed=args.seed,
            plan=args.plan,
            budget=args.budget,
            practice=practice,
            grid=grid,
            prior=prior,
            operator_rate_hz=args.operator_rate_hz,
        )
    except ValueError as exc:  # a StudyError too: one line either way
        raise UserError(str(exc)) from None


def _prepare_out(out: Path, *, force: bool) -> None:
    """Refuse a non-empty folder unless ``force``; then remove this command's earlier outputs, so
    that an earlier run's files (a user's heatmap, say) never mix with this run's."""
    if out.exists() and not out.is_dir():
        raise UserError(f"--out {out} exists and is not a folder")
    if out.is_dir() and any(out.iterdir()):
        if not force:
            raise UserError(
                f"--out {out} is not empty: give a new folder, or --force to replace "
                f"{', '.join(OUTPUTS)} in it"
            )
        for name in OUTPUTS:
            path = out / name
            if path.is_dir():
                shutil.rmtree(path)
            else:
                path.unlink(missing_ok=True)
    out.mkdir(parents=True, exist_ok=True)
