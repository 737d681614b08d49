"""The simulated operator as a real leader process against a follower whose task has other dims.

Nothing on the bus announces the follower's task dimensions, so ``telescale leader --device
sim-operator`` must find a mismatch in the feedback and stop with one line naming the fix (exit 2)
instead of working in the wrong units and giving up on every target without a word.
"""

from __future__ import annotations

import pytest

from teleop_core.demo import free_tcp_port, loopback_role_args, telescale_command

pytestmark = pytest.mark.timeout(120)

EXIT_WITHIN_S = 60.0  # generous: start-up of three processes, discovery, the first feedback


@pytest.mark.parametrize(
    ("follower", "leader_options", "fix"),
    [
        (["--backend", "psm-mujoco", "-o", "camera_hz=0"], [], "the follower's task is 3D"),
        (["--backend", "cursor2d"], ["-o", "dims=3"], "the follower's task is 2D"),
    ],
    ids=["2d-operator-psm", "3d-operator-cursor2d"],
)
def test_a_dims_mismatch_stops_the_leader_with_one_line(
    roles, session_name: str, follower: list[str], leader_options: list[str], fix: str
) -> None:
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    gateway_args = ["--session", session_name, "--no-multicast-scouting", "--listen", endpoint]
    peer_args = loopback_role_args(session_name, endpoint)
    roles.start("gateway", telescale_command("gateway", "--delay", "0", "--scale", "1", *gateway_args))
    roles.start("follower", telescale_command("follower", *follower, *peer_args))
    leader = roles.start(
        "leader", telescale_command("leader", "--device", "sim-operator", *leader_options, *peer_args)
    )
    assert leader.wait(timeout=EXIT_WITHIN_S) == 2, roles.log("leader")
    text = roles.log("leader")
    errors = [line for line in text.splitlines() if "error" in line.lower()]
    dims = "3" if "3D" in fix else "2"
    assert len(errors) == 1, errors
    assert errors[0].startswith(
        f"telescale leader: error: leader leader: sim-operator SimOperatorDevice: {fix}"
    )
    assert f"run the leader with -o dims={dims}" in errors[0]
    assert "Traceback" not in text
    # the others were not the ones to fail
    assert not {name: code for name, code in roles.dead().items() if name != "leader"}
