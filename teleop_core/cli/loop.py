"""Subcommands of the teleoperation loop: leader, gateway, follower, router and demo."""

from __future__ import annotations

import argparse
import dataclasses
import logging
import threading
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

from teleop_core.cli import UserError

if TYPE_CHECKING:  # the roles import zenoh and numpy: only when a subcommand runs, not for --help
    from robots.base import FollowerBackend, LeaderDevice
    from teleop_core.bus import Bus, BusConfig
    from teleop_core.roles.gateway import GatewayConfig
    from teleop_core.scaling import ScalePolicy

log = logging.getLogger(__name__)


def add_bus_arguments(
    parser: argparse.ArgumentParser,
    *,
    session_help: str = "session name: the keys' telescale/<session>/ prefix (default: default)",
) -> None:
    group = parser.add_argument_group("bus (Zenoh)")
    group.add_argument("--session", default="default", help=session_help)
    group.add_argument(
        "--mode",
        choices=["peer", "client"],
        default="peer",
        help="Zenoh mode (client needs --connect to a router)",
    )
    group.add_argument(
        "--connect",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help="endpoint to connect to, e.g. tcp/10.0.0.2:7447 (repeatable)",
    )
    group.add_argument(
        "--listen",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help="endpoint to listen on, e.g. tcp/0.0.0.0:7447 (repeatable)",
    )
    group.add_argument(
        "--no-multicast-scouting",
        action="store_true",
        help="do not discover peers by multicast (use explicit endpoints)",
    )
    group.add_argument(
        "--zenoh-config", type=Path, metavar="FILE", help="a Zenoh JSON5 configuration file to start from"
    )
    group.add_argument(
        "--cfg",
        action="append",
        default=[],
        metavar="KEY:VALUE",
        help="a raw Zenoh setting, VALUE in JSON5 (repeatable)",
    )


def bus_config(args: argparse.Namespace, *, mode: str | None = None) -> BusConfig:
    from teleop_core.bus import BusConfig

    try:
        return BusConfig(
            session=args.session,
            mode=mode or args.mode,
            connect=tuple(args.connect),
            listen=tuple(args.listen),
            multicast_scouting=not args.no_multicast_scouting,
            zenoh_config=args.zenoh_config,
            overrides=tuple(args.cfg),
        )
    except ValueError as exc:
        raise UserError(str(exc)) from None


def _options_argument(parser: argparse.ArgumentParser, what: str) -> None:
    parser.add_argument(
        "-o",
        "--option",
        dest="options",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help=f"a field of the {what}'s config, e.g. -o seed=3 (repeatable; see 'telescale plugins')",
    )


def register(
    subparsers: argparse._SubParsersAction, parent: argparse.ArgumentParser
) -> dict[str, argparse.ArgumentParser]:
    registry = {}

    p = subparsers.add_parser(
        "leader",
        parents=[parent],
        help="publish an input device's poses (simulated operator, scripted trajectory)",
        description="Stream a leader device over Zenoh and feed it the delayed feedback that comes back.",
        epilog="example: telescale leader --device sim-operator -o seed=3 --connect tcp/192.168.1.10:7447",
    )
    p.add_argument("--device", default="sim-operator", help="leader device plug-in (default: sim-operator)")
    p.add_argument("--id", dest="leader_id", default="leader", help="leader id in the keys (default: leader)")
    p.add_argument(
        "--seed", type=int, help="the device's seed (sim-operator: which simulated user), as -o seed=N"
    )
    _options_argument(p, "device")
    add_bus_arguments(p)
    p.set_defaults(handler=_leader)
    registry["leader"] = p

    p = subparsers.add_parser(
        "gateway",
        parents=[parent],
        help="emulate the network (delay, jitter, trace, loss) and apply motion scaling",
        description=(
            "Relay leader samples to the follower and follower states back, through emulated delay lines, "
            "applying motion scaling with clutch. Delays given as round trip are split evenly between directions."
        ),
        epilog="example: telescale gateway --delay 0.25 --jitter 0.01 --jitter-dist pareto --scale 0.4",
    )
    p.add_argument(
        "--delay",
        type=float,
        default=0.0,
        metavar="S",
        help="round-trip delay in s, split evenly (default: 0)",
    )
    p.add_argument(
        "--forward-delay",
        type=float,
        metavar="S",
        help="one-way leader->follower delay in s (overrides --delay)",
    )
    p.add_argument(
        "--return-delay",
        type=float,
        metavar="S",
        help="one-way follower->leader delay in s (overrides --delay)",
    )
    p.add_argument(
        "--jitter",
        type=float,
        default=0.0,
        metavar="S",
        help="per-direction jitter: SD (normal, pareto) or half-width (uniform), s",
    )
    p.add_argument(
        "--jitter-dist",
        choices=["uniform", "normal", "pareto"],
        default="uniform",
        help="jitter distribution (default: uniform)",
    )
    p.add_argument(
        "--trace",
        type=Path,
        metavar="CSV",
        help="round-trip delay trace, CSV time_s,delay_s (held until the next row)",
    )
    p.add_argument(
        "--loss",
        type=float,
        default=0.0,
        metavar="P",
        help="probability that a message is lost, each direction (default: 0)",
    )
    p.add_argument(
        "--policy",
        choices=["fixed", "schedule", "model"],
        default="fixed",
        help="scale policy: fixed --scale, a --schedule per trial, or a user's --model following the "
        "measured RTT (default: fixed)",
    )
    p.add_argument("--scale", type=float, default=1.0, help="motion scale for --policy fixed (default: 1.0)")
    p.add_argument(
        "--schedule", default="", metavar="S1,S2,...", help="one scale per trial for --policy schedule"
    )
    add_model_policy_arguments(p)
    p.add_argument("--id", dest="gateway_id", default="gateway", help="gateway id (default: gateway)")
    p.add_argument("--leader-id", default="leader", help="leader to relay (default: leader)")
    p.add_argument("--follower-id", default="follower", help="follower to relay to (default: follower)")
    p.add_argument("--status-hz", type=float, default=10.0, help="status rate (default: 10)")
    p.add_argument("--seed", type=int, help="seed for jitter and loss draws (default: random)")
    p.add_argument(
        "--frame-rotation",
        default="1,0,0,0",
        metavar="W,X,Y,Z|rpy:R,P,Y",
        help="rotation from the leader's frame to the follower's: a unit quaternion or roll,pitch,yaw "
        "in degrees (default: identity)",
    )
    add_bus_arguments(p)
    p.set_defaults(handler=_gateway)
    registry["gateway"] = p

    p = subparsers.add_parser(
        "follower",
        parents=[parent],
        help="run a follower backend (the 2D task, ...) driven by the gateway's commands",
        description="Run a follower backend at a fixed rate; hold on a stale command stream and resume without a jump.",
        epilog="example: telescale follower --backend cursor2d -o trials=3 -o seed=1",
    )
    p.add_argument("--backend", default="cursor2d", help="follower backend plug-in (default: cursor2d)")
    p.add_argument(
        "--id", dest="follower_id", default="follower", help="follower id in the keys (default: follower)"
    )
    p.add_argument(
        "--rate-hz",
        type=float,
        help="control rate: backend steps, watchdog (default: the backend's, cursor2d 100)",
    )
    p.add_argument(
        "--state-rate-hz", type=float, default=100.0, help="rate of the published state (default: 100)"
    )
    p.add_argument(
        "--watchdog-ms",
        type=float,
        default=100.0,
        help="hold when no command came for this long (default: 100)",
    )
    p.add_argument(
        "--max-speed", type=float, help="clamp the commanded speed, backend units/s (default: off)"
    )
    p.add_argument("--exit-when-done", action="store_true", help="exit once the backend's task is finished")
    _options_argument(p, "backend")
    add_bus_arguments(p)
    p.set_defaults(handler=_follower)
    registry["follower"] = p

    p = subparsers.add_parser(
        "router",
        parents=[parent],
        help="run a Zenoh router for processes on several machines",
        description="A Zenoh router (a Python session in router mode). Run the roles with --mode client --connect <this endpoint>.",
        epilog="example: telescale router --listen tcp/0.0.0.0:7447",
    )
    add_bus_arguments(p)
    p.set_defaults(handler=_router)
    registry["router"] = p

    p = subparsers.add_parser(
        "plugins",
        parents=[parent],
        help="list the installed leader devices and follower backends with their options",
    )
    p.set_defaults(handler=_plugins)
    registry["plugins"] = p

    p = subparsers.add_parser(
        "demo",
        parents=[parent],
        help="run a whole delayed trial on this machine: leader, gateway and follower processes over loopback",
        description=(
            "Start a simulated operator, the gateway and the 2D task follower as three processes talking only "
            "over Zenoh on loopback, run the trials and print the trials table."
        ),
        epilog="example: telescale demo --delay 0.25 --scale 0.4 --seed 1 --trials 2 --out trials.csv",
    )
    p.add_argument(
        "--delay", type=float, default=0.25, metavar="S", help="round-trip delay in s (default: 0.25)"
    )
    p.add_argument("--scale", type=float, default=0.4, help="motion scale (default: 0.4)")
    p.add_argument("--seed", type=int, default=0, help="simulated user and target layout (default: 0)")
    p.add_argument("--trials", type=int, default=1, help="number of trials (default: 1)")
    p.add_argument("--user", help="user name in the table (default: sim<seed>)")
    p.add_argument("--out", type=Path, help="also write the trials table to this CSV")
    p.add_argument(
        "--timeout-s", type=float, default=120.0, help="give up a trial after this long (default: 120)"
    )
    p.add_argument("--follower", default="cursor2d", help="follower backend (default: cursor2d)")
    p.add_argument(
        "--record",
        type=Path,
        metavar="FILE.mcap",
        help="record the session to this MCAP file (telescale record)",
    )
    p.add_argument(
        "--trace",
        type=Path,
        metavar="CSV",
        help="round-trip delay trace for the gateway, CSV time_s,delay_s (instead of --delay)",
    )
    p.add_argument(
        "--policy",
        choices=["fixed", "model"],
        default="fixed",
        help="the gateway's scale policy: fixed --scale, or --model following the RTT (default: fixed)",
    )
    add_model_policy_arguments(p)
    p.set_defaults(handler=_demo)
    registry["demo"] = p
    return registry


def add_model_policy_arguments(parser: argparse.ArgumentParser) -> None:
    group = parser.add_argument_group(
        "model policy (--policy model)",
        "The scale follows s*(RTT) of a per-user model file (telescale fit). The target changes only when "
        "s* differs, the filtered RTT moved more than the band since the last change and both held for the "
        "dwell time; the scale then ramps to it at the maximum rate, re-anchored at every step so the "
        "follower never jumps. The gateway refuses a follower whose backend is not the model's task.",
    )
    group.add_argument("--model", type=Path, metavar="FILE", help="model file (JSON, from 'telescale fit')")
    group.add_argument(
        "--model-metric",
        default="wp",
        metavar="METRIC",
        help="the metric the model must optimise; another is refused (default: wp)",
    )
    group.add_argument(
        "--model-band-ms",
        type=float,
        default=50.0,
        metavar="MS",
        help="hysteresis: the RTT must move more than this since the last change (default: 50)",
    )
    group.add_argument(
        "--model-dwell-s",
        type=float,
        default=1.0,
        metavar="S",
        help="a change must be called for this long before it is made (default: 1.0)",
    )
    group.add_argument(
        "--model-max-rate",
        type=float,
        default=0.5,
        metavar="PER_S",
        help="fastest change of the applied scale, scale units per s (default: 0.5)",
    )
    group.add_argument(
        "--model-start-scale",
        type=float,
        metavar="S",
        help="scale before any RTT is measured (default: the model's s* at zero delay)",
    )


def model_policy(args: argparse.Namespace) -> tuple[ScalePolicy, str]:
    """The ``--policy model`` policy and the follower task its model was fitted on."""
    from modeling.model_file import ModelFileError, ScaleModel
    from teleop_core.scaling import ModelScale, check_scale

    if args.model is None:
        raise UserError("--policy model needs --model FILE, a model file from 'telescale fit'")
    try:
        model = ScaleModel.load(args.model)
    except ModelFileError as exc:
        raise UserError(f"{exc}; give --model a file written by 'telescale fit'") from None
    if model.metric != args.model_metric:
        raise UserError(
            f"{args.model}: a model of metric {model.metric!r}, but the gateway expects {args.model_metric!r}; "
            f"fit one with 'telescale fit --metric {args.model_metric}' (or pass --model-metric {model.metric})"
        )
    try:
        check_scale(min(model.table_scale))
        check_scale(max(model.table_scale))
        policy = ModelScale(
            model,
            band_s=args.model_band_ms / 1e3,
            dwell_s=args.model_dwell_s,
            max_rate_per_s=args.model_max_rate,
            start_scale=args.model_start_scale,
            label=f"{args.model} (user {model.user}, task {model.task}, metric {model.metric})",
        )
    except ValueError as exc:
        raise UserError(f"--policy model: {exc}") from None
    return policy, model.task


def describe(config: Any, plugin: FollowerBackend | LeaderDevice | None = None) -> dict[str, Any]:
    """A role's configuration as JSON-able data, with its plug-in's full config (defaults included)."""
    description: dict[str, Any] = {"config": dataclasses.asdict(config)}
    if plugin is not None:
        description["plugin"] = {"name": plugin.name, "config": dataclasses.asdict(plugin.config)}
    return description


def _run_role(
    args: argparse.Namespace,
    role: str,
    run: Callable[[Bus, threading.Event], object],
    *,
    process_id: str,
    description: dict[str, Any],
) -> int:
    from teleop_core.bus import open_bus
    from teleop_core.clock import stop_on_signals

    stop = stop_on_signals()
    config = bus_config(args, mode="router" if role == "router" else None)
    try:
        with open_bus(config, stop=stop) as bus:
            bus.serve_config(role, process_id, {"role": role, **description})
            run(bus, stop)
    except ConnectionError as exc:
        raise UserError(str(exc)) from None
    log.info("%s stopped", role)
    return 0


def _leader(args: argparse.Namespace) -> int:
    from teleop_core import plugins
    from teleop_core.roles.leader import DeviceError, LeaderConfig, run_leader

    try:
        options = plugins.parse_options(args.options)
        if args.seed is not None:
            options["seed"] = args.seed
        config = LeaderConfig(
            bus=bus_config(args), leader_id=args.leader_id, device=args.device, options=options
        )
        device = plugins.make_leader(config.device, config.options)
    except ValueError as exc:
        raise UserError(str(exc)) from None
    try:
        return _run_role(
            args,
            "leader",
            lambda bus, stop: run_leader(config, bus, device, stop),
            process_id=config.leader_id,
            description=describe(config, device),
        )
    except DeviceError as exc:  # e.g. a 2D operator against a 3D task: one line naming the fix
        raise UserError(str(exc)) from None
    finally:
        device.close()


def gateway_config(args: argparse.Namespace) -> GatewayConfig:
    from teleop_core.delay_line import FixedDelay, JitterDelay, TraceDelay
    from teleop_core.roles.gateway import GatewayConfig
    from teleop_core.rotations import matrix_to_quat, parse_rotation
    from teleop_core.scaling import FixedScale, ScheduleScale

    def one_way(value: float | None):
        delay_s = args.delay / 2 if value is None else value
        return JitterDelay(delay_s, args.jitter, args.jitter_dist) if args.jitter else FixedDelay(delay_s)

    try:
        if args.trace is not None:
            trace = TraceDelay.from_csv(args.trace)
            forward = back = TraceDelay(trace.times_s, tuple(d / 2 for d in trace.delays_s))
        else:
            forward, back = one_way(args.forward_delay), one_way(args.return_delay)
        follower_task = None
        if args.policy == "model":
            policy, follower_task = model_policy(args)
        elif args.model is not None:
            raise UserError(
                f"--model {args.model} is used only with --policy model (got --policy {args.policy})"
            )
        elif args.policy == "schedule":
            scales = tuple(float(s) for s in args.schedule.split(",") if s.strip())
            policy = ScheduleScale(scales)
        else:
            policy = FixedScale(args.scale)
        return GatewayConfig(
            bus=bus_config(args),
            gateway_id=args.gateway_id,
            leader_id=args.leader_id,
            follower_id=args.follower_id,
            forward=forward,
            back=back,
            loss=args.loss,
            policy=policy,
            status_hz=args.status_hz,
            seed=args.seed,
            frame_rotation=matrix_to_quat(parse_rotation(args.frame_rotation)),
            follower_task=follower_task,
        )
    except ValueError as exc:
        raise UserError(str(exc)) from None


def _gateway(args: argparse.Namespace) -> int:
    from teleop_core.roles.gateway import FollowerTaskError, run_gateway

    config = gateway_config(args)
    try:
        return _run_role(
            args,
            "gateway",
            lambda bus, stop: run_gateway(config, bus, stop),
            process_id=config.gateway_id,
            description=describe(config),
        )
    except FollowerTaskError as exc:  # the session is closed by now: the gateway has left the bus
        raise UserError(str(exc)) from None


def _follower(args: argparse.Namespace) -> int:
    from teleop_core import plugins
    from teleop_core.roles.follower import FollowerConfig, run_follower

    try:
        config = FollowerConfig(
            bus=bus_config(args),
            follower_id=args.follower_id,
            backend=args.backend,
            options=plugins.parse_options(args.options),
            rate_hz=args.rate_hz,
            state_rate_hz=args.state_rate_hz,
            watchdog_s=args.watchdog_ms / 1e3,
            max_speed=args.max_speed,
            exit_when_done=args.exit_when_done,
        )
        backend = plugins.make_follower(config.backend, config.options)
    except ValueError as exc:
        raise UserError(str(exc)) from None
    try:
        return _run_role(
            args,
            "follower",
            lambda bus, stop: run_follower(config, bus, backend, stop),
            process_id=config.follower_id,
            description=describe(config, backend),
        )
    finally:
        backend.close()


def _router(args: argparse.Namespace) -> int:
    from teleop_core.roles.router import run_router

    return _run_role(args, "router", run_router, process_id="router", description={})


def _plugins(args: argparse.Namespace) -> int:
    from teleop_core import plugins

    for group, title in (
        (plugins.LEADERS, "leader devices (--device)"),
        (plugins.FOLLOWERS, "follower backends (--backend)"),
    ):
        print(title)
        for name in plugins.installed(group):
            config_class = plugins.load(group, name).config_class
            fields = ", ".join(f"{f.name}={f.default!r}" for f in dataclasses.fields(config_class))
            print(f"  {name:14s} {fields}")
    return 0


def _demo(args: argparse.Namespace) -> int:
    from teleop_core import plugins
    from teleop_core.demo import DemoConfig, run_demo

    if args.follower not in plugins.installed(plugins.FOLLOWERS):
        followers = ", ".join(plugins.installed(plugins.FOLLOWERS))
        raise UserError(f"unknown follower {args.follower!r}; installed: {followers}")
    if args.record is not None and not args.record.parent.is_dir():
        raise UserError(f"--record {args.record}: folder {args.record.parent} does not exist")
    if args.trace is not None and not args.trace.is_file():
        raise UserError(f"--trace {args.trace}: no such file (a CSV time_s,delay_s)")
    model_args: list[str] = []
    if args.policy != "model" and args.model is not None:
        raise UserError(f"--model {args.model} is used only with --policy model")
    if args.policy == "model":
        _, task = model_policy(args)  # a bad model is refused here, before any process starts
        if task != args.follower:
            raise UserError(
                f"{args.model}: a model fitted on task {task!r}, but the demo runs --follower {args.follower}; "
                f"run --follower {task} or fit a model on {args.follower!r} trials"
            )
        knobs = {
            "--model-metric": args.model_metric,
            "--model-band-ms": args.model_band_ms,
            "--model-dwell-s": args.model_dwell_s,
            "--model-max-rate": args.model_max_rate,
            "--model-start-scale": args.model_start_scale,
        }
        model_args = [arg for flag, value in knobs.items() if value is not None for arg in (flag, str(value))]
    try:
        config = DemoConfig(
            delay_s=args.delay,
            scale=args.scale,
            seed=args.seed,
            trials=args.trials,
            user=args.user or f"sim{args.seed}",
            timeout_s=args.timeout_s,
            follower=args.follower,
            log_level=args.log_level,
            record=args.record,
            trace=args.trace,
            model=args.model,
            model_args=tuple(model_args),
        )
    except ValueError as exc:
        raise UserError(str(exc)) from None
    return run_demo(config, out=args.out)
