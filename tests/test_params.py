"""The packaged parameter file equals the reference table (../shared/reference-robot.md).

The numbers below are a copy of that table, typed in by hand; the project never
reads ../shared at run time.
"""

import dataclasses

import numpy as np
import pytest

from tloc_core.params import Body, Weights, default_parameters, load_parameters

REFERENCE = {
    "gravity": 9.81,
    "pivot": (0.0, 0.0, 1.0),
    "bat_offset": (0.0, 0.0, 0.9),
    "bat_radius": 0.2,  # reference-ball.md: the 40 cm styrofoam sphere
    "gear_ratio": 689 / 36,
    "motor_rotor_inertia": 1.36501e-4,
    "B": 0.05,
    "K": 1500.0,
    "D": 0.0,
    "bodies": [
        ("hip", 4.0, (0, 0, 0), (0.06, 0.06, 0.04)),
        ("yoke", 2.0, (0, 0, 0), (0.02, 0.03, 0.02)),
        ("bat", 1.15, (0, 0, 0.780435), (0.0837931, 0.0837931, 0.0144)),
    ],
    "bat_inertia_about_pivot_xy": 0.784233,
    "weights": (5e6, 5e6, 1.0, 0.01),
    "friction": (5.0, 4.0, 0.1, 0.01),
    "firmware_period": 0.001,
    "optimiser_period": 0.050,
}


def test_robot_matches_reference(params):
    r = params.robot
    assert r.gravity_mps2 == REFERENCE["gravity"]
    np.testing.assert_array_equal(r.pivot_m, REFERENCE["pivot"])
    np.testing.assert_array_equal(r.bat_offset_m, REFERENCE["bat_offset"])
    assert r.bat_radius_m == REFERENCE["bat_radius"]
    assert r.gear_ratio == pytest.approx(REFERENCE["gear_ratio"], rel=1e-12)
    assert r.motor_rotor_inertia_kgm2 == REFERENCE["motor_rotor_inertia"]
    np.testing.assert_array_equal(r.motor_inertia_kgm2, [REFERENCE["B"]] * 3)
    np.testing.assert_array_equal(r.stiffness_nm_per_rad, [REFERENCE["K"]] * 3)
    np.testing.assert_array_equal(r.damping_nms_per_rad, [REFERENCE["D"]] * 3)
    # B = n_G^2 B_motor (Eq. 6) to the table's rounding.
    assert r.gear_ratio**2 * r.motor_rotor_inertia_kgm2 == pytest.approx(REFERENCE["B"], rel=1e-4)
    for body, (name, mass, com, inertia) in zip(r.bodies, REFERENCE["bodies"], strict=True):
        assert body.name == name and body.mass_kg == mass
        np.testing.assert_array_equal(body.com_m, com)
        np.testing.assert_array_equal(body.inertia_com_kgm2, inertia)
    bat = r.bodies[2].inertia_about_pivot()
    assert bat[0, 0] == pytest.approx(REFERENCE["bat_inertia_about_pivot_xy"], abs=1e-6)
    assert bat[1, 1] == pytest.approx(REFERENCE["bat_inertia_about_pivot_xy"], abs=1e-6)


def test_bat_body_is_rod_plus_sphere():
    """The bat's combined numbers follow from the rod and sphere of the table."""
    rod_m, sphere_m, sphere_r = 0.25, 0.9, 0.2
    mass = rod_m + sphere_m
    com = (rod_m * 0.35 + sphere_m * 0.9) / mass
    i_xy_pivot = rod_m * 0.7**2 / 3 + 0.4 * sphere_m * sphere_r**2 + sphere_m * 0.9**2
    assert mass == pytest.approx(1.15)
    assert com == pytest.approx(0.780435, abs=1e-6)
    assert i_xy_pivot == pytest.approx(0.784233, abs=1e-6)
    assert 0.4 * sphere_m * sphere_r**2 == pytest.approx(0.0144)


def test_weights_timing_friction(params):
    w = params.weights
    assert (w.q_p, w.q_v, w.q_vib, w.r_tau) == REFERENCE["weights"]
    f = params.friction
    assert (f.static_nm, f.coulomb_nm, f.stribeck_velocity_radps, f.smoothing_velocity_radps) == REFERENCE["friction"]
    assert params.timing.firmware_period_s == REFERENCE["firmware_period"]
    assert params.timing.optimiser_period_s == REFERENCE["optimiser_period"]
    assert params.timing.ticks_per_update == 50


def test_parameters_are_immutable(params):
    with pytest.raises(dataclasses.FrozenInstanceError):
        params.robot.gravity_mps2 = 1.0
    with pytest.raises(ValueError):
        params.robot.stiffness_nm_per_rad[0] = 1.0


@pytest.mark.parametrize(
    "make, message",
    [
        (lambda: Weights(q_p=0.0), "weights.q_p: expected a positive"),
        (lambda: Weights(r_tau=-1.0), "weights.r_tau"),
        (lambda: Weights(q_v=float("nan")), "weights.q_v"),
        (lambda: Body("b", 1.0, (0, 0), (1, 1, 1)), "b.com_m: expected 3 numbers"),
        (lambda: default_parameters().robot.replace(bat_radius_m=0.0), "robot.bat_radius_m: expected a positive"),
    ],
)
def test_bad_parameters_are_rejected(make, message):
    with pytest.raises(ValueError, match=message):
        make()


def test_a_parameter_file_with_experiments_points_at_scenarios(tmp_path):
    from importlib import resources

    base = resources.files("tloc_core").joinpath("data/doggy.toml").read_text()
    path = tmp_path / "p.toml"
    path.write_text(base + "\n[experiments.bad]\np_m = [0, 0, 1.9]\n")
    with pytest.raises(ValueError, match=r"experiments: unknown section; .*scenarios/\*.toml"):
        load_parameters(path)
