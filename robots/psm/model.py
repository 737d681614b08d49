"""The PSM's MuJoCo (MJCF) and Pinocchio (URDF) models, both generated from the DH table.

Every link placement comes from ``kinematics.link_transform(link, 0)``, so the two models and the
numpy reference cannot disagree about the geometry. Body ``i`` of the MJCF and the origin of URDF
joint ``i`` are the fixed part Rx(α)·Tx(a)·Rz(θ₀)·Tz(d₀) of link ``i``; joint ``i`` acts about the
local z axis (a hinge, or a slide for the insertion).

Names the ``psm-mujoco`` backend relies on:

- joints and position actuators ``outer_yaw`` … ``outer_wrist_yaw`` (the table's names);
- the jaw: two finger bodies ``jaw_left``/``jaw_right`` on hinges of the same names, each opening
  by half the jaw angle about the wrist-yaw axis, kept symmetric by an equality constraint; the
  fixed tendon ``jaw`` (their sum) is the jaw angle, driven by the position actuator ``jaw``, so
  ``data.actuator("jaw").length`` reads the jaw angle as every other actuator's length reads its
  joint;
- sites ``tool`` (the tool point and orientation, tooltip rotation applied) and ``jaw_tip``
  (10.2 mm further along the tool's z, on the jaw's centre line, independent of the opening);
- with a scene: the geom ``board``, mocap bodies ``target0`` … (visual only, parked out of sight)
  and the camera ``endoscope``.

The URDF has the six arm joints and fixed frames ``tool`` and ``jaw_tip``; the jaw is left out
(it is not part of the chain; Pinocchio's mimic joints fail on continuous mimics).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np

from robots.psm import kinematics
from robots.psm.scene import TaskScene

SHAFT_RADIUS_M = 0.0042  # the 8.4 mm instrument shaft
FINGER_RADIUS_M = 0.0012
_STEP_OMEGA_RAD_S = 150.0  # critically damped: a step settles to 2 % in 5.8/ω ≈ 39 ms
_TARGET_PARK_M = (0.0, 0.0, 1.0)  # 1 m above the RCM, behind the endoscope
# Arm geoms collide with the board only: contype 2 against conaffinity 2, never with each other.
_ARM_CONTYPE, _BOARD_CONAFFINITY = 2, 2
# The board is soft, like a training pad: solref (−stiffness, −damping), critically damped, which
# MuJoCo scales by the effective mass at the contact (the insertion's armature, for a tool pressing
# along its shaft): a 3 mm press settles at ~2.8 N, steady at 1 ms (test_model.py checks it).
_BOARD_SOLREF = (-30.0, -11.0)
_BOARD_SOLIMP = (0.9, 0.95, 0.001)


@dataclass(frozen=True)
class _Drive:
    """A joint's reflected motor inertia and the inertia its position gains are tuned for.

    The armature (the dVRK's geared motors) dominates the links' own inertia, so the tuned inertia,
    armature plus the links' contribution (from ``mj_fullM`` over the insertion range), varies little
    with the configuration and the gains stay near critical damping everywhere.
    """

    armature: float  # kg·m² (revolute) or kg (the insertion)
    inertia: float


_ARM_DRIVES = (
    _Drive(armature=0.1, inertia=0.14),  # outer_yaw: 0.12 … 0.15 over the insertion range
    _Drive(armature=0.1, inertia=0.14),  # outer_pitch
    _Drive(armature=1.0, inertia=1.41),  # outer_insertion
    _Drive(armature=1e-3, inertia=1.0e-3),  # outer_roll
    _Drive(armature=1e-4, inertia=1.0e-4),  # outer_wrist_pitch
    _Drive(armature=1e-4, inertia=1.0e-4),  # outer_wrist_yaw
)
_FINGER_DRIVE = _Drive(armature=2e-5, inertia=2.0e-5)  # each jaw finger's hinge
# The jaw actuator drives the tendon that sums the two finger angles: it sees half a finger's inertia.
_JAW_INERTIA = _FINGER_DRIVE.inertia / 2.0
# The URDF's effort (N·m or N) and velocity (rad/s or m/s) limits. The velocities are the joint
# speed limits the backend moves its joint setpoints within (``PsmMujoco._move_setpoints``); the
# efforts are not enforced (MuJoCo's actuators are unsaturated, so a step settles as designed).
_URDF_LIMITS = ((50.0, 2.0), (50.0, 2.0), (100.0, 0.4), (1.0, 6.0), (1.0, 6.0), (1.0, 6.0))

# The remote-centre mechanism that holds the RCM is not modelled: the yaw and pitch links carry a
# point inertia at the RCM instead of geoms (the other links' masses are on their geoms).
_RCM_LINK_INERTIAL = '<inertial pos="0 0 0" mass="0.5" diaginertia="0.001 0.001 0.001"/>'


def _num(value: float) -> str:
    # round-trip precision: the models must agree with the numpy reference to 1e-9 and better
    return "0" if abs(value) < 1e-15 else repr(float(value))


def _nums(values: Iterable[float]) -> str:
    return " ".join(_num(v) for v in values)


def _xyaxes(rotation: np.ndarray) -> str:
    """MJCF orientation of a frame given by its rotation matrix: its x and y axes, exactly."""
    return _nums([*rotation[:, 0], *rotation[:, 1]])


def _rpy(rotation: np.ndarray) -> tuple[float, float, float]:
    """URDF roll, pitch, yaw of R = Rz(yaw)·Ry(pitch)·Rx(roll), also at pitch = ±π/2."""
    pitch = math.atan2(-rotation[2, 0], math.hypot(rotation[0, 0], rotation[1, 0]))
    if math.cos(pitch) < 1e-12:
        # gimbal lock: only roll ∓ yaw is defined; take yaw = 0
        return math.atan2(-rotation[1, 2], rotation[1, 1]), pitch, 0.0
    return (
        math.atan2(rotation[2, 1], rotation[2, 2]),
        pitch,
        math.atan2(rotation[1, 0], rotation[0, 0]),
    )


def _look_at_xyaxes(position_m: Sequence[float], target_m: Sequence[float]) -> np.ndarray:
    """A camera's x (right) and y (up) axes when it looks from ``position_m`` at ``target_m``.

    MuJoCo cameras look along their −z; "up" is the RCM frame's +z (the shaft points down).
    """
    forward = np.subtract(target_m, position_m)
    right = np.cross(forward, (0.0, 0.0, 1.0))
    if np.linalg.norm(right) < 1e-9 * np.linalg.norm(forward):
        raise ValueError(
            f"TaskScene camera must not look straight up or down: position {tuple(position_m)}, "
            f"target {tuple(target_m)}"
        )
    right /= np.linalg.norm(right)
    up = np.cross(right, forward)
    return np.concatenate([right, up / np.linalg.norm(up)])


def _arm_geoms(index: int) -> list[str]:
    """The primitive geoms of body ``index`` (0-based), in that body's frame."""
    wrist_a_m = kinematics.table().links[5].a
    shaft_length_m = kinematics.table().links[3].d0
    return [
        # the yaw and pitch links sit at the RCM, where there is nothing solid
        [],
        [],
        # the instrument's housing on the insertion carriage, at the shaft's proximal end
        ['<geom type="box" size="0.015 0.015 0.03" pos="0 0 -0.03" mass="0.3" rgba="0.3 0.3 0.35 1"/>'],
        # the shaft, which rolls with joint 4: from the housing to the wrist
        [
            f'<geom type="cylinder" size="{_num(SHAFT_RADIUS_M)}" '
            f'fromto="0 0 {_num(-shaft_length_m)} 0 0 0" mass="0.1" rgba="0.75 0.75 0.78 1"/>'
        ],
        # the wrist-pitch clevis and the link to the wrist-yaw (jaw pivot) axis
        [
            '<geom type="cylinder" size="0.003 0.0035" mass="0.003" rgba="0.6 0.6 0.65 1"/>',
            f'<geom type="capsule" size="0.0022" fromto="0 0 0 {_num(wrist_a_m)} 0 0" mass="0.002" '
            'rgba="0.6 0.6 0.65 1"/>',
        ],
        ['<geom type="cylinder" size="0.0022 0.003" mass="0.002" rgba="0.6 0.6 0.65 1"/>'],
    ][index]


def _finger(name: str, side: float) -> str:
    """A jaw finger: a capsule from the pivot whose tip surface is at the jaw tip."""
    table = kinematics.table()
    jaw_direction = table.tooltip_rotation[:, 2]  # the tool's z, in the wrist-yaw frame
    tip = jaw_direction * (table.jaw_tip_length_m - FINGER_RADIUS_M)
    lower, upper = table.jaw_lower / 2.0, table.jaw_upper / 2.0
    return (
        f'<body name="{name}" gravcomp="1">'
        f'<joint name="{name}" type="hinge" axis="0 0 {_num(side)}" range="{_nums((lower, upper))}" '
        f'limited="true" armature="{_num(_FINGER_DRIVE.armature)}"/>'
        f'<geom type="capsule" size="{_num(FINGER_RADIUS_M)}" fromto="0 0 0 {_nums(tip)}" mass="0.001" '
        'rgba="0.55 0.55 0.6 1"/>'
        "</body>"
    )


def _tool_sites() -> list[str]:
    table = kinematics.table()
    orientation = _xyaxes(table.tooltip_rotation)
    jaw_tip = table.tooltip_rotation[:, 2] * table.jaw_tip_length_m
    return [
        f'<site name="tool" pos="0 0 0" xyaxes="{orientation}" size="0.001"/>',
        f'<site name="jaw_tip" pos="{_nums(jaw_tip)}" xyaxes="{orientation}" size="0.001"/>',
    ]


def _arm_body(index: int) -> str:
    """Body ``index`` with its joint and geoms, the rest of the chain nested inside it."""
    table = kinematics.table()
    link = table.links[index]
    fixed = kinematics.link_transform(link, 0.0)
    kind = "hinge" if link.kind == "revolute" else "slide"
    drive = _ARM_DRIVES[index]
    inner = (
        [_arm_body(index + 1)]
        if index + 1 < kinematics.N_JOINTS
        else [*_tool_sites(), _finger("jaw_left", 1.0), _finger("jaw_right", -1.0)]
    )
    return "\n".join(
        [
            f'<body name="{link.joint}" pos="{_nums(fixed[:3, 3])}" xyaxes="{_xyaxes(fixed[:3, :3])}" '
            'gravcomp="1">',
            f'<joint name="{link.joint}" type="{kind}" axis="0 0 1" range="{_nums((link.lower, link.upper))}" '
            f'limited="true" armature="{_num(drive.armature)}"/>',
            *([_RCM_LINK_INERTIAL] if index < 2 else []),
            *_arm_geoms(index),
            *inner,
            "</body>",
        ]
    )


def _position_actuator(name: str, transmission: str, inertia: float, lower: float, upper: float) -> str:
    """Gains that make ``inertia`` a critically damped second-order system at ``_STEP_OMEGA_RAD_S``."""
    kp, kv = inertia * _STEP_OMEGA_RAD_S**2, 2.0 * inertia * _STEP_OMEGA_RAD_S
    return (
        f'<position name="{name}" {transmission}="{name}" kp="{_num(kp)}" kv="{_num(kv)}" '
        f'ctrlrange="{_nums((lower, upper))}" ctrllimited="true"/>'
    )


def _actuators() -> list[str]:
    table = kinematics.table()
    arm = [
        _position_actuator(link.joint, "joint", drive.inertia, link.lower, link.upper)
        for link, drive in zip(table.links, _ARM_DRIVES, strict=True)
    ]
    return [*arm, _position_actuator("jaw", "tendon", _JAW_INERTIA, table.jaw_lower, table.jaw_upper)]


def _scene_elements(scene: TaskScene, n_targets: int) -> list[str]:
    board_center = (*np.asarray(scene.box_center_m)[:2], scene.board_top_z_m - scene.board_thickness_m / 2)
    board_size = (*scene.board_half_m, scene.board_thickness_m / 2)
    targets = [
        f'<body name="target{i}" mocap="true" pos="{_nums(_TARGET_PARK_M)}">'
        '<geom type="sphere" size="0.004" contype="0" conaffinity="0" group="2" rgba="0.1 0.8 0.2 0.6"/>'
        "</body>"
        for i in range(n_targets)
    ]
    return [
        f'<geom name="board" type="box" pos="{_nums(board_center)}" size="{_nums(board_size)}" '
        f'contype="0" conaffinity="{_BOARD_CONAFFINITY}" priority="1" solref="{_nums(_BOARD_SOLREF)}" '
        f'solimp="{_nums(_BOARD_SOLIMP)}" rgba="0.85 0.75 0.6 1"/>',
        *targets,
        f'<camera name="endoscope" pos="{_nums(scene.camera_position_m)}" '
        f'xyaxes="{_nums(_look_at_xyaxes(scene.camera_position_m, scene.camera_target_m))}" '
        f'fovy="{_num(scene.camera_fovy_deg)}"/>',
    ]


def mjcf(scene: TaskScene | None = TaskScene(), *, n_targets: int = 10) -> str:  # noqa: B008 (frozen)
    """The MuJoCo model: the arm at the world origin (the RCM), 1 ms timestep, and the scene if given."""
    if n_targets < 0:
        raise ValueError(f"mjcf n_targets must be >= 0, got {n_targets}")
    world = [
        '<light name="top" pos="0 0 0.5" dir="0 0 -1" directional="true"/>',
        '<body name="rcm"><geom name="rcm_marker" type="sphere" size="0.003" contype="0" '
        'conaffinity="0" group="2" rgba="0.9 0.2 0.2 1"/>',
        _arm_body(0),
        "</body>",
        *(_scene_elements(scene, n_targets) if scene is not None else []),
    ]
    return "\n".join(
        [
            '<mujoco model="psm">',
            '<compiler angle="radian" autolimits="true"/>',
            '<option timestep="0.001" integrator="implicitfast"/>',
            # the targets are parked far away: fix the extent so the near clip plane stays small
            '<statistic extent="0.4" center="0 0 -0.12"/>',
            '<visual><global offwidth="640" offheight="480"/></visual>',
            f'<default><geom contype="{_ARM_CONTYPE}" conaffinity="0"/></default>',
            "<worldbody>",
            *world,
            "</worldbody>",
            "<tendon>",
            '<fixed name="jaw"><joint joint="jaw_left" coef="1"/><joint joint="jaw_right" coef="1"/></fixed>',
            "</tendon>",
            "<equality>",
            '<joint name="jaw_symmetric" joint1="jaw_right" joint2="jaw_left" polycoef="0 1 0 0 0" '
            'solref="0.004 1"/>',
            "</equality>",
            "<actuator>",
            *_actuators(),
            "</actuator>",
            "</mujoco>",
            "",
        ]
    )


def _urdf_origin(transform: np.ndarray) -> str:
    return f'<origin xyz="{_nums(transform[:3, 3])}" rpy="{_nums(_rpy(transform[:3, :3]))}"/>'


def urdf() -> str:
    """The Pinocchio model: the six arm joints from the RCM link, and fixed ``tool``/``jaw_tip`` frames."""
    table = kinematics.table()
    parents = ["rcm", *(f"{link.joint}_link" for link in table.links)]
    lines = ['<robot name="psm">', '<link name="rcm"/>']
    for link, parent, child, (effort, velocity) in zip(
        table.links, parents[:-1], parents[1:], _URDF_LIMITS, strict=True
    ):
        lines += [
            f'<link name="{child}"/>',
            f'<joint name="{link.joint}" type="{link.kind}">',
            f'<parent link="{parent}"/><child link="{child}"/>',
            _urdf_origin(kinematics.link_transform(link, 0.0)),
            '<axis xyz="0 0 1"/>',
            f'<limit lower="{_num(link.lower)}" upper="{_num(link.upper)}" effort="{_num(effort)}" '
            f'velocity="{_num(velocity)}"/>',
            "</joint>",
        ]
    tool = np.eye(4)
    tool[:3, :3] = table.tooltip_rotation
    jaw_tip = np.eye(4)
    jaw_tip[2, 3] = table.jaw_tip_length_m
    for name, parent, transform in (("tool", parents[-1], tool), ("jaw_tip", "tool", jaw_tip)):
        lines += [
            f'<link name="{name}"/>',
            f'<joint name="{name}_fixed" type="fixed"><parent link="{parent}"/><child link="{name}"/>',
            _urdf_origin(transform),
            "</joint>",
        ]
    return "\n".join([*lines, "</robot>", ""])
