"""``telescale view``: a session live, or a recording, in Rerun."""

from __future__ import annotations

import argparse
import contextlib
import logging
import os
from pathlib import Path
from typing import TYPE_CHECKING

from teleop_core.cli import UserError
from teleop_core.cli.loop import add_bus_arguments, bus_config

if TYPE_CHECKING:  # rerun, zenoh and numpy load only when the subcommand runs, not for --help
    import rerun as rr

    from bridges.rerun_view import Sink

log = logging.getLogger(__name__)

_DESCRIPTION = """\
View a session in Rerun: live (no FILE: a process of its own beside the loop, subscribed to
telescale/<session>/**, decimated to the display rate) or a recording (FILE.mcap). The view opens on
the 2D task or the 3D PSM scene with the leader's undelayed path (in follower coordinates), the
commanded and the follower's paths, the endoscope image where there is one, the measured RTT, the
applied delays and the scale over time, and the trial events.

Where it goes: --spawn a viewer here (the default; needs a display), --save FILE.rrd, or
--connect rerun+http://HOST:PORT/proxy to a viewer running elsewhere. --connect also takes Zenoh
endpoints (tcp/HOST:PORT), as for every role: a value with "://" is a viewer URL. A live view stops
on Ctrl-C or SIGTERM and closes its .rrd cleanly."""

_EPILOG = """\
examples:
  telescale view --session lab1 --save lab1.rrd
  telescale view --session lab1 --connect rerun+http://10.0.0.5:9876/proxy --connect tcp/10.0.0.2:7447
  telescale view lab1.mcap --save lab1.rrd && rerun lab1.rrd"""


def register(
    subparsers: argparse._SubParsersAction, parent: argparse.ArgumentParser
) -> dict[str, argparse.ArgumentParser]:
    p = subparsers.add_parser(
        "view",
        parents=[parent],
        help="view a session live, or a recording, in Rerun",
        description=_DESCRIPTION,
        epilog=_EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument(
        "recording", nargs="?", type=Path, metavar="FILE.mcap", help="a recording to view (default: live)"
    )
    p.add_argument("--save", metavar="FILE.rrd", help="write the view to this .rrd file")
    p.add_argument("--spawn", action="store_true", help="spawn a Rerun viewer here (the default)")
    p.add_argument(
        "--display-hz", type=float, default=30.0, help="live: how often the view is updated (default: 30)"
    )
    add_bus_arguments(p)
    p.set_defaults(handler=_view)
    return {"view": p}


def _view(args: argparse.Namespace) -> int:
    zenoh_endpoints = [value for value in args.connect if "://" not in value]
    sink = _sink(args, viewer_urls=[value for value in args.connect if "://" in value])
    if args.recording is not None:
        return _offline(args.recording, sink)
    return _live(argparse.Namespace(**{**vars(args), "connect": zenoh_endpoints}), sink)


def yield_to_the_loop() -> None:
    """Run this process (its threads, and those they start) only when a core is otherwise idle.

    The viewer is a display and shares its cores with the loop's processes: under Linux's SCHED_IDLE
    any of them that wakes takes a core from it at once. Measured with benchmarks/viewer_cost.py on
    the shared 2-core machine (loop p99 with minus without the viewer, D = 0, means of 4 runs): nice
    10 +1.3 ms, nice 19 +0.9 ms, SCHED_IDLE +0.3 ms. The loop leaves most of two cores idle, so the
    viewer keeps up; on a machine saturated for seconds it falls behind, and only once its socket
    buffers were full would it hold up the senders. Where there is no SCHED_IDLE: nice 19.
    """
    if not hasattr(os, "SCHED_IDLE"):
        os.nice(19)
        return
    for thread_id in os.listdir("/proc/self/task"):  # those already running too (Rerun's, from import)
        with contextlib.suppress(ProcessLookupError):  # one that ended meanwhile
            os.sched_setscheduler(int(thread_id), os.SCHED_IDLE, os.sched_param(0))


def _sink(args: argparse.Namespace, *, viewer_urls: list[str]) -> Sink:
    from bridges.rerun_view import Sink

    chosen = [name for name, given in (("--save", args.save), ("--spawn", args.spawn)) if given]
    chosen += [f"--connect {url}" for url in viewer_urls]
    if len(chosen) > 1:
        raise UserError(f"the view goes to one place: choose one of {', '.join(chosen)}")
    try:
        if args.save:
            return Sink("save", args.save)
        if viewer_urls:
            return Sink("connect", viewer_urls[0])
        return Sink("spawn")
    except ValueError as exc:
        raise UserError(str(exc)) from None


def _offline(path: Path, sink: Sink) -> int:
    from bridges.recording import RecordingError
    from bridges.rerun_view import close_recording, convert_recording, recording_session

    try:
        session, hint = recording_session(path)
    except RecordingError as exc:
        raise UserError(str(exc)) from None
    recording = _open(session, sink)
    try:
        report = convert_recording(path, recording, hint=hint)
    except RecordingError as exc:
        close_recording(recording)
        if sink.kind == "save":
            Path(sink.target).unlink(missing_ok=True)  # a partial view would pass for the whole
        raise UserError(f"{exc} (no view written)") from None
    close_recording(recording)
    log.info(
        "viewed %d messages of session %s as a %s scene (%d rows, %d messages without a schema skipped)",
        report.messages,
        session,
        (report.kind or "empty").upper(),
        report.rows,
        report.skipped,
    )
    return 0


def _live(args: argparse.Namespace, sink: Sink) -> int:
    from bridges.live_view import LiveViewConfig, run_live_view, viewer_bus
    from bridges.rerun_view import close_recording
    from teleop_core.bus import open_bus
    from teleop_core.clock import stop_on_signals

    try:
        config = LiveViewConfig(bus=bus_config(args), display_hz=args.display_hz)
    except ValueError as exc:
        raise UserError(str(exc)) from None
    stop = stop_on_signals()
    yield_to_the_loop()  # before Zenoh's and Rerun's sinks start their threads: they inherit it
    recording = _open(config.bus.session, sink)
    try:
        with open_bus(viewer_bus(config), stop=stop) as bus:
            run_live_view(config, bus, recording, stop)
    except ConnectionError as exc:
        raise UserError(str(exc)) from None
    finally:
        close_recording(recording)
    return 0


def _open(session: str, sink: Sink) -> rr.RecordingStream:
    from bridges.rerun_view import open_recording

    try:
        return open_recording(session, sink)
    except ValueError as exc:
        raise UserError(str(exc)) from None
