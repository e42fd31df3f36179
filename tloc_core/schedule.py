"""The policy the optimiser hands to the firmware: a gain schedule K̄_n (Eq. 19, 41).

A schedule is indexed by absolute firmware tick: the gain for tick k is
``gains[k - first_tick]``, valid for ``first_tick <= k < first_tick + N``.
The firmware applies u_k = K̄_k · (x_k, 1) and holds it for one tick.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .checks import all_finite

__all__ = ["GainSchedule", "Timings"]


@dataclass(frozen=True)
class Timings:
    """Wall time of each part of one Algorithm 1 update [ms]."""

    forecast_ms: float = 0.0
    linearise_ms: float = 0.0
    discretise_ms: float = 0.0
    dp_ms: float = 0.0
    total_ms: float = 0.0


@dataclass(frozen=True)
class GainSchedule:
    """K̄_n for n = first_tick … first_tick + N − 1.

    Attributes:
        schedule_id: increasing id of the update that built it.
        first_tick: absolute firmware tick of gains[0].
        gains: K̄, (N, 3, 13) [N m per state unit; last column N m].
        forecast: the forecast x*_n it was built on, (N + 1, 12).
        goal_id: id of the goal it serves.
        timings: how long the update took.
    """

    schedule_id: int
    first_tick: int
    gains: np.ndarray
    forecast: np.ndarray
    goal_id: int = 0
    timings: Timings = field(default_factory=Timings)

    def __post_init__(self) -> None:
        gains = np.asarray(self.gains, dtype=float)
        if gains.ndim != 3 or gains.shape[1:] != (3, 13) or gains.shape[0] < 1:
            raise ValueError(f"GainSchedule.gains: expected shape (N >= 1, 3, 13), got {gains.shape}")
        forecast = np.asarray(self.forecast, dtype=float)
        if forecast.shape != (gains.shape[0] + 1, 12):
            raise ValueError(
                f"GainSchedule.forecast: expected shape (N + 1, 12) = ({gains.shape[0] + 1}, 12), got {forecast.shape}"
            )
        if not (all_finite(gains) and all_finite(forecast)):
            raise ValueError("GainSchedule: expected finite gains and forecast, got NaN or inf")
        object.__setattr__(self, "gains", gains)
        object.__setattr__(self, "forecast", forecast)

    @property
    def N(self) -> int:
        return int(self.gains.shape[0])

    @property
    def end_tick(self) -> int:
        """First tick past the schedule."""
        return self.first_tick + self.N

    def covers(self, tick: int) -> bool:
        return self.first_tick <= tick < self.end_tick

    def gain(self, tick: int) -> np.ndarray:
        """K̄ for an absolute tick, (3, 13)."""
        if not self.covers(tick):
            raise ValueError(f"tick {tick} outside the schedule's [{self.first_tick}, {self.end_tick})")
        return self.gains[tick - self.first_tick]
