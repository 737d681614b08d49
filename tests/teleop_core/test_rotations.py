"""Quaternion and matrix conversions, and rotations given as text."""

from __future__ import annotations

import math

import numpy as np
import pytest

from teleop_core.rotations import matrix_to_quat, parse_rotation, quat_to_matrix, rpy_matrix


def test_quaternion_matrix_round_trip_over_random_rotations() -> None:
    rng = np.random.default_rng(3)
    for quat in rng.normal(size=(2000, 4)):
        quat = quat / np.linalg.norm(quat) * np.sign(quat[0])
        matrix = quat_to_matrix(quat)
        np.testing.assert_allclose(matrix @ matrix.T, np.eye(3), atol=1e-12)
        assert np.linalg.det(matrix) == pytest.approx(1.0)
        np.testing.assert_allclose(matrix_to_quat(matrix), quat, atol=1e-12)


def test_quaternion_convention_is_w_first_and_right_handed() -> None:
    half = math.pi / 4  # a quarter turn about z takes x to y
    np.testing.assert_allclose(
        quat_to_matrix((math.cos(half), 0, 0, math.sin(half))) @ (1, 0, 0), (0, 1, 0), atol=1e-15
    )


def test_rpy_is_the_urdf_order() -> None:
    roll, pitch, yaw = 0.1, -0.4, 1.2
    rx = np.array([[1, 0, 0], [0, math.cos(roll), -math.sin(roll)], [0, math.sin(roll), math.cos(roll)]])
    ry = np.array([[math.cos(pitch), 0, math.sin(pitch)], [0, 1, 0], [-math.sin(pitch), 0, math.cos(pitch)]])
    rz = np.array([[math.cos(yaw), -math.sin(yaw), 0], [math.sin(yaw), math.cos(yaw), 0], [0, 0, 1]])
    np.testing.assert_allclose(rpy_matrix(roll, pitch, yaw), rz @ ry @ rx, atol=1e-15)


def test_parse_rotation_takes_quaternions_and_degrees() -> None:
    np.testing.assert_allclose(parse_rotation("1,0,0,0"), np.eye(3))
    np.testing.assert_allclose(parse_rotation("rpy:0,0,90"), [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-15)
    np.testing.assert_allclose(parse_rotation(" RPY: 180, 0, 0 "), np.diag([1.0, -1.0, -1.0]), atol=1e-15)


@pytest.mark.parametrize("spec", ["", "1,0,0", "2,0,0,0", "rpy:1,2", "xyz:0,0,0", "nan,0,0,0", "a,b,c,d"])
def test_parse_rotation_rejects_anything_else(spec: str) -> None:
    with pytest.raises(ValueError, match="unit quaternion"):
        parse_rotation(spec)


@pytest.mark.parametrize("quat", [(0, 0, 0, 0), (math.nan, 0, 0, 1)])
def test_quat_to_matrix_rejects_degenerate_quaternions(quat: tuple[float, ...]) -> None:
    with pytest.raises(ValueError, match="quaternion"):
        quat_to_matrix(quat)


def test_matrix_to_quat_gives_python_floats_that_a_message_can_carry() -> None:
    from teleop_core.messages import FollowerCommand, decode, encode

    quat = matrix_to_quat(parse_rotation("rpy:10,20,30"))
    assert all(type(c) is float for c in quat)
    command = FollowerCommand(
        sender="gw",
        seq=1,
        t_s=0.0,
        position=(0.0, 0.0, 0.0),
        orientation=quat,
        engaged=True,
        scale=1.0,
        leader="lead",
        leader_seq=1,
        leader_t_s=0.0,
        gateway_t_s=0.0,
    )
    assert decode(encode(command), FollowerCommand).orientation == quat
