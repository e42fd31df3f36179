"""The acceptance figures the tests bound: what was measured, and the bound derived from it.

A bound sits at about three times the measured value, so that a regression
shows. Measured on the 2-core Xeon development machine, 2026-12-15:
the experiments with ``python -m tloc_core.experiments --all --json FILE``,
batting with ``MemoryStack(scenario("batting")).run()`` (tests/memory_stack.py;
a lockstep launch.py run equals it bit for bit, tests/test_stack.py).
"""

from __future__ import annotations

import numpy as np

FACTOR = 3.0
# Peak torque is no error that should be near zero: the README's variants move it by at most 2.2x
# (integral running costs: 169 against 77 N m on a), a divergence by 30x or more. 1.5x catches both.
TORQUE_FACTOR = 1.5

# experiment: (|Δp| [m], |Δv| [m/s], largest peak |u| over the axes [N m]) measured at T.
EXPERIMENTS = {
    "elasticity": (0.3005e-3, 0.1716e-3, 34.97),
    "a": (0.0209e-3, 0.1673e-3, 76.54),
    "b": (0.00588e-3, 0.0677e-3, 38.60),
    "c": (0.0861e-3, 0.1641e-3, 75.31),
    "friction": (0.00657e-3, 0.0956e-3, 76.71),
}

# Monte Carlo over 100 seeded plants: (median, max) of |Δp| [m] and of |Δv| [m/s].
MONTE_CARLO = {
    "montecarlo-BK": ((0.363e-3, 0.895e-3), (0.0098, 0.0232)),
    "montecarlo-BKD": ((4.61e-3, 7.24e-3), (0.0439, 0.1019)),
}

# Batting, lockstep: |Δp| [m] and |Δv| [m/s] at each goal's T, in the scenario's goal order.
BATTING_POSITION_ERRORS_M = (0.0131e-3, 0.1907e-3, 0.1998e-3, 0.4007e-3, 0.1860e-3, 0.2121e-3, 0.2527e-3, 0.1816e-3)
BATTING_VELOCITY_ERRORS_MPS = (0.1190e-3, 0.0271e-3, 0.3657e-3, 0.0756e-3, 0.1108e-3, 0.0350e-3, 0.1292e-3, 0.0308e-3)


def measured(name: str, quantity: str) -> float:
    """The measured "position_error_m" or "velocity_error_mps" of one experiment."""
    return EXPERIMENTS[name][("position_error_m", "velocity_error_mps").index(quantity)]


def experiment_bounds(name: str) -> tuple[float, float, float]:
    """(|Δp| [m], |Δv| [m/s], peak |u| [N m]) bounds of one experiment."""
    p, v, u = EXPERIMENTS[name]
    return FACTOR * p, FACTOR * v, TORQUE_FACTOR * u


def assert_batting_goals(position_errors_m, velocity_errors_mps) -> None:
    """Every batting goal within three times its own measured error."""
    np.testing.assert_array_less(position_errors_m, FACTOR * np.array(BATTING_POSITION_ERRORS_M))
    np.testing.assert_array_less(velocity_errors_mps, FACTOR * np.array(BATTING_VELOCITY_ERRORS_MPS))
