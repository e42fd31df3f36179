"""Doggy as a URDF robot description, generated from its parameters: the rigid link side (Eq. 1, 3).

A URDF describes a tree of rigid links joined by joints. Doggy's tree is a chain

    base ──joint_1──▶ hip ──joint_2──▶ yoke ──joint_3──▶ bat ──(fixed)──▶ bat_centre

and it carries exactly what kinematics.py and dynamics.py use of the link side:

    joint_1   origin T_1^0 (the pivot) in base, axis +z     R_1^0 = Rz(q1)
    joint_2   origin 0 in hip,                   axis +y     R_2^1 = Ry(q2)
    joint_3   origin 0 in yoke,                  axis −x     R_3^2 = Rx(−q3) = rotation by q3 about −x
    body i    frame origin at the pivot, mass m_i, COM c_i, inertia about the COM diag(I_c) (params.Body)
    bat_centre   the bat point T_EOF^3 in the bat's frame: f_kin(q) (Eq. 1) is its world position

so a URDF consumer's joint vector is tloc's q, in the same order and with the same signs, and its
M(q), c(q, q̇), τ_g(q) are those of Eq. 3 (with gravity g along −z: URDF has no gravity, the
consumer sets robot.gravity_mps2 itself).

The joints are ``continuous``: the model has no position limits (the optimiser constrains no angle
and the plant integrates q unbounded), and a ``revolute`` joint would have to state limits the robot
does not have; tools that clamp to limits (Rerun's joint transforms do) would then draw a wrong pose.
No effort or velocity limits either, for the same reason.

Geometry: the bat is a sphere of robot.bat_radius_m about the bat point, as visual and as collision
geometry (the ball hits it), on the massless link bat_centre (fixed to the bat: the same rigid body,
and a frame that holds the sphere alone); the carbon rod is a visual cylinder of the bat from the
pivot to the sphere's surface, and the stand a visual cylinder from the floor to the pivot. The
rod's and the stand's radii are drawing choices (ROD_RADIUS_M, STAND_RADIUS_M); hip and yoke have
no known shape and are not drawn.

Not in the URDF: the motor/belt side of Eq. 4-10 — motor inertia B, belt stiffness K and damping D,
the gear ratio and the motor states θ. URDF joints are rigid; its ``<dynamics damping>`` would be a
damping of q̇ against the parent link, not of q̇ − θ̇ across a belt, so writing D there would be a
different robot. The URDF is therefore the rigid-body model M(q) q̈ + c + τ_g = τ of Eq. 3, with τ
the belts' torque K(θ − q) + D(θ̇ − q̇).

Numbers are written with Python's shortest round-trip repr, so a parser reads back the exact floats
of the parameter file. The package ships the URDF of the reference robot as
``tloc_core/data/doggy.urdf`` (tests/test_urdf.py checks it equals ``urdf_text`` of the default
robot, and its failure prints this command); after a change of the parameters or of this module,
regenerate it from the repository root (tloc_core has no command line of its own):

    python -c "from tloc_core.urdf import urdf_text; from tloc_core.params import default_parameters; \\
print(urdf_text(default_parameters().robot), end='')" > tloc_core/data/doggy.urdf
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from collections.abc import Sequence
from typing import Final

import numpy as np

from .params import Body, Robot

__all__ = [
    "ROBOT_NAME",
    "BASE_LINK",
    "JOINT_NAMES",
    "BAT_CENTRE_LINK",
    "ROD_RADIUS_M",
    "STAND_RADIUS_M",
    "urdf_text",
]

ROBOT_NAME: Final = "doggy"
BASE_LINK: Final = "base"
JOINT_NAMES: Final = ("joint_1", "joint_2", "joint_3")
BAT_CENTRE_LINK: Final = "bat_centre"
JOINT_AXES: Final = ((0.0, 0.0, 1.0), (0.0, 1.0, 0.0), (-1.0, 0.0, 0.0))  # in the parent's frame, as kinematics.py
ROD_RADIUS_M: Final = 0.015
STAND_RADIUS_M: Final = 0.04
# RGBA in [0, 1]: greys for the structure, a see-through off-white bat (the bat path runs inside it).
MATERIALS: Final = {"stand": (0.35, 0.35, 0.35, 1.0), "rod": (0.24, 0.24, 0.24, 1.0), "bat": (0.94, 0.94, 0.9, 0.35)}


def _number(x: float) -> str:
    return repr(float(x))


def _numbers(xs: Sequence[float] | np.ndarray) -> str:
    return " ".join(_number(x) for x in xs)


def _origin(parent: ET.Element, xyz: Sequence[float] | np.ndarray, rpy: Sequence[float] = (0.0, 0.0, 0.0)) -> None:
    ET.SubElement(parent, "origin", xyz=_numbers(xyz), rpy=_numbers(rpy))


def _z_to(direction: np.ndarray) -> tuple[float, float, float]:
    """URDF rpy of the rotation Rz(yaw) Ry(pitch) that turns +z into ``direction`` (a cylinder's axis)."""
    x, y, z = direction
    return 0.0, float(np.arctan2(np.hypot(x, y), z)), float(np.arctan2(y, x))


def _shape(parent: ET.Element, kind: str, *, xyz: np.ndarray, rpy: Sequence[float] = (0.0, 0.0, 0.0),
           material: str | None = None, **size: float) -> None:
    """A <visual> or <collision> (``kind``) holding one primitive: sphere(radius) or cylinder(radius, length)."""
    element = ET.SubElement(parent, kind)
    _origin(element, xyz, rpy)
    geometry = ET.SubElement(element, "geometry")
    ET.SubElement(geometry, "cylinder" if "length" in size else "sphere", {k: _number(v) for k, v in size.items()})
    if material is not None:
        ET.SubElement(element, "material", name=material)


def _inertial(link: ET.Element, body: Body) -> None:
    """Mass, COM and inertia about the COM in the body's axes (params.Body: diagonal)."""
    inertial = ET.SubElement(link, "inertial")
    _origin(inertial, body.com_m)
    ET.SubElement(inertial, "mass", value=_number(body.mass_kg))
    ixx, iyy, izz = body.inertia_com_kgm2
    ET.SubElement(inertial, "inertia", ixx=_number(ixx), ixy="0.0", ixz="0.0", iyy=_number(iyy), iyz="0.0",
                  izz=_number(izz))


def _joint(root: ET.Element, name: str, kind: str, parent: str, child: str, xyz: Sequence[float] | np.ndarray,
           axis: Sequence[float] | None = None) -> None:
    joint = ET.SubElement(root, "joint", name=name, type=kind)
    _origin(joint, xyz)
    ET.SubElement(joint, "parent", link=parent)
    ET.SubElement(joint, "child", link=child)
    if axis is not None:
        ET.SubElement(joint, "axis", xyz=_numbers(axis))


def _check(robot: Robot) -> None:
    names = [BASE_LINK, *(b.name for b in robot.bodies), BAT_CENTRE_LINK]
    if len(set(names)) != len(names) or not all(names):
        raise ValueError(f"robot.bodies: expected distinct non-empty names other than {BASE_LINK!r} and "
                         f"{BAT_CENTRE_LINK!r}, got {[b.name for b in robot.bodies]}")
    if robot.arm_length_m <= robot.bat_radius_m:
        raise ValueError(f"robot.bat_radius_m: expected less than the arm length {robot.arm_length_m} m "
                         f"(the rod runs from the pivot to the bat's surface), got {robot.bat_radius_m}")
    if robot.pivot_m[2] <= 0.0:
        raise ValueError(f"robot.pivot_m: expected a pivot above the floor (z > 0) for the stand, "
                         f"got {robot.pivot_m.tolist()}")


def urdf_text(robot: Robot) -> str:
    """The URDF document of ``robot`` (see the module docstring), as text ending in a newline.

    Deterministic: the same Robot gives the same text, byte for byte.
    """
    _check(robot)
    root = ET.Element("robot", name=ROBOT_NAME)
    root.append(ET.Comment(" Generated by tloc_core.urdf.urdf_text from the robot's parameters; do not edit. "
                           "Joint vector = tloc's q. Rigid link side only: motor inertia B, belt stiffness K "
                           "and damping D are not in a URDF. "))
    for name, rgba in MATERIALS.items():
        ET.SubElement(ET.SubElement(root, "material", name=name), "color", rgba=_numbers(rgba))

    pivot = robot.pivot_m
    stand = ET.SubElement(root, "link", name=BASE_LINK)
    _shape(stand, "visual", xyz=np.array([pivot[0], pivot[1], pivot[2] / 2]), material="stand",
           radius=STAND_RADIUS_M, length=pivot[2])

    parent = BASE_LINK
    for i, (body, name, axis) in enumerate(zip(robot.bodies, JOINT_NAMES, JOINT_AXES, strict=True)):
        link = ET.SubElement(root, "link", name=body.name)
        _inertial(link, body)
        _joint(root, name, "continuous", parent, body.name, pivot if i == 0 else np.zeros(3), axis)
        parent = body.name

    bat, offset = link, robot.bat_offset_m  # the loop's last link
    direction = offset / robot.arm_length_m
    rod_length = robot.arm_length_m - robot.bat_radius_m
    _shape(bat, "visual", xyz=direction * rod_length / 2, rpy=_z_to(direction), material="rod",
           radius=ROD_RADIUS_M, length=rod_length)
    centre = ET.SubElement(root, "link", name=BAT_CENTRE_LINK)
    _shape(centre, "visual", xyz=np.zeros(3), material="bat", radius=robot.bat_radius_m)
    _shape(centre, "collision", xyz=np.zeros(3), radius=robot.bat_radius_m)
    _joint(root, "bat_centre_joint", "fixed", parent, BAT_CENTRE_LINK, offset)

    ET.indent(root)
    return '<?xml version="1.0"?>\n' + ET.tostring(root, encoding="unicode") + "\n"
