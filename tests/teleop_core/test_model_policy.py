"""``telescale gateway --policy model`` as real processes: it follows a delay step, and refuses bad models.

The model is a real per-user model file (``modeling.fitting.fit_user_model`` on a synthetic
trials table): s* is 0.7 at a 100 ms round trip and 0.1 at 700 ms. The live test runs the real
follower (the 2D task), the simulated operator and the gateway over loopback Zenoh with a delay
trace that steps from 100 to 700 ms, and watches the gateway's status from the test's own session.
"""

from __future__ import annotations

import itertools
import json
import subprocess
import threading
import time
from pathlib import Path

import pytest

from modeling.fitting import fit_user_model
from modeling.model_file import ScaleModel
from modeling.trials import read_trials
from teleop_core import keys
from teleop_core.demo import free_tcp_port, loopback_role_args, telescale_command
from teleop_core.messages import GatewayStatus
from teleop_core.roles.gateway import FollowerTaskCheck, FollowerTaskError
from tests.modeling.modeling_synthetic import synthetic_trials

pytestmark = pytest.mark.timeout(150)

STEP_AT_S = 10.0  # the trace: 100 ms round trip from the gateway's start, 700 ms from here on


def _model(path: Path, *, metric: str = "wp", task: str = "cursor2d") -> ScaleModel:
    model = fit_user_model(synthetic_trials(1), "u0", metric=metric, task=task, prior="noninformative")
    model.save(path)
    return model


@pytest.fixture
def model_file(tmp_path: Path) -> tuple[Path, ScaleModel]:
    path = tmp_path / "u0.model.json"
    return path, _model(path)


@pytest.fixture
def step_trace(tmp_path: Path) -> Path:
    path = tmp_path / "trace.csv"
    path.write_text(f"time_s,delay_s\n0,0.1\n{STEP_AT_S},0.7\n")
    return path


def test_gateway_scale_follows_the_models_optimum_after_a_delay_step(
    roles, open_probe, session_name, model_file, step_trace
) -> None:
    path, model = model_file
    assert model.optimal_scale(0.1).scale == 0.7 and model.optimal_scale(0.7).scale == 0.1
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    probe = open_probe(session=session_name, listen=(endpoint,))
    status = probe.watch(keys.gateway_status(session_name), GatewayStatus)
    bus_args = loopback_role_args(session_name, endpoint)
    gateway = (
        "--trace",
        str(step_trace),
        "--policy",
        "model",
        "--model",
        str(path),
        "--model-dwell-s",
        "0.5",
    )
    roles.start(
        "follower", telescale_command("follower", "--backend", "cursor2d", "-o", "trials=0", *bus_args)
    )
    roles.start("gateway", telescale_command("gateway", *gateway, *bus_args))
    roles.start("leader", telescale_command("leader", "--device", "sim-operator", "--seed", "2", *bus_args))
    roles.wait_log("gateway", "follower/follower runs 'cursor2d', the scale model's task")

    _, before = status.wait(
        lambda s: s.rtt_s is not None and abs(s.rtt_s - 0.1) < 0.03,
        timeout_s=30,
        what="a measured 100 ms RTT",
    )
    assert before.policy == "model" and before.scale == before.scale_target == 0.7
    since = len(status.items)
    _, ramping = status.wait(
        lambda s: s.scale_target == 0.1 and s.scale > 0.1, timeout_s=40, what="a ramp to 0.1", since=since
    )
    assert ramping.rtt_s is not None and ramping.rtt_s > 0.1 + 0.05  # it moved out of the band first
    _, after = status.wait(
        lambda s: s.scale == s.scale_target == 0.1, timeout_s=20, what="the scale at 0.1", since=since
    )
    assert after.rtt_s is not None and model.optimal_scale(after.rtt_s).scale == after.scale
    assert abs(after.rtt_s - 0.7) < 0.1
    # between any two statuses the scale moved at most 0.5/s (the default rate) × the time between them
    seen = [s for _, s in status.items[since:] if s.seq <= after.seq]
    for a, b in itertools.pairwise(seen):
        assert abs(b.scale - a.scale) <= 0.5 * (b.t_s - a.t_s) + 1e-9
    roles.wait_log("gateway", "target scale 0.700 -> 0.100 at RTT")
    roles.assert_alive()


def _run_gateway(*args: str) -> subprocess.CompletedProcess[str]:
    command = telescale_command("gateway", *args, "--no-multicast-scouting", "--listen", "tcp/127.0.0.1:0")
    return subprocess.run(command, capture_output=True, text=True, timeout=60, stdin=subprocess.DEVNULL)


def _one_error_line(result: subprocess.CompletedProcess[str]) -> str:
    assert result.returncode == 2, result.stderr
    lines = [line for line in result.stderr.splitlines() if "error" in line.lower()]
    assert len(lines) == 1 and "Traceback" not in result.stderr, result.stderr
    return lines[0]


def test_a_missing_corrupt_or_absent_model_file_is_one_line_and_exit_2(tmp_path: Path) -> None:
    corrupt = tmp_path / "corrupt.model.json"
    corrupt.write_text('{"format": "telescale-scale-model", "version": 2, "metric": ')
    not_a_model = tmp_path / "other.json"
    not_a_model.write_text(json.dumps({"format": "something-else"}))
    missing = tmp_path / "missing.model.json"
    cases = {
        missing: "no such model file",
        corrupt: "not a readable JSON model file",
        not_a_model: "not a Telescale scale model",
    }
    for path, reason in cases.items():
        line = _one_error_line(_run_gateway("--policy", "model", "--model", str(path)))
        assert line.startswith("telescale gateway: error:") and str(path) in line and reason in line
    line = _one_error_line(_run_gateway("--policy", "model"))
    assert "--policy model needs --model FILE" in line
    line = _one_error_line(_run_gateway("--model", str(missing)))
    assert "only with --policy model" in line


def test_a_model_for_another_metric_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "tp.model.json"
    _model(path, metric="throughput")
    line = _one_error_line(_run_gateway("--policy", "model", "--model", str(path)))
    assert str(path) in line and "'throughput'" in line and "expects 'wp'" in line
    accepted = _run_gateway(
        "--policy", "model", "--model", str(path), "--model-metric", "throughput", "--help"
    )
    assert accepted.returncode == 0 and "--model-max-rate" in accepted.stdout


def test_a_model_for_another_task_makes_the_gateway_refuse_the_follower(
    roles, session_name, tmp_path: Path
) -> None:
    path = tmp_path / "psm.model.json"
    _model(path, task="psm-mujoco")
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    listen = ("--session", session_name, "--listen", endpoint, "--no-multicast-scouting")
    roles.start("follower", telescale_command("follower", "--backend", "cursor2d", "-o", "trials=0", *listen))
    roles.wait_log("follower", "follower follower: backend")
    gateway = roles.start(
        "gateway",
        telescale_command(
            "gateway", "--policy", "model", "--model", str(path), *loopback_role_args(session_name, endpoint)
        ),
    )
    assert gateway.wait(timeout=30) == 2
    errors = [line for line in roles.log("gateway").splitlines() if "error" in line.lower()]
    assert errors == [
        "telescale gateway: error: follower/follower runs backend 'cursor2d' but the scale model was fitted on "
        "task 'psm-mujoco': refusing to follow it; fit a model on 'cursor2d' trials or run the follower with "
        "--backend psm-mujoco"
    ]
    assert roles.processes["follower"].poll() is None  # only the gateway left


def test_a_slow_task_check_does_not_hold_up_the_gateways_status(
    roles, open_probe, session_name, model_file
) -> None:
    path, _ = model_file
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    probe = open_probe(session=session_name, listen=(endpoint,))
    status = probe.watch(keys.gateway_status(session_name), GatewayStatus)
    # a follower that appears but never answers for its configuration: each of the check's queries
    # waits its full 1 s timeout (the held queries are answered only when dropped)
    unanswered: list[object] = []
    probe.bus.session.declare_queryable(keys.config(session_name, "follower", "follower"), unanswered.append)
    probe.bus.declare_alive("follower", "follower")
    gateway = roles.start(
        "gateway",
        telescale_command(
            "gateway", "--policy", "model", "--model", str(path), *loopback_role_args(session_name, endpoint)
        ),
    )
    assert gateway.wait(timeout=30) == 2
    errors = [line for line in roles.log("gateway").splitlines() if "error" in line.lower()]
    assert len(errors) == 1 and "follower/follower did not answer with its configuration" in errors[0]
    assert len(unanswered) == 3
    # the status kept its 10 Hz through the ~3 s of queries (a check on the loop would have sent none)
    sent = [message for _, message in status.items]
    assert len(sent) >= 10 and sent[-1].t_s - sent[0].t_s >= 2.0
    unanswered.clear()


def test_a_task_check_that_cannot_be_done_stops_the_gateway_with_the_reason(open_probe, session_name) -> None:
    """A Zenoh error in the check (here the gateway's session closes under its query) must not end the
    check's worker unseen, the gateway then relaying nothing for good: the check fails, naming the error."""
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    follower = open_probe(session=session_name, listen=(endpoint,))
    held: list[object] = []  # the check's queries, unanswered until dropped
    follower.bus.session.declare_queryable(keys.config(session_name, "follower", "follower"), held.append)
    follower.bus.declare_alive("follower", "follower")
    gateway = open_probe(session=session_name, connect=(endpoint,))
    failed = threading.Event()
    check = FollowerTaskCheck(gateway.bus, "follower", "cursor2d", on_failure=failed.set)
    try:
        deadline_s = time.monotonic() + 30.0
        while not held and time.monotonic() < deadline_s:
            time.sleep(0.05)
        assert held, "the check never queried the follower's configuration"
        gateway.bus.session.close()
        held.clear()
        assert failed.wait(timeout=30.0)
    finally:
        check.close()
    assert not check.verified.is_set()
    with pytest.raises(FollowerTaskError) as raised:
        check.raise_if_failed()
    message = str(raised.value)
    assert message.startswith(
        "could not check that follower/follower runs the scale model's task 'cursor2d' (ZError: "
    ) and message.endswith("); not relaying to a follower of unknown task")


def test_the_demo_refuses_a_model_for_another_follower_before_starting_anything(tmp_path: Path) -> None:
    path = tmp_path / "psm.model.json"
    _model(path, task="psm-mujoco")
    command = telescale_command("demo", "--policy", "model", "--model", str(path))
    result = subprocess.run(command, capture_output=True, text=True, timeout=60, stdin=subprocess.DEVNULL)
    line = _one_error_line(result)
    assert "'psm-mujoco'" in line and "--follower cursor2d" in line and "starting" not in result.stderr


def test_the_demo_runs_the_model_policy_over_a_trace(tmp_path: Path, model_file) -> None:
    path, _ = model_file
    out = tmp_path / "trials.csv"
    step_trace = tmp_path / "late_step.csv"
    step_trace.write_text("time_s,delay_s\n0,0.1\n90,0.7\n")  # the step comes after the trial
    command = telescale_command(
        "demo", "--policy", "model", "--model", str(path), "--trace", str(step_trace), "--trials", "1",
        "--seed", "2", "--out", str(out), "--model-dwell-s", "0.5",
    )  # fmt: skip
    result = subprocess.run(command, capture_output=True, text=True, timeout=140, stdin=subprocess.DEVNULL)
    assert result.returncode == 0, result.stderr[-3000:]
    assert "--policy model --model" in result.stderr and "--model-dwell-s 0.5" in result.stderr
    assert f"--trace {step_trace}" in result.stderr and "policy ModelScale(" in result.stderr
    row = read_trials(out).iloc[0]
    assert row["scale"] == 0.7 and abs(row["rtt_measured_s"] - 0.1) < 0.03  # s* at 100 ms
