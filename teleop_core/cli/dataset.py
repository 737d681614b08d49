"""``telescale import``: turn an external study's raw data into a trials table."""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

from teleop_core.cli import UserError

logger = logging.getLogger(__name__)

_SOURCES = ("motionscaling", "motionscaling-tables")
# modeling.metrics.SIMPSON_RULES (a test keeps them equal), spelled out because importing that
# module loads scipy, which would add about a second to every `telescale` start.
_SIMPSON_RULES = ("cartwright", "avg")

_DESCRIPTION = """\
Import one user's raw trials and write them as a trials table (one row per trial).

motionscaling: a user folder of the MotionScaling 2-D study (Lim et al.), holding
l<latency>s<scale>.csv raw logs, their target_data_l<latency>s<scale>.csv files and
tested_params.csv (the run order, used for the trial number).

motionscaling-tables: the study's folder of user folders (shared/data/motionscaling/2d), read
from the published per-user metric_df.csv tables (every user, every cell; no raw files needed)."""

_EPILOG = """\
example:
  telescale import motionscaling data/user_xiao --user xiao --simpson avg --out xiao.csv
  telescale import motionscaling-tables ../shared/data/motionscaling/2d --out published.csv

The published metric_df.csv tables were made with two SciPy generations; pick --simpson to
match them: cartwright for colin, yutong, jason; avg for xiao, sujaan, shreya."""


def register(
    subparsers: argparse._SubParsersAction, parent: argparse.ArgumentParser
) -> dict[str, argparse.ArgumentParser]:
    sub = subparsers.add_parser(
        "import",
        parents=[parent],
        help="import an external data set as a trials table",
        description=_DESCRIPTION,
        epilog=_EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    sub.add_argument("source", choices=_SOURCES, help="format of the data set")
    sub.add_argument(
        "folder", type=Path, metavar="FOLDER", help="the user's folder (motionscaling) or the study's"
    )
    sub.add_argument(
        "--user", metavar="NAME", help="user name written in every row (motionscaling: required)"
    )
    sub.add_argument("--out", required=True, type=Path, metavar="TRIALS.csv", help="trials table to write")
    sub.add_argument(
        "--simpson",
        choices=_SIMPSON_RULES,
        default="cartwright",
        help="OSD integration over an even number of samples: cartwright = SciPy >= 1.11, "
        "avg = older SciPy's even='avg' (default: cartwright)",
    )
    sub.set_defaults(handler=_import)
    return {"import": sub}


def _import(args: argparse.Namespace) -> int:
    # Imported here so that building the parser for other subcommands stays light.
    from modeling.motionscaling import import_to_csv
    from modeling.published import load_published
    from modeling.trials import TrialsTableError, write_trials

    try:
        if args.source == "motionscaling-tables":
            frame = load_published(args.folder)
            write_trials(frame.to_dict("records"), args.out)
            logger.info(
                "wrote %d published cells of %d users to %s", len(frame), frame["user"].nunique(), args.out
            )
            return 0
        if args.user is None:
            raise UserError("motionscaling needs --user NAME")
        rows = import_to_csv(args.folder, user=args.user, out=args.out, simpson=args.simpson)
    except TrialsTableError as exc:
        raise UserError(str(exc)) from None
    except OSError as exc:
        raise UserError(f"{exc.filename}: {exc.strerror}") from None
    logger.info("wrote %d trials of user %s to %s", rows, args.user, args.out)
    return 0
