"""The firmware: u = K̄_n x̄ with sample-and-hold, and nothing else."""

import subprocess
import sys

import numpy as np
import pytest

from tloc_core.firmware import SAFE_COMMAND, firmware_step
from tloc_core.schedule import GainSchedule


def _schedule(rng, first_tick=100, N=5):
    return GainSchedule(schedule_id=7, first_tick=first_tick, gains=rng.normal(size=(N, 3, 13)), forecast=np.zeros((N + 1, 12)))


def test_applies_the_gain_of_the_absolute_tick(rng):
    s = _schedule(rng)
    x = rng.normal(size=12)
    for tick in range(100, 105):
        u, covered = firmware_step(s, tick, x)
        assert covered
        np.testing.assert_allclose(u, s.gains[tick - 100] @ np.append(x, 1.0), rtol=1e-14)


def test_safe_command_without_schedule_or_outside_it(rng):
    s = _schedule(rng)
    for schedule, tick in ((None, 0), (s, 99), (s, 105)):
        u, covered = firmware_step(schedule, tick, np.zeros(12))
        assert not covered
        np.testing.assert_array_equal(u, SAFE_COMMAND)


def test_bad_state(rng):
    with pytest.raises(ValueError, match=r"x: expected shape \(12,\) = \(q, q̇, θ, θ̇\), got \(13,\)"):
        firmware_step(_schedule(rng), 100, np.zeros(13))
    with pytest.raises(ValueError, match="x: expected finite"):
        firmware_step(_schedule(rng), 100, np.full(12, np.inf))


def test_schedule_validation(rng):
    with pytest.raises(ValueError, match=r"gains: expected shape \(N >= 1, 3, 13\), got \(4, 3, 12\)"):
        GainSchedule(schedule_id=1, first_tick=0, gains=np.zeros((4, 3, 12)), forecast=np.zeros((5, 12)))
    with pytest.raises(ValueError, match=r"forecast: expected shape \(N \+ 1, 12\) = \(5, 12\)"):
        GainSchedule(schedule_id=1, first_tick=0, gains=np.zeros((4, 3, 13)), forecast=np.zeros((4, 12)))
    with pytest.raises(ValueError, match="finite"):
        GainSchedule(schedule_id=1, first_tick=0, gains=np.full((4, 3, 13), np.nan), forecast=np.zeros((5, 12)))


def test_firmware_imports_nothing_from_the_optimiser():
    code = (
        "import sys, tloc_core.firmware; "
        "bad = [m for m in sys.modules if m.startswith('tloc_core.') and m not in "
        "('tloc_core.firmware', 'tloc_core.schedule', 'tloc_core.checks', 'tloc_core._kernel_cache')]; "
        "assert not bad, bad"
    )
    subprocess.run([sys.executable, "-c", code], check=True, timeout=60)
