"""The ``psm-mujoco`` follower as a real process in the loop: a scripted 3D leader, a gateway, the follower.

The leader plays a closed 3D trajectory (metres) in a loop, at scale 1: the follower, re-based on
its first command at the home pose (the task box's centre), moves by the leader's displacement.
The trajectory sweeps 12 cm in x, wider than the 10 cm task box, so the follower must hit a face
of the box and say it was clamped; in y it sweeps 2 cm, which fits wherever the sweep started.
The test's own Zenoh session watches the follower's state and its endoscope images.
"""

from __future__ import annotations

import io
import itertools
import math
import re
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from robots.psm import kinematics
from robots.psm.scene import TaskScene
from teleop_core import keys
from teleop_core.demo import free_tcp_port, loopback_role_args, telescale_command
from teleop_core.messages import CameraImage, FollowerState

pytestmark = pytest.mark.timeout(180)

PERIOD_S = 6.0
SWEEP_X_M = 0.12
SWEEP_Y_M = 0.02
SCENE = TaskScene()


def write_trajectory(path: Path) -> Path:
    """x out and back over 0 … 12 cm, y over ±1 cm twice as fast, z still: closed after PERIOD_S."""
    t = np.linspace(0.0, PERIOD_S, 601)
    x = SWEEP_X_M * 0.5 * (1 - np.cos(2 * math.pi * t / PERIOD_S))
    y = SWEEP_Y_M * 0.5 * np.sin(4 * math.pi * t / PERIOD_S)
    x[-1], y[-1] = x[0], y[0]
    rows = "\n".join(
        f"{a!r},{b!r},{c!r},0.0" for a, b, c in zip(t.tolist(), x.tolist(), y.tolist(), strict=True)
    )
    path.write_text("t_s,x,y,z\n" + rows + "\n")
    return path


def test_the_arm_follows_a_leader_reports_joints_contact_flags_and_streams_the_endoscope(
    roles, open_probe, session_name, tmp_path: Path
) -> None:
    session = session_name
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    probe = open_probe(session=session, listen=(endpoint,))
    states = probe.watch(keys.follower_state(session, "follower"), FollowerState)
    images = probe.watch(keys.follower_camera(session, "follower"), CameraImage)
    bus = loopback_role_args(session, endpoint)
    trajectory = write_trajectory(tmp_path / "sweep.csv")
    roles.start(
        "follower",
        telescale_command(
            "follower", "--backend", "psm-mujoco", "-o", "trials=0", "-o", "camera_hz=10", *bus
        ),
    )
    roles.start("gateway", telescale_command("gateway", "--scale", "1.0", "--seed", "0", *bus))
    roles.start(
        "leader",
        telescale_command(
            "leader", "--device", "scripted", "-o", f"path={trajectory}", "-o", "loop=true", *bus
        ),
    )
    roles.wait_log("follower", "follower follower: camera at 10 Hz")

    _, first = states.wait(
        lambda s: not s.holding and s.commands_applied > 0, timeout_s=60, what="the follower to follow"
    )
    start = len(states.items)
    # 1.5 laps of the trajectory, counted on the follower's clock
    states.wait(lambda s: s.t_s >= first.t_s + 1.5 * PERIOD_S, since=start, timeout_s=60, what="1.5 laps")
    followed = [s for _, s in states.items[start:] if not s.holding]
    roles.assert_alive()

    positions = np.array([s.position for s in followed])
    lower, upper = SCENE.box_lower_m, SCENE.box_upper_m
    assert np.all(positions >= lower - 1e-4) and np.all(positions <= upper + 1e-4), "left the task box"
    # x: the 12 cm sweep cannot fit in the 10 cm box: it reaches one of the faces, clamped
    reached_face = min(upper[0] - positions[:, 0].max(), positions[:, 0].min() - lower[0])
    assert reached_face < 2e-4
    assert any("clamped" in s.flags for s in followed)
    assert any("clamped" not in s.flags for s in followed)
    # y: the 2 cm sweep, followed in full; z: still, against that sweep (10–70 µm on a quiet
    # machine, 0.5 mm once with a full test run and a benchmark sharing the two cores)
    assert np.ptp(positions[:, 1]) == pytest.approx(SWEEP_Y_M, abs=1e-3)
    assert np.ptp(positions[:, 2]) < 0.1 * SWEEP_Y_M
    for state in followed[:: max(len(followed) // 20, 1)]:
        # the measured joints, consistent with the measured tip pose, and the contact force on the board
        assert len(state.joint_positions) == kinematics.N_JOINTS
        pose = kinematics.forward(np.array(state.joint_positions))
        np.testing.assert_allclose(kinematics.jaw_tip(pose), state.position, atol=1e-6)
        assert state.orientation is not None and state.contact_force_n is not None
        assert set(state.flags) <= {"clamped", "joint_speed_limited"}, state.flags
        assert state.task is not None and state.task.target_radius > 0

    # the endoscope: JPEG frames of the configured size, stamped in order
    images.wait(lambda m: True, since=5, timeout_s=30, what="at least 6 camera frames")
    frames = [m for _, m in images.items]
    assert [m.seq for m in frames] == sorted(m.seq for m in frames)
    assert all(later.t_s > earlier.t_s for earlier, later in itertools.pairwise(frames))
    for message in frames[-3:]:
        assert (message.camera, message.format, message.width, message.height) == (
            "endoscope",
            "jpeg",
            320,
            240,
        )
        image = Image.open(io.BytesIO(message.data))
        assert image.format == "JPEG" and image.size == (320, 240)
        assert np.asarray(image, dtype=float).std() > 5.0  # a scene, not a blank frame

    # a clean stop, with the real-time loop's statistics in the log
    follower = roles.processes["follower"]
    follower.terminate()
    assert follower.wait(timeout=20) == 0
    stats = re.search(
        r"follower follower: (\d+) cycles in [\d.]+ s .*; cycle late p50", roles.log("follower")
    )
    assert stats is not None and int(stats.group(1)) > 0, "no cycle statistics at exit"
    assert "Traceback" not in roles.log("follower")
