"""The numpy DH reference of the PSM: the fixed values of the reference, the closed form, the RCM."""

from __future__ import annotations

import math

import numpy as np
import pytest

from robots.psm import kinematics

N_RANDOM = 1000


def random_configurations(n: int, seed: int = 0) -> np.ndarray:
    table = kinematics.table()
    return np.random.default_rng(seed).uniform(table.lower, table.upper, size=(n, kinematics.N_JOINTS))


def test_the_table_is_the_reference_one() -> None:
    table = kinematics.table()
    assert [link.joint for link in table.links] == [
        "outer_yaw",
        "outer_pitch",
        "outer_insertion",
        "outer_roll",
        "outer_wrist_pitch",
        "outer_wrist_yaw",
    ]
    assert [link.kind for link in table.links].count("prismatic") == 1 and table.links[2].kind == "prismatic"
    np.testing.assert_array_equal(table.lower, [-1.588, -0.925025, 0.0, -4.53786, -1.39626, -1.39626])
    np.testing.assert_array_equal(table.upper, [1.588, 0.925025, 0.240, 4.53786, 1.39626, 1.39626])
    assert (table.jaw_lower, table.jaw_upper, table.jaw_tip_length_m) == (-0.698132, 1.39626, 0.0102)


def test_zero_configuration_pose() -> None:
    pose = kinematics.forward(np.zeros(6))
    np.testing.assert_allclose(pose[:3, :3], [[0, 1, 0], [1, 0, 0], [0, 0, -1]], atol=1e-15)
    np.testing.assert_allclose(pose[:3, 3], [0.0, 0.0, 0.0065], atol=1e-15)


def test_insertion_moves_the_tip_down_the_shaft() -> None:
    pose = kinematics.forward(np.array([0.0, 0.0, 0.12, 0.0, 0.0, 0.0]))
    np.testing.assert_allclose(pose[:3, 3], [0.0, 0.0, -0.1135], atol=1e-15)


def test_axes_at_zero_follow_the_reference() -> None:
    """At q = 0 the yaw axis is −y, the pitch axis −x and the shaft points along −z."""
    frames = kinematics.joint_frames(np.zeros(6))
    np.testing.assert_allclose(frames[0][:3, 2], [0, -1, 0], atol=1e-15)
    np.testing.assert_allclose(frames[1][:3, 2], [-1, 0, 0], atol=1e-15)
    np.testing.assert_allclose(frames[2][:3, 2], [0, 0, -1], atol=1e-15)


def test_closed_form_inverts_the_outer_joints() -> None:
    table = kinematics.table()
    for q in random_configurations(N_RANDOM, seed=1):
        q[2] = max(q[2], table.wrist_pitch_offset_m + 1e-3)  # the wrist point past the RCM
        wrist_point = kinematics.joint_frames(q)[4][:3, 3]  # on the wrist-pitch axis
        np.testing.assert_allclose(kinematics.outer_joints_for(wrist_point), q[:3], rtol=0, atol=1e-12)


def test_closed_form_refuses_the_rcm() -> None:
    with pytest.raises(ValueError, match="RCM"):
        kinematics.outer_joints_for(np.zeros(3))


def test_rcm_stays_on_the_shaft_axis() -> None:
    """The line through frame 4 along its z (the shaft) passes through the origin for every q."""
    worst_m = 0.0
    for q in random_configurations(N_RANDOM, seed=2):
        frame3, frame4 = kinematics.joint_frames(q)[2:4]
        np.testing.assert_allclose(frame3[:3, 2], frame4[:3, 2], atol=1e-15)  # the roll turns the shaft
        point, axis = frame4[:3, 3], frame4[:3, 2]
        worst_m = max(worst_m, float(np.linalg.norm(point - (point @ axis) * axis)))
    assert worst_m < 1e-12


def test_shaft_end_distance_is_the_insertion_less_the_offset() -> None:
    offset_m = kinematics.table().wrist_pitch_offset_m
    for q in random_configurations(100, seed=3):
        assert kinematics.shaft_end_distance_m(q) == pytest.approx(abs(q[2] - offset_m), abs=1e-14)


def test_jacobian_matches_finite_differences() -> None:
    step = 1e-6
    for q in random_configurations(100, seed=4):
        numeric = np.zeros((6, 6))
        for j in range(6):
            dq = np.zeros(6)
            dq[j] = step
            plus, minus = kinematics.forward(q + dq), kinematics.forward(q - dq)
            numeric[:3, j] = (plus[:3, 3] - minus[:3, 3]) / (2 * step)
            spin = (plus[:3, :3] - minus[:3, :3]) / (2 * step) @ kinematics.forward(q)[:3, :3].T
            numeric[3:, j] = [spin[2, 1], spin[0, 2], spin[1, 0]]  # the angular velocity of Ṙ·Rᵀ
        np.testing.assert_allclose(kinematics.jacobian(q), numeric, rtol=0, atol=1e-8)


def test_link_transform_is_modified_dh() -> None:
    """Rx(α)·Tx(a)·Rz(θ)·Tz(d), composed from elementary transforms."""

    def rx(angle: float) -> np.ndarray:
        c, s = math.cos(angle), math.sin(angle)
        return np.array([[1, 0, 0, 0], [0, c, -s, 0], [0, s, c, 0], [0, 0, 0, 1.0]])

    def rz(angle: float) -> np.ndarray:
        c, s = math.cos(angle), math.sin(angle)
        return np.array([[c, -s, 0, 0], [s, c, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]])

    def shift(x: float, z: float) -> np.ndarray:
        out = np.eye(4)
        out[0, 3], out[2, 3] = x, z
        return out

    for link, q in zip(kinematics.table().links, random_configurations(1, seed=5)[0], strict=True):
        theta = link.theta0 + (q if link.kind == "revolute" else 0.0)
        d = link.d0 + (q if link.kind == "prismatic" else 0.0)
        expected = rx(link.alpha) @ shift(link.a, 0.0) @ rz(theta) @ shift(0.0, d)
        np.testing.assert_allclose(kinematics.link_transform(link, q), expected, atol=1e-15)


def test_the_jaw_tip_is_along_the_tool_z_past_the_tool_point() -> None:
    pose = kinematics.forward(np.array([0.2, -0.1, 0.15, 0.5, 0.3, -0.2]))
    tip_m = kinematics.jaw_tip(pose)
    length_m = kinematics.table().jaw_tip_length_m
    assert np.linalg.norm(tip_m - pose[:3, 3]) == pytest.approx(length_m, abs=1e-15)
    np.testing.assert_allclose((tip_m - pose[:3, 3]) / length_m, pose[:3, 2], atol=1e-12)


@pytest.mark.parametrize("angle_rad", [0.0, 1e-7, 0.3, 2.0, math.pi - 1e-3])
def test_rotation_angle_is_the_angle_turned_even_near_zero(angle_rad: float) -> None:
    base = kinematics.forward(np.array([0.2, -0.1, 0.15, 0.5, 0.3, -0.2]))[:3, :3]
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    turn = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    assert kinematics.rotation_angle_rad(base, base @ turn) == pytest.approx(angle_rad, abs=1e-12)
    assert kinematics.rotation_angle_rad(base @ turn, base) == pytest.approx(angle_rad, abs=1e-12)


def test_random_reachable_configurations_keep_the_limits_and_the_rcm_distance() -> None:
    table = kinematics.table()
    q = kinematics.random_reachable_configurations(200, seed=3)
    assert q.shape == (200, kinematics.N_JOINTS)
    assert np.all(q >= table.lower) and np.all(q <= table.upper)
    assert min(kinematics.shaft_end_distance_m(row) for row in q) >= table.rcm_min_distance_m
    np.testing.assert_array_equal(q, kinematics.random_reachable_configurations(200, seed=3))
    assert not np.array_equal(q, kinematics.random_reachable_configurations(200, seed=4))
