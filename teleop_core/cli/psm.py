"""``telescale psm``: the dVRK PSM's models, generated from its DH table.

telescale psm export --out models/      # models/psm.xml (MuJoCo, with the task scene), models/psm.urdf
"""

from __future__ import annotations

import argparse
import logging
from pathlib import Path
from typing import Any

from teleop_core.cli import UserError

logger = logging.getLogger(__name__)

_ACTIONS = ("export",)

_DESCRIPTION = """\
export: write the MuJoCo model (psm.xml: the arm, the jaw, position actuators at a 1 ms timestep
and the task scene: board, targets, endoscope camera) and the Pinocchio model (psm.urdf: the six
arm joints and the tool frame) into a folder, both generated from robots/psm/psm_dh.json."""

_EPILOG = """\
example:
  telescale psm export --out models/
  python -m mujoco.viewer --mjcf models/psm.xml"""


def register(subparsers: Any, parent: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    sub = subparsers.add_parser(
        "psm",
        parents=[parent],
        help="the dVRK PSM's MuJoCo and Pinocchio models",
        description=_DESCRIPTION,
        epilog=_EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    sub.add_argument("action", choices=_ACTIONS, help="what to do")
    sub.add_argument(
        "--out", type=Path, required=True, metavar="DIR", help="folder to write (created if missing)"
    )
    sub.set_defaults(handler=_export)
    return {"psm": sub}


def _export(args: argparse.Namespace) -> int:
    # imported here so that building the parser for other subcommands stays light
    from robots.psm.model import mjcf, urdf

    out: Path = args.out
    files = {out / "psm.xml": mjcf(), out / "psm.urdf": urdf()}
    if out.exists() and not out.is_dir():
        raise UserError(f"--out {out} is a file; give a folder (it is created if missing)")
    try:
        out.mkdir(parents=True, exist_ok=True)
        for path, text in files.items():
            path.write_text(text)
    except OSError as exc:
        raise UserError(f"cannot write the models into {out}: {exc.strerror or exc}") from None
    logger.info("wrote %s", ", ".join(str(path) for path in files))
    return 0
