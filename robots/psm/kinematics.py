"""The PSM's kinematics from its DH table (``psm_dh.json``), in plain numpy.

The table is the one source of the arm's geometry: the MuJoCo and Pinocchio models are generated
from it (``robots.psm.model``), and this module is the reference they are tested against. Frames:
the base is the remote centre of motion (RCM); the tool point is on the wrist-yaw (jaw pivot) axis.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from functools import cache
from importlib.resources import files
from typing import Literal

import numpy as np

N_JOINTS = 6


@dataclass(frozen=True)
class Link:
    """One modified-DH link; ``theta0``/``d0`` are the fixed offsets the joint value adds to."""

    joint: str
    kind: Literal["revolute", "prismatic"]
    alpha: float
    a: float
    theta0: float
    d0: float
    lower: float
    upper: float


@dataclass(frozen=True)
class PsmTable:
    links: tuple[Link, ...]
    tooltip_rotation: np.ndarray  # 3×3, after frame 6
    jaw_lower: float
    jaw_upper: float
    jaw_tip_length_m: float
    wrist_pitch_offset_m: float  # the wrist-pitch axis is this far short of q3 along the shaft
    rcm_min_distance_m: float  # frame 4 (the shaft's end) stays at least this far from the RCM

    @property
    def lower(self) -> np.ndarray:
        return np.array([link.lower for link in self.links])

    @property
    def upper(self) -> np.ndarray:
        return np.array([link.upper for link in self.links])


@cache
def table() -> PsmTable:
    data = json.loads(files("robots.psm").joinpath("psm_dh.json").read_text())
    links = tuple(
        Link(
            joint=row["joint"],
            kind=row["type"],
            alpha=row["alpha_pi"] * math.pi,
            a=row["a"],
            theta0=row["theta_pi"] * math.pi,
            d0=row["d"],
            lower=row["lower"],
            upper=row["upper"],
        )
        for row in data["links"]
    )
    return PsmTable(
        links=links,
        tooltip_rotation=np.array(data["tooltip_rotation"], dtype=float),
        jaw_lower=data["jaw"]["lower"],
        jaw_upper=data["jaw"]["upper"],
        jaw_tip_length_m=data["jaw"]["tip_length"],
        wrist_pitch_offset_m=data["wrist_pitch_offset"],
        rcm_min_distance_m=data["rcm_min_distance"],
    )


def link_transform(link: Link, q: float) -> np.ndarray:
    """Rx(α)·Tx(a)·Rz(θ)·Tz(d) with the joint value added to θ or d."""
    theta = link.theta0 + (q if link.kind == "revolute" else 0.0)
    d = link.d0 + (q if link.kind == "prismatic" else 0.0)
    ca, sa, ct, st = math.cos(link.alpha), math.sin(link.alpha), math.cos(theta), math.sin(theta)
    return np.array(
        [
            [ct, -st, 0.0, link.a],
            [st * ca, ct * ca, -sa, -sa * d],
            [st * sa, ct * sa, ca, ca * d],
            [0.0, 0.0, 0.0, 1.0],
        ]
    )


def joint_frames(q: np.ndarray) -> list[np.ndarray]:
    """The base-frame pose of frames 1…6 (frame i's z is joint i's axis)."""
    pose = np.eye(4)
    frames = []
    for link, value in zip(table().links, np.asarray(q, dtype=float), strict=True):
        pose = pose @ link_transform(link, float(value))
        frames.append(pose)
    return frames


def forward(q: np.ndarray) -> np.ndarray:
    """The tool pose (4×4) in the RCM frame for joint values ``q`` (6,)."""
    tool = joint_frames(q)[-1].copy()
    tool[:3, :3] = tool[:3, :3] @ table().tooltip_rotation
    return tool


def jacobian(q: np.ndarray) -> np.ndarray:
    """The geometric Jacobian (6×6) of the tool point, rows [linear; angular] in the RCM frame."""
    frames = joint_frames(q)
    tip = frames[-1][:3, 3]
    out = np.zeros((6, N_JOINTS))
    for i, (link, frame) in enumerate(zip(table().links, frames, strict=True)):
        axis = frame[:3, 2]
        if link.kind == "revolute":
            out[:3, i] = np.cross(axis, tip - frame[:3, 3])
            out[3:, i] = axis
        else:
            out[:3, i] = axis
    return out


def outer_joints_for(wrist_point_m: np.ndarray) -> np.ndarray:
    """Closed-form yaw, pitch and insertion that put the wrist-pitch axis at ``wrist_point_m``."""
    p = np.asarray(wrist_point_m, dtype=float)
    radius = float(np.linalg.norm(p))
    if radius == 0.0:
        raise ValueError("the wrist point cannot be at the RCM")
    return np.array(
        [math.atan2(p[0], -p[2]), -math.asin(p[1] / radius), radius + table().wrist_pitch_offset_m]
    )


def shaft_end_distance_m(q: np.ndarray) -> float:
    """How far frame 4 (the end of the shaft, where the wrist starts) is from the RCM."""
    return float(np.linalg.norm(joint_frames(q)[3][:3, 3]))


def jaw_tip(pose: np.ndarray) -> np.ndarray:
    """The tip of the closed jaws (3,) of a tool pose (4×4): the point the follower commands and reports."""
    pose = np.asarray(pose, dtype=float)
    return pose[:3, 3] + pose[:3, 2] * table().jaw_tip_length_m


def rotation_angle_rad(a: np.ndarray, b: np.ndarray) -> float:
    """The angle between two rotations (3×3), accurate near zero (atan2 of the sine and the cosine)."""
    relative = np.asarray(a, dtype=float).T @ np.asarray(b, dtype=float)
    sine = 0.5 * np.linalg.norm(relative - relative.T) / math.sqrt(2.0)
    return math.atan2(sine, (np.trace(relative) - 1.0) / 2.0)


def random_reachable_configurations(n: int, seed: int) -> np.ndarray:
    """``n`` random joint values (n, 6) within the limits with the shaft end at least 45 mm from the RCM.

    Their forward kinematics are poses the IK must reach: the tests' and the benchmark's targets.
    """
    rng = np.random.default_rng(seed)
    limits = table()
    out: list[np.ndarray] = []
    while len(out) < n:
        q = rng.uniform(limits.lower, limits.upper)
        if shaft_end_distance_m(q) >= limits.rcm_min_distance_m:
            out.append(q)
    return np.array(out).reshape(n, N_JOINTS)
