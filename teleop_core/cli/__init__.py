"""The ``telescale`` command: one CLI, a subcommand per job.

Each submodule registers its subcommands with ``register(subparsers)``; a handler receives the
parsed arguments and returns the exit code. Any subcommand takes ``--config FILE.toml``: the table
named after the subcommand (``[gateway]``, ``[fit]``, …) supplies defaults, flags override them.
A ``UserError`` (bad input, a missing file) prints one line and exits with 2, never a traceback.
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
import tomllib
from collections.abc import Callable, Sequence
from pathlib import Path

Handler = Callable[[argparse.Namespace], int]


class UserError(Exception):
    """A problem the user can fix: printed as one line, exit code 2."""


def _config_parent() -> argparse.ArgumentParser:
    parent = argparse.ArgumentParser(add_help=False)
    parent.add_argument(
        "--config",
        type=Path,
        metavar="FILE.toml",
        help="TOML file whose [<subcommand>] table supplies defaults for these options",
    )
    parent.add_argument(
        "--log-level",
        default=os.environ.get("TELESCALE_LOG", "INFO"),
        choices=["DEBUG", "INFO", "WARNING", "ERROR"],
        help="logging level (default: $TELESCALE_LOG or INFO)",
    )
    return parent


def build_parser() -> tuple[argparse.ArgumentParser, dict[str, argparse.ArgumentParser]]:
    from teleop_core.cli import analysis, dataset, loop, psm, recording, simulate, study, view

    parser = argparse.ArgumentParser(
        prog="telescale",
        description="Teleoperation under network delay with per-user optimal motion scaling.",
        epilog="Run 'telescale demo' for a complete delayed trial on this machine.",
    )
    subparsers = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    registry: dict[str, argparse.ArgumentParser] = {}
    parent = _config_parent()
    for module in (loop, dataset, analysis, recording, view, psm, study, simulate):
        registry.update(module.register(subparsers, parent))
    return parser, registry


def _apply_toml_defaults(sub: argparse.ArgumentParser, command: str, path: Path) -> None:
    try:
        table = tomllib.loads(path.read_text()).get(command, {})
    except OSError as exc:
        raise UserError(f"cannot read config {path}: {exc.strerror}") from None
    except tomllib.TOMLDecodeError as exc:
        raise UserError(f"config {path} is not valid TOML: {exc}") from None
    actions = {action.dest: action for action in sub._actions}
    values = {key.replace("-", "_"): value for key, value in table.items()}
    unknown = sorted(key for key in values if key not in actions)
    if unknown:
        raise UserError(f"config {path} [{command}]: unknown option(s) {unknown}")
    for key, value in values.items():
        choices = actions[key].choices
        if choices is not None and value not in choices:
            raise UserError(f"config {path} [{command}]: {key} = {value!r} is not one of {sorted(choices)}")
    # repeatable options (connect, listen, cfg, -o) take the file's list and add the flags' to it
    sub.set_defaults(**values)


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    parser, registry = build_parser()
    args = parser.parse_args(argv)
    try:
        if args.config is not None:
            _apply_toml_defaults(registry[args.command], args.command, args.config)
            args = parser.parse_args(argv)
        logging.basicConfig(
            level=args.log_level,
            format="%(asctime)s %(levelname)s %(name)s: %(message)s",
            stream=sys.stderr,
        )
        handler: Handler = args.handler
        return handler(args)
    except UserError as exc:
        print(f"telescale {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
