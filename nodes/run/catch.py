"""The result of a ball-game run: per throw what the in-process game reports, from the messages of the run.

Launch collects, from the recording (or live without one), the plant's camera frames and Impacts, the
tracker's BallEstimates and goals, and the commands and states, and rebuilds each throw's
``tloc_core.game.ThrowResult``, so that the table, the JSON keys and the catch summary are the game's own
(``ThrowResult.as_dict``, ``catch_summary``), computed from what travelled on the bus:

* revisions: the BallEstimates that sent a revision of the ball's hit goal (T, p, v, m_eff of the intercept);
* impact, contact time: the plant's Impact (the link velocity jump is not on the wire: NaN);
* landing error: ``game.landing_error_m`` on the Impact's ball position and outgoing velocity;
* peak torque: max |u| over the commands of the throw's slot up to its rest goal's T (the game's run);
* rest error: ‖p(T_rest) − p_rest‖ from the State at the rest goal's T (the latest revision's), or the nearest
  heard within :data:`REST_SLACK_TICKS` (see there);
* declined frames: the BallEstimates whose reason is an intercept declined;
* x, u: the States and Commands of the throw's ticks; the ball's state is not on the wire (NaN).
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from nodes.run.scenarios import BALL_GAME_SLOT_S, Scenario
from nodes.tracker import GOAL_IDS_PER_BALL, NOT_DECLINED
from protocol import messages as msg
from tloc_core.ball import default_ball_world
from tloc_core.game import Revision, ThrowResult, catch_summary, landing_error_m, make_game
from tloc_core.impact import Impact

__all__ = ["CatchLog", "throw_results", "catch_result"]

TOPICS = ("camera", "ball", "impact", "goal")
"""The ball game's topics launch reads, besides states and commands."""

REST_SLACK_TICKS = 5
"""How far from the rest goal's T the State may be that stands in for p(T_rest) when T's own was not heard: a
realtime run without a recording reads States live, and those are dropped, not queued, on a congested link.
At T the bat comes to rest (v = 0); 5 ms off at the few m/s² it decelerates with moves it by < 0.1 mm, against
rest errors of millimetres."""


@dataclass
class CatchLog:
    """What a ball-game run published, by ball id (and by tick for the 1 kHz topics)."""

    dt_ns: int
    estimates: dict[int, list[msg.BallEstimate]] = field(default_factory=dict)
    impacts: dict[int, msg.Impact] = field(default_factory=dict)
    rest_goals: dict[int, msg.Goal] = field(default_factory=dict)
    frames: Counter = field(default_factory=Counter)
    frames_seen: Counter = field(default_factory=Counter)
    bat_positions: dict[int, np.ndarray] = field(default_factory=dict)
    states: dict[int, np.ndarray] = field(default_factory=dict)
    torques: dict[int, np.ndarray] = field(default_factory=dict)

    def take(self, topic: str, m: msg.Message) -> None:
        if topic == "state":
            self.bat_positions[m.tick] = m.bat_position
            self.states[m.tick] = m.x
        elif topic == "command":
            self.torques[m.tick] = m.torque
        elif topic == "camera" and m.ball_id:
            self.frames[m.ball_id] += 1
            self.frames_seen[m.ball_id] += m.seen
        elif topic == "ball" and m.ball_id:
            self.estimates.setdefault(m.ball_id, []).append(m)
        elif topic == "impact":
            self.impacts[m.ball_id] = m
        elif topic == "goal" and m.id % GOAL_IDS_PER_BALL == 2:
            ball_id = m.id // GOAL_IDS_PER_BALL
            if ball_id not in self.rest_goals or m.revision > self.rest_goals[ball_id].revision:
                self.rest_goals[ball_id] = m


def _impact(m: msg.Impact) -> Impact:
    return Impact(normal=m.normal, impulse_ns=m.impulse, effective_mass_kg=m.effective_mass_kg,
                  ball_position_m=m.ball_position, bat_position_m=m.bat_position,
                  ball_velocity_before_mps=m.ball_velocity_before, ball_velocity_after_mps=m.ball_velocity_after,
                  bat_velocity_before_mps=m.bat_velocity_before, bat_velocity_after_mps=m.bat_velocity_after,
                  link_velocity_jump_radps=np.full(3, np.nan))


def _revisions(estimates: list[msg.BallEstimate], dt_ns: int) -> tuple[Revision, ...]:
    """The revisions sent, in order."""
    return tuple(Revision(tick=e.tick, revision=e.revision, T_s=e.hit_time_ns * 1e-9,
                          T_tick=round(e.hit_time_ns / dt_ns), p_m=e.hit_position, v_mps=e.hit_velocity,
                          effective_mass_kg=e.effective_mass)
                 for e in estimates if e.goal_id)


def _nearest(by_tick: dict[int, np.ndarray], tick: int, slack: int) -> np.ndarray | None:
    """The value at ``tick``, else at the nearest tick heard within ``slack`` (the earlier on a tie); None if none."""
    for k in sorted(range(tick - slack, tick + slack + 1), key=lambda k: abs(k - tick)):
        if k in by_tick:
            return by_tick[k]
    return None


def throw_results(sc: Scenario, log: CatchLog) -> list[ThrowResult]:
    """One ThrowResult per throw of the scenario, from the run's messages."""
    world = make_game(sc.params, default_ball_world()).world
    rest_position = sc.params.robot.pivot_m + np.array([0.0, 0.0, sc.params.robot.arm_length_m])
    slot_ticks = round(BALL_GAME_SLOT_S * 1e9 / log.dt_ns)
    results = []
    for i, throw in enumerate(sc.throws):
        b = throw.ball_id
        estimates = log.estimates.get(b, [])
        revisions = _revisions(estimates, log.dt_ns)
        m = log.impacts.get(b)
        impact = None if m is None else _impact(m)
        rest = log.rest_goals.get(b)
        end = i * slot_ticks + slot_ticks if rest is None else round(rest.hit_time_ns / log.dt_ns)
        start = i * slot_ticks
        u = np.array([log.torques[k] for k in range(start, end) if k in log.torques]).reshape(-1, 3)
        x = np.array([log.states[k] for k in range(start, end + 1) if k in log.states]).reshape(-1, 12)
        p_end = _nearest(log.bat_positions, end, REST_SLACK_TICKS)
        declined = tuple((e.tick, e.reason) for e in estimates
                         if e.reason and e.reason not in NOT_DECLINED and not e.reason.startswith("rejected"))
        reason = declined[-1][1] if declined else "no camera frame measured the ball"
        results.append(ThrowResult(
            throw=throw, playable=bool(revisions), reason="" if revisions else reason, revisions=revisions,
            impact=impact, contact_time_s=None if m is None else m.contact_time_ns * 1e-9,
            landing_error_m=None if impact is None else landing_error_m(world, impact, throw.target_m),
            peak_torque_nm=np.max(np.abs(u), axis=0, initial=0.0),
            rest_error_m=float("nan") if p_end is None else float(np.linalg.norm(p_end - rest_position)),
            end_tick=end, frames=log.frames[b], frames_seen=log.frames_seen[b], declined=declined,
            x=x, u=u, ball=np.full((len(x), 6), np.nan)))
    return results


def catch_result(sc: Scenario, log: CatchLog) -> dict[str, Any]:
    """The JSON of a ball-game run: every throw's ``as_dict`` and the catch summary."""
    results = throw_results(sc, log)
    return {"throws": [r.as_dict() for r in results], "summary": catch_summary(results)}
