"""Across machines: leader, gateway and follower each in its own network namespace, over veth links.

The gateway's namespace sits in the middle with one veth link to each of the others; the leader and
the follower know only the gateway's address on their own link, and multicast scouting is off, so
everything they exchange crosses the veth links the way it would cross a network. The addresses
(172.31.213.0/29) exist only inside these private namespaces: no packet leaves the machine.
"""

from __future__ import annotations

import json
import os
import secrets
import shutil
import subprocess
import sys
import textwrap
import time
from collections.abc import Iterator
from dataclasses import dataclass

import pytest

from teleop_core.demo import telescale_command

pytestmark = pytest.mark.timeout(120)

PORT = 7447  # free by construction: each namespace is new
GATEWAY_TO_LEADER = ("172.31.213.1", "172.31.213.2")  # (gateway end, leader end), a /30
GATEWAY_TO_FOLLOWER = ("172.31.213.5", "172.31.213.6")


def ip(*args: str) -> None:
    result = subprocess.run(["ip", *args], capture_output=True, text=True, timeout=10)
    if result.returncode != 0:
        raise RuntimeError(f"ip {' '.join(args)}: {result.stderr.strip()}")


@dataclass(frozen=True)
class Namespaces:
    leader: str
    gateway: str
    follower: str

    def exec(self, name: str) -> tuple[str, ...]:
        return ("ip", "netns", "exec", name)


@pytest.fixture
def namespaces() -> Iterator[Namespaces]:
    if shutil.which("ip") is None:
        pytest.skip("needs the iproute2 'ip' command")
    if os.geteuid() != 0:
        pytest.skip("needs root to create network namespaces (ip netns add)")
    tag = f"ts{os.getpid()}{secrets.token_hex(2)}"  # unique per run, so parallel runs never collide
    ns = Namespaces(leader=f"{tag}-leader", gateway=f"{tag}-gateway", follower=f"{tag}-follower")
    created: list[str] = []
    try:
        for name in (ns.leader, ns.gateway, ns.follower):
            try:
                ip("netns", "add", name)
            except RuntimeError as exc:
                if not created:
                    pytest.skip(f"cannot create network namespaces here: {exc}")
                raise
            created.append(name)
            ip("-n", name, "link", "set", "lo", "up")
        # veth pairs created directly inside the namespaces: no interface ever appears in the root one
        for link, peer_ns, (gateway_addr, peer_addr) in (
            ("to-leader", ns.leader, GATEWAY_TO_LEADER),
            ("to-follower", ns.follower, GATEWAY_TO_FOLLOWER),
        ):
            ip(
                "-n",
                ns.gateway,
                "link",
                "add",
                link,
                "type",
                "veth",
                "peer",
                "name",
                "to-gateway",
                "netns",
                peer_ns,
            )
            ip("-n", ns.gateway, "addr", "add", f"{gateway_addr}/30", "dev", link)
            ip("-n", ns.gateway, "link", "set", link, "up")
            ip("-n", peer_ns, "addr", "add", f"{peer_addr}/30", "dev", "to-gateway")
            ip("-n", peer_ns, "link", "set", "to-gateway", "up")
        yield ns
    finally:
        for name in created:  # deleting a namespace deletes the veth ends inside it
            subprocess.run(["ip", "netns", "del", name], capture_output=True, timeout=10)


# prints every task event it sees; runs in the gateway's namespace, the test reads its output
PROBE = textwrap.dedent(
    """
    import sys, threading
    from teleop_core import keys
    from teleop_core.bus import BusConfig, open_bus
    session, endpoint = sys.argv[1:3]
    config = BusConfig(session=session, connect=(endpoint,), listen=("tcp/127.0.0.1:0",), multicast_scouting=False)
    with open_bus(config) as bus:
        bus.subscribe(keys.task_events(session), lambda key, payload: print("EVENT", payload.decode(), flush=True))
        print("PROBE UP", flush=True)
        threading.Event().wait(300)  # until the test stops it
    """
)


def test_leader_gateway_follower_in_three_namespaces_complete_a_trial(namespaces, roles, session_name):
    ns, session = namespaces, session_name
    common = ["--session", session, "--no-multicast-scouting"]
    gateway_listen = [f"tcp/{GATEWAY_TO_LEADER[0]}:{PORT}", f"tcp/{GATEWAY_TO_FOLLOWER[0]}:{PORT}"]

    probe = [sys.executable, "-u", "-c", PROBE, session, gateway_listen[0]]
    roles.start("gateway", telescale_command(
        "gateway", "--delay", "0", "--scale", "1.0", "--seed", "0", *common,
        "--listen", gateway_listen[0], "--listen", gateway_listen[1],
    ), prefix=ns.exec(ns.gateway))  # fmt: skip
    roles.start("probe", probe, prefix=ns.exec(ns.gateway))
    roles.wait_log("probe", "PROBE UP")  # subscribed before the follower's first event
    roles.start("follower", telescale_command(
        "follower", "--backend", "cursor2d", "-o", "trials=1", "-o", "seed=1", *common,
        "--connect", gateway_listen[1], "--listen", f"tcp/{GATEWAY_TO_FOLLOWER[1]}:{PORT}",
    ), prefix=ns.exec(ns.follower))  # fmt: skip
    roles.start("leader", telescale_command(
        "leader", "--device", "sim-operator", "-o", "seed=1", *common,
        "--connect", gateway_listen[0], "--listen", f"tcp/{GATEWAY_TO_LEADER[1]}:{PORT}",
    ), prefix=ns.exec(ns.leader))  # fmt: skip

    deadline = time.monotonic() + 90
    events: list[dict] = []
    while not any(e["kind"] == "trial_end" for e in events):
        roles.assert_alive()
        assert time.monotonic() < deadline, f"no trial_end within 90 s; events so far: {events}"
        time.sleep(0.2)
        lines = roles.log("probe").splitlines()
        events = [json.loads(line.removeprefix("EVENT ")) for line in lines if line.startswith("EVENT ")]

    kinds = [e["kind"] for e in events]
    assert kinds.count("click") == 10, kinds
    metrics = next(e for e in events if e["kind"] == "trial_end")["metrics"]
    assert metrics["throughput"] > 0 and metrics["movement_time_s"] > 0, metrics
    assert metrics["scale"] == 1.0, metrics
    # each role really ran in its own namespace (ip netns exec replaces itself with the command)
    for role, name in (("leader", ns.leader), ("gateway", ns.gateway), ("follower", ns.follower)):
        pid = str(roles.processes[role].pid)
        found = subprocess.run(["ip", "netns", "identify", pid], capture_output=True, text=True, timeout=10)
        assert found.stdout.strip() == name, f"{role} (pid {pid}) runs in {found.stdout.strip()!r}"
