"""Subcommands for MCAP recordings: record, recover, replay and trials."""

from __future__ import annotations

import argparse
import logging
import os
import sys
from pathlib import Path

from teleop_core.cli import UserError
from teleop_core.cli.loop import add_bus_arguments, bus_config

log = logging.getLogger(__name__)


def register(
    subparsers: argparse._SubParsersAction, parent: argparse.ArgumentParser
) -> dict[str, argparse.ArgumentParser]:
    registry = {}

    p = subparsers.add_parser(
        "record",
        parents=[parent],
        help="record every message of a session to an MCAP file",
        description=(
            "Subscribe to telescale/<session>/** and write every message as it travelled, with its receive "
            "time and the JSON Schema of its type, to a chunked, zstd-compressed MCAP file, with the "
            "processes' configurations as metadata. Stops cleanly on Ctrl-C or SIGTERM; a SIGKILL loses "
            "at most the last second ('telescale recover' rescues the rest)."
        ),
        epilog="example: telescale record --session lab1 --out lab1.mcap --meta user=alice --meta trials=10",
    )
    p.add_argument("--out", required=True, type=Path, metavar="FILE.mcap", help="the recording to write")
    p.add_argument(
        "--meta",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="session metadata, e.g. --meta user=alice (repeatable; 'user' names the participant)",
    )
    p.add_argument("--id", dest="recorder_id", default="recorder", help="recorder id (default: recorder)")
    add_bus_arguments(p)
    p.set_defaults(handler=_record)
    registry["record"] = p

    p = subparsers.add_parser(
        "recover",
        parents=[parent],
        help="rescue what a truncated (killed) recording holds into a complete MCAP file",
        description="Read BROKEN.mcap record by record up to its end or first damage and write all it holds "
        "(channels, schemas, messages, metadata) to a complete FIXED.mcap.",
        epilog="example: telescale recover lab1.mcap lab1-fixed.mcap",
    )
    p.add_argument("broken", type=Path, metavar="BROKEN.mcap")
    p.add_argument("fixed", type=Path, metavar="FIXED.mcap")
    p.set_defaults(handler=_recover)
    registry["recover"] = p

    p = subparsers.add_parser(
        "replay",
        parents=[parent],
        help="republish a recording with its original timing",
        description=(
            "Publish a recording's messages (payloads verbatim) at their recorded times, scaled by --speed. "
            "--only leader replays only the leaders' samples, so a recorded operator drives a fresh gateway "
            "and follower; --session replays into another session (default: the recorded one)."
        ),
        epilog=(
            "example: telescale replay lab1.mcap --only leader --session rerun "
            "--wait-for gateway/gateway --wait-for follower/follower"
        ),
    )
    p.add_argument("recording", type=Path, metavar="FILE.mcap")
    p.add_argument("--speed", type=float, default=1.0, help="time scale, > 0 (2 = twice as fast; default: 1)")
    p.add_argument("--only", choices=["leader"], help="replay only the leaders' samples")
    p.add_argument(
        "--wait-for",
        action="append",
        default=[],
        metavar="ROLE/ID",
        help="wait until this process is on the bus before starting, e.g. gateway/gateway (repeatable)",
    )
    p.add_argument(
        "--wait-timeout-s", type=float, default=30.0, help="give up waiting after this long (default: 30)"
    )
    add_bus_arguments(p, session_help="session to replay into (default: the recorded one)")
    p.set_defaults(handler=_replay, session=None)
    registry["replay"] = p

    p = subparsers.add_parser(
        "trials",
        parents=[parent],
        help="compute the trials table from a recording",
        description="Compute the trials table from a recording and print it (and write it with --out). "
        "By default (--from recording) each trial is recomputed from the recorded follower states and clicks "
        "with the live task's metric code (the states are at 100 Hz, so the values are close to, not identical "
        "with, the live ones); a trial the recording cut off before its last click is logged and left out. "
        "--from events gives the follower's own trial_end metrics instead, as the live demo printed them.",
        epilog="example: telescale trials lab1.mcap --out lab1.csv",
    )
    p.add_argument("recording", type=Path, metavar="FILE.mcap")
    p.add_argument("--out", type=Path, metavar="TRIALS.csv", help="also write the table to this CSV")
    p.add_argument("--user", help="participant name in the table (default: the recording's user metadata)")
    p.add_argument(
        "--from",
        dest="source",
        choices=("recording", "events"),
        default="recording",
        help="recording: recompute the metrics from the recorded states and clicks (default); "
        "events: the follower's own trial_end metrics",
    )
    p.set_defaults(handler=_trials)
    registry["trials"] = p
    return registry


def parse_meta(pairs: list[str]) -> dict[str, str]:
    meta = {}
    for pair in pairs:
        key, sep, value = pair.partition("=")
        if not sep or not key:
            raise UserError(f"--meta takes KEY=VALUE, got {pair!r}")
        meta[key] = value
    return meta


def _record(args: argparse.Namespace) -> int:
    from bridges.recording import ZENOH_RUNTIME, RecorderConfig, recorder_bus, run_recorder
    from teleop_core.bus import open_bus
    from teleop_core.clock import stop_on_signals

    if not args.out.parent.is_dir():
        raise UserError(f"--out {args.out}: folder {args.out.parent} does not exist")
    try:
        config = RecorderConfig(
            out=args.out,
            bus=recorder_bus(bus_config(args)),
            recorder_id=args.recorder_id,
            meta=parse_meta(args.meta),
        )
    except ValueError as exc:
        raise UserError(str(exc)) from None
    os.environ.setdefault("ZENOH_RUNTIME", ZENOH_RUNTIME)  # read when Zenoh starts, at the first session
    stop = stop_on_signals()
    try:
        with open_bus(config.bus, stop=stop) as bus:
            bus.serve_config("recorder", config.recorder_id, {"role": "recorder", "out": str(config.out)})
            run_recorder(config, bus, stop)
    except ConnectionError as exc:
        raise UserError(str(exc)) from None
    except OSError as exc:
        raise UserError(f"--out {args.out}: {exc.strerror}") from None
    return 0


def _recover(args: argparse.Namespace) -> int:
    from bridges.recording import RecordingError, recover

    try:
        report = recover(args.broken, args.fixed)
    except RecordingError as exc:
        raise UserError(str(exc)) from None
    except OSError as exc:
        raise UserError(f"{args.fixed}: {exc.strerror}") from None
    state = "complete" if report.complete else f"stopped early: {report.damage}"
    log.info(
        "%s: %s; rescued %d messages (%.1f s) on %d topics and %d metadata records into %s",
        args.broken,
        state,
        report.messages,
        report.span_s,
        len(report.counts),
        report.metadata,
        args.fixed,
    )
    for topic, count in sorted(report.counts.items()):
        print(f"{count:8d}  {topic}")
    return 0


def _replay(args: argparse.Namespace) -> int:
    from bridges.recording import RecordingError
    from bridges.replay import ReplayConfig, replayed_session, run_replay
    from teleop_core.bus import open_bus
    from teleop_core.clock import stop_on_signals

    try:
        if args.session is None:
            args.session = replayed_session(args.recording)
        config = ReplayConfig(
            path=args.recording,
            bus=bus_config(args),
            speed=args.speed,
            only_leader=args.only == "leader",
            wait_for=frozenset(args.wait_for),
            wait_timeout_s=args.wait_timeout_s,
        )
    except (RecordingError, ValueError) as exc:
        raise UserError(str(exc)) from None
    stop = stop_on_signals()
    try:
        with open_bus(config.bus, stop=stop) as bus:
            sent = run_replay(config, bus, stop)
    except (ConnectionError, RecordingError, TimeoutError) as exc:
        raise UserError(str(exc)) from None
    if not sent and not stop.is_set():
        held = "no leader sample" if config.only_leader else "no message"
        raise UserError(f"{args.recording}: nothing to replay, the recording holds {held}")
    return 0


def _trials(args: argparse.Namespace) -> int:
    from bridges.recording import RecordingError, recorded_trials
    from modeling.trials import format_rows, write_trials

    try:
        rows = recorded_trials(args.recording, user=args.user, source=args.source)
    except RecordingError as exc:
        raise UserError(str(exc)) from None
    if not rows:
        missing = "no trial_end task event" if args.source == "events" else "no trial with all its clicks"
        raise UserError(f"{args.recording}: the recording holds no finished trial ({missing})")
    sys.stdout.write(format_rows(rows))
    if args.out is not None:
        try:
            write_trials(rows, args.out)
        except OSError as exc:  # e.g. a folder on the path is a file, or no permission
            raise UserError(f"--out {args.out}: cannot write the table: {exc.strerror or exc}") from None
        log.info("wrote %d trials to %s", len(rows), args.out)
    return 0
