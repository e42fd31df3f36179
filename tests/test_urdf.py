"""The URDF of Doggy: the packaged file is the generated one, and Pinocchio — an independent rigid-body
library that shares no code with tloc_core — reads from it the same robot that kinematics.py and
dynamics.py compute: M(q), the Coriolis/centrifugal torques, the gravity torques, the bat point and
its Jacobian, and the bat sphere."""

import fnmatch
import tomllib
import xml.etree.ElementTree as ET
from importlib import resources
from pathlib import Path

import numpy as np
import pytest

import tloc_core.urdf as urdf_module
from tloc_core.dynamics import Model, bias_torques, gravity_torques, mass_matrix
from tloc_core.kinematics import f_kin, kin_jacobian
from tloc_core.params import Body
from tloc_core.urdf import BAT_CENTRE_LINK, JOINT_NAMES, urdf_text

ROOT = Path(__file__).resolve().parents[1]
STATES = 20
# Relative to the largest entry of the compared quantity. Both libraries compute in float64 from the same
# numbers (the URDF holds them exactly): measured at most 2.9e-15 (C q̇), 5.6e-16 (M), 3.5e-16 (J).
TOLERANCE = 1e-14


def test_packaged_urdf_is_the_generated_one(robot):
    packaged = resources.files("tloc_core").joinpath("data/doggy.urdf").read_text(encoding="utf-8")
    command = urdf_module.__doc__.split("repository root")[1].split(":\n\n")[1].strip()
    assert packaged == urdf_text(robot), f"tloc_core/data/doggy.urdf is stale; regenerate it with:\n{command}"


def test_package_data_ships_every_data_file():
    """A file in tloc_core/data that no package-data pattern matches would be missing from a wheel."""
    patterns = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["package-data"]["tloc_core"]
    files = [p.relative_to(ROOT / "tloc_core").as_posix() for p in (ROOT / "tloc_core/data").iterdir()]
    assert "data/doggy.urdf" in files
    assert [f for f in files if not any(fnmatch.fnmatch(f, p) for p in patterns)] == []


def test_chain_has_continuous_joints_in_q_order_and_no_motor_side(robot):
    root = ET.fromstring(urdf_text(robot))
    joints = {j.get("name"): j for j in root.iter("joint")}
    chain = [(j.get("type"), j.find("parent").get("link"), j.find("child").get("link"), j.find("axis").get("xyz"))
             for j in (joints[name] for name in JOINT_NAMES)]
    assert chain == [("continuous", "base", "hip", "0.0 0.0 1.0"), ("continuous", "hip", "yoke", "0.0 1.0 0.0"),
                     ("continuous", "yoke", "bat", "-1.0 0.0 0.0")]
    # No limits (the model has none), no joint damping or transmissions (D, K, B act across the belts).
    assert [e.tag for e in root.iter() if e.tag in ("limit", "dynamics", "transmission", "safety_controller")] == []


@pytest.mark.parametrize("change, message", [
    (dict(bat_radius_m=0.95), "robot.bat_radius_m: expected less than the arm length 0.9 m"),
    (dict(pivot_m=[0.0, 0.0, -0.1]), r"robot.pivot_m: expected a pivot above the floor"),
])
def test_bad_robot_is_rejected(robot, change, message):
    with pytest.raises(ValueError, match=message):
        urdf_text(robot.replace(**change))


def test_duplicate_link_names_are_rejected(robot):
    bodies = (robot.bodies[0], robot.bodies[1], Body("base", 1.0, (0, 0, 0.5), (0.1, 0.1, 0.1)))
    with pytest.raises(ValueError, match="robot.bodies: expected distinct non-empty names"):
        urdf_text(robot.replace(bodies=bodies))


# ------------------------------------------------------------------ Pinocchio


@pytest.fixture(scope="module")
def pin():
    return pytest.importorskip("pinocchio", reason="the Pinocchio check needs `pip install pin` (the test extra "
                               "installs it where PyPI has its wheels: Linux and macOS)")


def _lopsided(robot):
    """Doggy with every term that the reference robot has at zero made non-zero: the bat point, the COMs and
    the pivot off the axes, a different gravity, so that a swapped axis or a dropped offset shows."""
    bodies = tuple(Body(b.name, b.mass_kg * (1 + 0.1 * i), com, b.inertia_com_kgm2 * (1 + 0.2 * i))
                   for i, (b, com) in enumerate(zip(robot.bodies, [(0.01, -0.02, 0.03), (-0.03, 0.02, 0.01),
                                                                   (0.05, -0.04, 0.7)], strict=True)))
    return robot.replace(bodies=bodies, bat_offset_m=[0.12, -0.2, 0.85], pivot_m=[0.1, -0.05, 1.1],
                         gravity_mps2=9.7)


@pytest.fixture(params=["reference", "lopsided"])
def case(request, robot, pin):
    """(robot, Pinocchio model and data of its URDF)."""
    robot = robot if request.param == "reference" else _lopsided(robot)
    model = pin.buildModelFromXML(urdf_text(robot))
    model.gravity.linear = np.array([0.0, 0.0, -robot.gravity_mps2])  # URDF carries no gravity
    return robot, model, model.createData()


def _pin_q(model, q):
    """tloc's q as Pinocchio's configuration: a continuous joint is (cos q_i, sin q_i)."""
    out = np.empty(model.nq)
    for joint, angle in zip(model.joints[1:], q, strict=True):
        assert joint.nq == 2 and joint.nv == 1
        out[joint.idx_q:joint.idx_q + 2] = np.cos(angle), np.sin(angle)
    return out


def _states(rng):
    """Angles beyond ±π (the joints are continuous) and brisk speeds."""
    return rng.uniform(-4.0, 4.0, (STATES, 3)), rng.uniform(-5.0, 5.0, (STATES, 3))


def _relative_error(a, b):
    return float(np.abs(a - b).max() / np.abs(b).max())


def test_pinocchio_reads_the_joints_in_q_order(case):
    _, model, _ = case
    assert list(model.names[1:]) == list(JOINT_NAMES)
    assert [model.idx_vs[i] for i in range(1, 4)] == [0, 1, 2]


def test_mass_matrix_coriolis_and_gravity_match_pinocchio(pin, case, rng):
    robot, model, data = case
    tloc = Model.from_robot(robot)
    q, qd = _states(rng)
    M, bias, g = mass_matrix(tloc, q), bias_torques(tloc, q, qd), gravity_torques(tloc, q)
    errors = {"M": 0.0, "C q̇": 0.0, "τ_g": 0.0}
    for k in range(STATES):
        qp = _pin_q(model, q[k])
        M_pin = pin.crba(model, data, qp)
        M_pin = np.triu(M_pin) + np.triu(M_pin, 1).T  # crba fills the upper triangle
        g_pin = pin.computeGeneralizedGravity(model, data, qp).copy()
        c_pin = pin.rnea(model, data, qp, qd[k], np.zeros(3)) - g_pin
        c_pin_matrix = pin.computeCoriolisMatrix(model, data, qp, qd[k]) @ qd[k]
        assert _relative_error(c_pin_matrix, c_pin) < TOLERANCE  # Pinocchio's C(q, q̇) q̇ is its own RNEA's
        errors["M"] = max(errors["M"], _relative_error(M[k], M_pin))
        errors["C q̇"] = max(errors["C q̇"], _relative_error(bias[k] - g[k], c_pin))
        errors["τ_g"] = max(errors["τ_g"], _relative_error(g[k], g_pin))
    assert max(errors.values()) < TOLERANCE, errors


def test_bat_point_and_jacobian_match_pinocchio(pin, case, rng):
    robot, model, data = case
    frame = model.getFrameId(BAT_CENTRE_LINK)
    q, _ = _states(rng)
    p, J = f_kin(robot, q), kin_jacobian(robot, q)
    for k in range(STATES):
        qp = _pin_q(model, q[k])
        pin.forwardKinematics(model, data, qp)
        pin.updateFramePlacements(model, data)
        J_pin = pin.computeFrameJacobian(model, data, qp, frame, pin.LOCAL_WORLD_ALIGNED)[:3]
        assert _relative_error(p[k], data.oMf[frame].translation) < TOLERANCE
        assert _relative_error(J[k], J_pin) < TOLERANCE


def test_bat_sphere_and_rod_geometry_in_pinocchio(pin, case):
    """The collision model is the bat sphere about the bat point; the rod's visual cylinder runs along
    the arm from the pivot to the sphere's surface (checks the cylinder's rpy)."""
    robot, model, _ = case
    collision = pin.buildGeomFromUrdfString(model, urdf_text(robot), pin.COLLISION)
    [sphere] = collision.geometryObjects
    assert sphere.geometry.radius == robot.bat_radius_m and sphere.parentJoint == model.getJointId(JOINT_NAMES[2])
    np.testing.assert_array_equal(sphere.placement.translation, robot.bat_offset_m)
    visual = pin.buildGeomFromUrdfString(model, urdf_text(robot), pin.VISUAL)
    [rod] = [g for g in visual.geometryObjects if g.parentJoint == model.getJointId(JOINT_NAMES[2])
             and hasattr(g.geometry, "halfLength")]
    direction = robot.bat_offset_m / robot.arm_length_m
    rod_length = robot.arm_length_m - robot.bat_radius_m
    assert 2 * rod.geometry.halfLength == pytest.approx(rod_length, rel=1e-15)
    np.testing.assert_allclose(rod.placement.rotation[:, 2], direction, atol=1e-15)
    np.testing.assert_allclose(rod.placement.translation, direction * rod_length / 2, atol=1e-15)
