"""Rotations as 3×3 matrices and unit quaternions (w, x, y, z), in plain numpy.

The bus carries quaternions (w, x, y, z), as CRTK and the dVRK do; the scaling law works on
matrices. Small and allocation-light, because the gateway converts every sample at up to 1 kHz.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np


def quat_to_matrix(quat: Sequence[float]) -> np.ndarray:
    """The rotation matrix of a quaternion (w, x, y, z); normalised first."""
    w, x, y, z = (float(c) for c in quat)
    norm = math.sqrt(w * w + x * x + y * y + z * z)
    if not (math.isfinite(norm) and norm > 0.0):
        raise ValueError(f"not a rotation quaternion (w, x, y, z): {tuple(quat)}")
    w, x, y, z = w / norm, x / norm, y / norm, z / norm
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def matrix_to_quat(matrix: np.ndarray) -> tuple[float, float, float, float]:
    """The unit quaternion (w, x, y, z) of a rotation matrix, with w ≥ 0 (Shepperd's method)."""
    m = np.asarray(matrix, dtype=float).tolist()  # Python floats out: the message encoder wants them
    trace = m[0][0] + m[1][1] + m[2][2]
    if trace > 0.0:
        s = 2.0 * math.sqrt(1.0 + trace)
        q = (0.25 * s, (m[2][1] - m[1][2]) / s, (m[0][2] - m[2][0]) / s, (m[1][0] - m[0][1]) / s)
    elif m[0][0] > m[1][1] and m[0][0] > m[2][2]:
        s = 2.0 * math.sqrt(1.0 + m[0][0] - m[1][1] - m[2][2])
        q = ((m[2][1] - m[1][2]) / s, 0.25 * s, (m[0][1] + m[1][0]) / s, (m[0][2] + m[2][0]) / s)
    elif m[1][1] > m[2][2]:
        s = 2.0 * math.sqrt(1.0 + m[1][1] - m[0][0] - m[2][2])
        q = ((m[0][2] - m[2][0]) / s, (m[0][1] + m[1][0]) / s, 0.25 * s, (m[1][2] + m[2][1]) / s)
    else:
        s = 2.0 * math.sqrt(1.0 + m[2][2] - m[0][0] - m[1][1])
        q = ((m[1][0] - m[0][1]) / s, (m[0][2] + m[2][0]) / s, (m[1][2] + m[2][1]) / s, 0.25 * s)
    norm = math.sqrt(sum(c * c for c in q))
    sign = -1.0 if q[0] < 0 else 1.0
    return (sign * q[0] / norm, sign * q[1] / norm, sign * q[2] / norm, sign * q[3] / norm)


def rpy_matrix(roll_rad: float, pitch_rad: float, yaw_rad: float) -> np.ndarray:
    """Rz(yaw)·Ry(pitch)·Rx(roll), the URDF convention."""
    cr, sr = math.cos(roll_rad), math.sin(roll_rad)
    cp, sp = math.cos(pitch_rad), math.sin(pitch_rad)
    cy, sy = math.cos(yaw_rad), math.sin(yaw_rad)
    return np.array(
        [
            [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
            [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
            [-sp, cp * sr, cp * cr],
        ]
    )


def parse_rotation(spec: str) -> np.ndarray:
    """A rotation from text: ``w,x,y,z`` (a unit quaternion) or ``rpy:R,P,Y`` (degrees, URDF order)."""
    text = spec.strip()
    kind, sep, rest = text.partition(":")
    values_text = rest if sep else text
    try:
        values = [float(v) for v in values_text.split(",")]
    except ValueError:
        values = []
    if sep and kind.strip().lower() == "rpy" and len(values) == 3 and all(map(math.isfinite, values)):
        return rpy_matrix(*(math.radians(v) for v in values))
    if not sep and len(values) == 4:
        norm = math.sqrt(sum(v * v for v in values))
        if math.isfinite(norm) and abs(norm - 1.0) <= 1e-3:
            return quat_to_matrix(values)
    raise ValueError(
        f"a rotation is 'w,x,y,z' (a unit quaternion) or 'rpy:ROLL,PITCH,YAW' in degrees, got {spec!r}"
    )
