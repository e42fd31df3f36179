"""The microcontroller's only job: u = K̄_n · x̄ every 1 ms, sample and hold (Section 5.6).

This module imports nothing from the optimiser: the firmware knows gain
schedules, not how they are made.
"""

from __future__ import annotations

import numpy as np

from .checks import check_state
from .schedule import GainSchedule

__all__ = ["SAFE_COMMAND", "firmware_step"]

# Without a valid schedule (none yet, or past its last step) the firmware
# commands zero torque: the motors go limp, as an emergency stop would leave
# them. Anything else (holding the last gain, a brake) would be a controller
# the optimiser did not design and might not be stable.
SAFE_COMMAND = np.zeros(3)
SAFE_COMMAND.setflags(write=False)


def firmware_step(schedule: GainSchedule | None, tick: int, x: np.ndarray) -> tuple[np.ndarray, bool]:
    """The command for one tick (Eq. 19 in the affine form): u_k = K̄_k (x_k, 1).

    Args:
        schedule: the latest gain schedule, or None.
        tick: absolute firmware tick k.
        x: measured state at tick k, (12,).

    Returns:
        (u (3,) [N m], whether the schedule covered the tick; False means SAFE_COMMAND).
    """
    x = check_state(x)
    if schedule is None or not schedule.covers(tick):
        return SAFE_COMMAND.copy(), False
    K = schedule.gains[tick - schedule.first_tick]
    return K[:, :12] @ x + K[:, 12], True
