"""``telescale study run`` (one participant through a study plan) and ``telescale study status``.

telescale study run --participant P01 --plan paper-2d --operator mouse --out study/
telescale study run --participant sim3 --plan adaptive --budget 10 --operator sim:3 --out study/
telescale study status study/ --participant P01

A ``--config FILE.toml`` table ``[study]`` supplies defaults for ``study run``.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from modeling.plans import DEFAULT_PRACTICE, PAPER_LATENCIES_S, PAPER_SCALES, PLANS
from teleop_core.cli import UserError
from teleop_core.cli.analysis import FIT_METRICS

PAPER_LATENCIES = ",".join(f"{d:g}" for d in PAPER_LATENCIES_S)
PAPER_SCALES_TEXT = ",".join(f"{s:g}" for s in PAPER_SCALES)


def register(subparsers: Any, parent: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    study = subparsers.add_parser(
        "study",
        help="run a participant through a study plan (the paper's protocol), resumable",
        description="Run the paper's study protocol with one participant, or show how far a study is.",
    )
    actions = study.add_subparsers(dest="study_command", required=True, metavar="ACTION")

    run = actions.add_parser(
        "run",
        parents=[parent],
        help="run a participant's trials (practice, then the plan's cells), then fit their model",
        description=(
            "A practice block, then the plan's (latency, scale) cells in an order drawn per participant, one "
            "MCAP recording per trial in DIR/P/recordings/, the trials table DIR/P/trials.csv growing as it "
            "goes. Stop at any time (Ctrl-C, or --max-trials for a break): the finished trials stay, and the "
            "same command with --resume continues where it stopped. At the end the participant's model is "
            "fitted against the population prior: DIR/P.model.json and the report DIR/P.report.png."
        ),
        epilog="example: telescale study run --participant P01 --plan paper-2d --operator mouse --out study/",
    )
    run.add_argument("--participant", required=True, metavar="P", help="participant id (names the files)")
    run.add_argument(
        "--out", required=True, type=Path, metavar="DIR", help="the study folder (DIR/P/ per participant)"
    )
    run.add_argument(
        "--operator",
        required=True,
        metavar="mouse|sim:SEED",
        help="mouse: a person at the mouse window; sim:SEED: the simulated operator of that seed",
    )
    run.add_argument(
        "--plan",
        choices=PLANS,
        default="paper-2d",
        help="paper-2d: every cell once in a per-participant order; adaptive: each next cell chosen from the "
        "posterior, --budget trials (default: paper-2d)",
    )
    run.add_argument("--budget", type=int, metavar="N", help="trials of --plan adaptive")
    run.add_argument("--resume", action="store_true", help="continue the participant's study in DIR/P")
    run.add_argument(
        "--max-trials",
        type=int,
        metavar="N",
        help="run at most N trials now, then stop (a break; --resume later)",
    )
    add_protocol_arguments(run)
    run.add_argument(
        "--follower", default="cursor2d", help="follower backend running the task (default: cursor2d)"
    )
    run.add_argument(
        "--follower-option",
        dest="follower_options",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="a field of the follower backend's config, e.g. n_targets=6 (repeatable; part of the study)",
    )
    run.add_argument(
        "--leader-option",
        dest="leader_options",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="a field of the leader device's config, e.g. a window size (repeatable)",
    )
    run.add_argument(
        "--metric", choices=FIT_METRICS, help="the metric the model optimises (default: the prior's)"
    )
    run.add_argument(
        "--prior-file",
        type=Path,
        metavar="FILE|default",
        help="population prior file ('telescale prior fit'; default: 'default', the one shipped with Telescale)",
    )
    run.add_argument(
        "--trial-timeout-s", type=float, default=900.0, help="stop when a trial takes longer (default: 900)"
    )
    run.set_defaults(handler=_run)

    status = actions.add_parser(
        "status",
        parents=[parent],
        help="show how far a participant's study is",
        epilog="example: telescale study status study/ --participant P01",
    )
    status.add_argument("out", type=Path, metavar="DIR", help="the study folder")
    status.add_argument("--participant", required=True, metavar="P", help="participant id")
    status.set_defaults(handler=_status)
    # the [study] table of --config gives the defaults of 'study run'
    return {"study": run}


def add_protocol_arguments(parser: argparse.ArgumentParser) -> None:
    """The practice block and the grid: the same flags for a live and a simulated study."""
    parser.add_argument(
        "--practice",
        type=int,
        default=len(DEFAULT_PRACTICE),
        metavar="K",
        help=f"practice trials before the plan (default: {len(DEFAULT_PRACTICE)}; 0: none)",
    )
    parser.add_argument(
        "--latencies",
        default=PAPER_LATENCIES,
        metavar="S,...",
        help=f"round-trip delays of the grid, s (default: {PAPER_LATENCIES})",
    )
    parser.add_argument(
        "--scales",
        default=PAPER_SCALES_TEXT,
        metavar="S,...",
        help=f"motion scales of the grid (default: {PAPER_SCALES_TEXT})",
    )


def float_list(text: str, flag: str) -> tuple[float, ...]:
    try:
        return tuple(float(v) for v in text.split(",") if v.strip())
    except ValueError:
        raise UserError(f"{flag} takes comma-separated numbers, got {text!r}") from None


def _run(args: argparse.Namespace) -> int:
    from modeling.population import prior_file_path
    from teleop_core.study import Operator, StudyConfig, StudyError, run_study

    if not args.out.parent.is_dir():
        raise UserError(f"--out {args.out}: folder {args.out.parent} does not exist")
    try:
        config = StudyConfig(
            out_dir=args.out,
            participant=args.participant,
            operator=Operator.parse(args.operator),
            plan=args.plan,
            budget=args.budget,
            practice=args.practice,
            latencies_s=float_list(args.latencies, "--latencies"),
            scales=float_list(args.scales, "--scales"),
            follower=args.follower,
            follower_options=tuple(args.follower_options),
            leader_options=tuple(args.leader_options),
            metric=args.metric,
            prior=prior_file_path(args.prior_file),
            resume=args.resume,
            max_trials=args.max_trials,
            trial_timeout_s=args.trial_timeout_s,
            log_level=args.log_level,
        )
        return run_study(config)
    except StudyError as exc:
        raise UserError(str(exc)) from None


def _status(args: argparse.Namespace) -> int:
    from teleop_core.study import StudyError, study_status

    try:
        print("\n".join(study_status(args.out, args.participant)))
    except StudyError as exc:
        raise UserError(str(exc)) from None
    return 0
