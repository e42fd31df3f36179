"""Rerun logging shared by the live viewer (``nodes.viewer``) and the file view (``nodes.view``).

Both log the same entities, as columns (``send_columns``) of many samples at
once, on two timelines: ``sim_time`` (a duration, from the messages' exact
integer ns) and ``tick`` (the 1 ms firmware tick).

    world                     3D, z up, metres
      robot/doggy             the robot drawn from its URDF (tloc_core.urdf) by Rerun's URDF loader:
                              stand, rod, bat sphere (see-through), each in its link's frame doggy/<link>;
                              a static Transform3D hangs frame doggy/base on world/robot
      robot/tf_static         the URDF's joint origins (static, from the loader)
      robot/joints/<joint>    Transform3D per tick, doggy/<parent> -> doggy/<child> at q_i (joint_1..3)
      robot/joint_axes        the three joint axes, axis 1 blue, 2 green, 3 red
      bat_path                the bat centre's path: one segment per 10 ms, each starting where the last
                              ended; the blueprint shows every segment up to the time cursor
      forecast, forecast/beads  bat positions along the latest GainSchedule.forecast: a thin line, and a
                              bead every 20 ms that stays visible where the bat follows the plan
      goal, goal/velocity     the goal aimed at, and its desired velocity as an arrow
      goal/label              the goal's label, above the goal so that it hides neither sphere nor arrow
      reached, reached/label  the bat centre at each goal's T; below it, the errors |Δp| and |Δv| at T
      target                  each throw's target, from its release (Throw)
      ball                    the ball where the camera last measured it (BallObservation), ball-sized
      ball/measured           every measured ball centre, one point per camera frame; the blueprint shows
                              every point up to the time cursor
      ball/prediction         the tracker's predicted flight from its estimate (BallEstimate) to its T, or 1 s
      ball/intercept          the tracker's intercept: the bat position at T
      hit_goal, hit_goal/velocity  the hit goal of each revision (Goal.revision), from the frame that sent it
      ball/after_hit          the ball's flight after the hit (Impact), to the ground
      ball/landing            where it lands, labelled with the distance of the flight to the target
    plots/q, qd, theta, thetad, u   per-axis time series as in the paper's Figures 6-10
    plots/u/disturbance             the disturbance torque
    plots/bat_speed                 |v| of the bat centre [m/s]; plots/bat_speed/goal: desired |v| at T
    plots/optimiser                 optimiser wall time per update [ms], one colour and marker per part
    events/updates                  a state lane: the policy in force, a new segment at each update
    events/aim                      a state lane: the goal aimed at and its T, from the previous goal's T
    events/reached                  a state lane: from each T, the reached errors |Δp| and |Δv| at T
    status/<node>                   node Status as text lines (the history)
    status_board                    the latest Status of every node, as a text document (markdown)

Colours follow the paper: axis 1 blue, 2 green, 3 red. Every series keeps
its extremes when zoomed out (aggregation MinMax): a torque peak of one
tick shows at its full height at any zoom.

Each entity family has its own ``log_*`` function that takes arrays or
messages; a new family (say, the ball) adds one function and its view entry
in :func:`blueprint`.
"""

from __future__ import annotations

import argparse
import functools
import os
import shutil
import sys
import tempfile
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Final

import numpy as np
import pyarrow as pa
import rerun as rr
import rerun.blueprint as rrb

from nodes.logs.recording import TICK_NS, TIMING_FIELDS, GoalOutcome, error_text, flight_after_impact, outcome_text
from protocol import messages as msg
from tloc_core.ball import Ball, flight_path
from tloc_core.game import closest_approach_m
from tloc_core.kinematics import f_kin, joint_axes
from tloc_core.params import Robot
from tloc_core.urdf import BAT_CENTRE_LINK, JOINT_NAMES, ROBOT_NAME, urdf_text

__all__ = [
    "APPLICATION_ID",
    "AXIS_COLOURS",
    "SERIES_AGGREGATION",
    "Panel",
    "PANELS",
    "time_columns",
    "log_static_scene",
    "log_states",
    "log_bat_speed",
    "path_segments",
    "log_bat_path",
    "log_commands",
    "log_disturbance",
    "log_policies",
    "log_goals",
    "log_outcomes",
    "log_statuses",
    "log_throws",
    "log_observations",
    "log_estimates",
    "log_goal_revisions",
    "log_impacts",
    "blueprint",
    "add_sink_arguments",
    "check_sink_arguments",
    "open_sinks",
    "has_display",
    "rerun_command",
]

APPLICATION_ID: Final = "tloc"

AXIS_COLOURS: Final = np.array([[31, 119, 180], [44, 160, 44], [214, 39, 40]], dtype=np.uint8)
"""Axis 1 blue, 2 green, 3 red (matplotlib's tab: colours, as in nodes.report)."""
AXIS_NAMES: Final = ("axis 1", "axis 2", "axis 3")
AXIS_KEY: Final = "1 blue 2 green 3 red"
SERIES_AGGREGATION: Final = rr.components.AggregationPolicy.MinMax
"""Zoomed out, Rerun merges the samples under one pixel: MinMax keeps the extremes (Average would hide peaks)."""
PATH_COLOUR: Final = (255, 140, 0)
FORECAST_COLOUR: Final = (0, 200, 255)
GOAL_COLOUR: Final = (220, 0, 220)
REACHED_COLOUR: Final = (255, 255, 255)
SPEED_COLOUR: Final = (255, 140, 0)
BALL_COLOUR: Final = (255, 255, 0)
MEASURED_COLOUR: Final = (190, 190, 190)
PREDICTION_COLOUR: Final = (0, 230, 120)
AFTER_HIT_COLOUR: Final = (255, 70, 70)
TARGET_COLOUR: Final = (255, 200, 0)
MEASURED_RADIUS_M: Final = 0.015  # readable from the ball game's eye, 7 m away
PREDICTION_STEP_S: Final = 0.01  # the predicted flight is drawn with a point per 10 ms
UNPLAYABLE_PREDICTION_S: Final = 1.0  # without an intercept, the prediction is drawn this far ahead
TIMING_STYLE: Final = {  # distinct colour and marker per part of the optimiser's wall time, the view names them
    "total_ms": ((230, 230, 230), "Circle", "white"),
    "dp_ms": ((31, 119, 180), "Plus", "blue"),
    "forecast_ms": ((255, 127, 14), "Square", "orange"),
    "linearise_ms": ((148, 103, 189), "Diamond", "purple"),
    "discretise_ms": ((44, 160, 44), "Cross", "green"),
}
ROBOT_ENTITY: Final = "world/robot"
FRAME_PREFIX: Final = "doggy/"  # the URDF's link frames are doggy/base, doggy/hip, …
JOINTS_ENTITY: Final = "world/robot/joints"
JOINT_AXIS_LENGTH_M: Final = 0.35
VELOCITY_ARROW_S: Final = 0.1  # the desired velocity is drawn as the displacement over 0.1 s
LABEL_ABOVE_M: Final = 0.3  # the goal's label sits this far above the goal: clear of the 0.2 m bat sphere
PATH_SAMPLE_TICKS: Final = 5  # the bat path keeps one point per 5 ms: smooth enough, small enough
PATH_ROW_TICKS: Final = 10  # a new path segment every 10 ms
PATH_RADIUS_M: Final = 0.004
FORECAST_RADIUS_M: Final = 0.002
BEAD_RADIUS_M: Final = 0.007  # wider than the path: beads show where forecast and path coincide
BEAD_TICKS: Final = 20  # sparse enough to read as beads, not a tube, at 1-2 m/s
ROBOT_EYE: Final = ((1.0, -0.85, 2.0), (0.0, 0.0, 1.55))  # (eye position, look target) [m]
BALL_GAME_EYE: Final = ((2.0, -6.5, 3.5), (2.2, 0.0, 1.4))  # beside the throws, which fly along +x


@dataclass(frozen=True)
class Panel:
    """One time-series panel: entity ``plots/<key>``, and which columns of State.x it shows (None: u).

    Titles spell time derivatives as d/dt: Rerun's font draws no combining dot (q̇ shows as q). The
    titles are short: three plots share a row.
    """

    key: str
    title: str
    columns: slice | None

    @property
    def path(self) -> str:
        return f"plots/{self.key}"


PANELS: Final = (
    Panel("q", "q [rad]", slice(0, 3)),
    Panel("qd", "dq/dt [rad/s]", slice(3, 6)),
    Panel("u", "u [N m]", None),
    Panel("theta", "θ [rad]", slice(6, 9)),
    Panel("thetad", "dθ/dt [rad/s]", slice(9, 12)),
)
"""In the blueprint's order: joint positions, velocities and torque above, motor positions and velocities below."""


def time_columns(tick: np.ndarray, sim_time_ns: np.ndarray) -> list[rr.TimeColumn]:
    """The two timelines for rows at ``tick`` (sequence) and ``sim_time_ns`` (duration, exact ns)."""
    return [
        rr.TimeColumn("tick", sequence=np.asarray(tick, dtype=np.int64)),
        rr.TimeColumn("sim_time", duration=np.asarray(sim_time_ns, dtype=np.int64).astype("timedelta64[ns]")),
    ]


def _ticks_ns(ticks: Sequence[int] | np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    ticks = np.asarray(ticks, dtype=np.int64)
    return ticks, ticks * TICK_NS


def _at_ns(sim_time_ns: Sequence[int] | np.ndarray) -> list[rr.TimeColumn]:
    """Timelines for rows at sim times [ns]: the tick is the one that starts at or before each."""
    ns = np.asarray(sim_time_ns, dtype=np.int64)
    return time_columns(ns // TICK_NS, ns)


def _colours(colour: Sequence[int], n: int) -> np.ndarray:
    return np.tile(np.asarray(colour, dtype=np.uint8), (n, 1))


# ------------------------------------------------------------------ static


@functools.lru_cache(maxsize=4)
def _urdf_tree(text: str) -> rr.urdf.UrdfTree:
    """Rerun's URDF model of a URDF document (its loader reads files only; primitives need none after)."""
    with tempfile.TemporaryDirectory() as folder:
        path = Path(folder) / "doggy.urdf"
        path.write_text(text, encoding="utf-8")
        return rr.urdf.UrdfTree.from_file_path(path, ROBOT_ENTITY, frame_prefix=FRAME_PREFIX,
                                               static_transform_entity_path=f"{ROBOT_ENTITY}/tf_static")


def robot_tree(robot: Robot) -> rr.urdf.UrdfTree:
    """The robot's URDF (tloc_core.urdf) as Rerun's URDF model, entities under ``world/robot``."""
    return _urdf_tree(urdf_text(robot))


def log_static_scene(rec: rr.RecordingStream, robot: Robot) -> None:
    """The parts that never move, and the series' names, colours and aggregation."""
    rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    tree = robot_tree(robot)
    tree.log_to_recording(rec)
    # The URDF's frames form their own tree: hang its root link on world/robot's implicit frame.
    rec.log(f"{ROBOT_ENTITY}/{ROBOT_NAME}", rr.Transform3D(
        parent_frame=f"tf#/{ROBOT_ENTITY}", child_frame=FRAME_PREFIX + tree.root_link().name), static=True)
    # See-through: the bat path and the forecast run inside the sphere.
    [bat] = tree.get_visual_geometry_paths(BAT_CENTRE_LINK)
    rec.log(bat, rr.Ellipsoids3D.from_fields(fill_mode=rr.components.FillMode.TransparentFillMajorWireframe),
            static=True)
    _log_series_styles(rec)


def _log_series_styles(rec: rr.RecordingStream) -> None:
    for panel in PANELS:
        rec.log(panel.path, rr.SeriesLines(colors=AXIS_COLOURS, names=AXIS_NAMES,
                                           aggregation_policy=SERIES_AGGREGATION), static=True)
    rec.log("plots/u/disturbance", rr.SeriesLines(colors=AXIS_COLOURS // 2 + 127, widths=1.0,
                                                  names=[f"τ_dist {i}" for i in (1, 2, 3)],
                                                  aggregation_policy=SERIES_AGGREGATION,
                                                  interpolation_mode="StepAfter"), static=True)
    rec.log("plots/bat_speed", rr.SeriesLines(colors=SPEED_COLOUR, names="|v|", aggregation_policy=SERIES_AGGREGATION),
            static=True)
    rec.log("plots/bat_speed/goal", rr.SeriesPoints(colors=GOAL_COLOUR, names="desired |v| at T", markers="Diamond",
                                                    marker_sizes=5.0), static=True)
    colours, markers, _ = zip(*(TIMING_STYLE[name] for name in TIMING_FIELDS), strict=True)
    rec.log("plots/optimiser", rr.SeriesPoints(names=[name.removesuffix("_ms") for name in TIMING_FIELDS],
                                               colors=colours, markers=markers, marker_sizes=3.0), static=True)


# ------------------------------------------------------------------ states


def log_states(rec: rr.RecordingStream, robot: Robot, tick: np.ndarray, sim_time_ns: np.ndarray,
               x: np.ndarray) -> None:
    """q, q̇, θ, θ̇ series and the robot's pose for States at ``tick`` (n,), ``sim_time_ns`` (n,) [ns].

    ``x`` (n, 12) is (q, q̇, θ, θ̇) [rad, rad/s].
    """
    if len(tick) == 0:
        return
    index = time_columns(tick, sim_time_ns)
    for panel in PANELS:
        if panel.columns is not None:
            rec.send_columns(panel.path, indexes=index, columns=rr.Scalars.columns(scalars=x[:, panel.columns]))
    q = x[:, 0:3]
    n = len(q)
    for joint in robot_tree(robot).joints():
        if joint.name in JOINT_NAMES:  # not the fixed bat_centre joint, which the static scene holds
            angle = q[:, JOINT_NAMES.index(joint.name)]
            # One entity per joint: each holds one child frame, whatever a latest-at query picks.
            rec.send_columns(f"{JOINTS_ENTITY}/{joint.name}", indexes=index,
                             columns=joint.compute_transform_columns(angle, clamp=False))
    pivot = np.broadcast_to(robot.pivot_m, (n, 3))
    axes = JOINT_AXIS_LENGTH_M * joint_axes(q)  # (n, 3 joints, 3)
    rec.send_columns("world/robot/joint_axes", indexes=index, columns=rr.Arrows3D.columns(
        vectors=axes.reshape(-1, 3), origins=np.repeat(pivot, 3, axis=0),
        colors=np.tile(AXIS_COLOURS, (n, 1))).partition(np.full(n, 3)))


def log_bat_speed(rec: rr.RecordingStream, tick: np.ndarray, sim_time_ns: np.ndarray,
                  bat_velocity_mps: np.ndarray) -> None:
    """|v| of the bat centre (n,) [m/s] from its velocity (n, 3) [m/s] at ``tick`` (n,), ``sim_time_ns`` (n,)."""
    if len(tick):
        rec.send_columns("plots/bat_speed", indexes=time_columns(tick, sim_time_ns),
                         columns=rr.Scalars.columns(scalars=np.linalg.norm(bat_velocity_mps, axis=1)))


def path_segments(tick: np.ndarray, sim_time_ns: np.ndarray, bat_position_m: np.ndarray, *,
                  start_m: np.ndarray | None = None,
                  every_ticks: int = PATH_ROW_TICKS) -> tuple[np.ndarray, np.ndarray, list[np.ndarray]]:
    """The bat path cut into segments, one per ``every_ticks`` ticks: (row ticks, row times [ns], segments (k, 3) [m]).

    A segment holds the points sampled every PATH_SAMPLE_TICKS after the previous
    row up to its row, and its row's own point; it starts with the previous
    segment's last point (the first with ``start_m``, the end of an earlier
    call's path, if given, else with the first State), so that the segments
    join without a gap. The last State always ends a segment. States (n,) in
    tick order; ``bat_position_m`` (n, 3).
    """
    if len(tick) == 0:
        return tick, sim_time_ns, []
    rows = np.union1d(np.flatnonzero(tick % every_ticks == 0), [len(tick) - 1])
    kept = (tick % PATH_SAMPLE_TICKS == 0)
    kept[rows] = True
    kept[0] |= start_m is None  # a path starts at its first State, whatever its tick
    segments, previous = [], start_m
    begin = 0
    for row in rows:
        points = bat_position_m[begin:row + 1][kept[begin:row + 1]]
        if previous is not None:
            points = np.vstack([previous, points])
        segments.append(points)
        previous, begin = bat_position_m[row], row + 1
    return tick[rows], sim_time_ns[rows], segments


def log_bat_path(rec: rr.RecordingStream, tick: np.ndarray, sim_time_ns: np.ndarray,
                 segments: list[np.ndarray]) -> None:
    """One path segment (k, 3) [m] per row (see :func:`path_segments`)."""
    if segments:
        rec.send_columns("world/bat_path", indexes=time_columns(tick, sim_time_ns),
                         columns=rr.LineStrips3D.columns(strips=segments, radii=np.full(len(segments), PATH_RADIUS_M),
                                                         colors=_colours(PATH_COLOUR, len(segments))))


# ---------------------------------------------------------------- commands


def log_commands(rec: rr.RecordingStream, tick: np.ndarray, u: np.ndarray) -> None:
    """Commanded torque u (n, 3) [N m] at ``tick`` (n,)."""
    if len(tick):
        rec.send_columns("plots/u", indexes=time_columns(*_ticks_ns(tick)), columns=rr.Scalars.columns(scalars=u))


def log_disturbance(rec: rr.RecordingStream, tick: np.ndarray, torque: np.ndarray) -> None:
    """Disturbance torque (n, 3) [N m] acting from each ``tick`` (n,), drawn in the u panel."""
    if len(tick):
        rec.send_columns("plots/u/disturbance", indexes=time_columns(*_ticks_ns(tick)),
                         columns=rr.Scalars.columns(scalars=torque))


# --------------------------------------------------------------- optimiser


def log_policies(rec: rr.RecordingStream, robot: Robot, schedules: Iterable[msg.GainSchedule]) -> None:
    """Each policy at its first tick: its forecast bat path, its timings, and a new segment of the update lane.

    Acknowledgements (N = 0) change nothing.
    """
    policies = [s for s in schedules if s.horizon > 0]
    if not policies:
        return
    n = len(policies)
    index = time_columns(*_ticks_ns([s.first_tick for s in policies]))
    strips = [f_kin(robot, s.forecast[:, 0:3]) for s in policies]
    rec.send_columns("world/forecast", indexes=index, columns=rr.LineStrips3D.columns(
        strips=strips, radii=np.full(n, FORECAST_RADIUS_M), colors=_colours(FORECAST_COLOUR, n)))
    beads = [strip[::BEAD_TICKS] for strip in strips]
    rec.send_columns("world/forecast/beads", indexes=index, columns=rr.Points3D.columns(
        positions=np.concatenate(beads), radii=np.full(sum(map(len, beads)), BEAD_RADIUS_M),
        colors=_colours(FORECAST_COLOUR, sum(map(len, beads)))).partition([len(b) for b in beads]))
    timing = np.array([[getattr(s.timing, name) for name in TIMING_FIELDS] for s in policies])
    rec.send_columns("plots/optimiser", indexes=index, columns=rr.Scalars.columns(scalars=timing))
    rec.send_columns("events/updates", indexes=index,
                     columns=rr.StateChange.columns(state=[f"policy {s.id}" for s in policies]))


# -------------------------------------------------------------------- goals


def log_goals(rec: rr.RecordingStream, goals: Iterable[msg.Goal]) -> None:
    """Each goal, shown from the previous goal's time T (the first from 0) until the next one takes over.

    In 3D: the goal, its velocity arrow and its label above it; on the lane
    ``events/aim``: which goal is aimed at and its T, ending at the last T.
    """
    goals = sorted(goals, key=lambda g: (g.hit_time_ns, g.id))
    if not goals:
        return
    n = len(goals)
    shown_from_ns = np.array([0] + [g.hit_time_ns for g in goals[:-1]], dtype=np.int64)
    index = _at_ns(shown_from_ns)
    positions = np.array([g.position for g in goals])
    labels = [f"goal {g.id}, T = {g.hit_time_ns * 1e-9:.3f} s" for g in goals]
    rec.send_columns("world/goal", indexes=index, columns=rr.Points3D.columns(
        positions=positions, radii=np.full(n, 0.02), colors=_colours(GOAL_COLOUR, n)))
    rec.send_columns("world/goal/velocity", indexes=index, columns=rr.Arrows3D.columns(
        origins=positions, vectors=VELOCITY_ARROW_S * np.array([g.velocity for g in goals]),
        radii=np.full(n, 0.008), colors=_colours(GOAL_COLOUR, n)))
    rec.send_columns("world/goal/label", indexes=index, columns=rr.Points3D.columns(
        positions=positions + [0.0, 0.0, LABEL_ABOVE_M], radii=np.full(n, 0.004), colors=_colours(GOAL_COLOUR, n),
        labels=labels, show_labels=np.full(n, True)))
    # The lane ends at the last T: a null state leaves a gap after it.
    rec.send_columns("events/aim", indexes=_at_ns([*shown_from_ns, goals[-1].hit_time_ns]),
                     columns=rr.StateChange.columns(state=pa.array([*labels, None], pa.utf8())))


def log_outcomes(rec: rr.RecordingStream, outcomes: Iterable[GoalOutcome]) -> None:
    """The reached errors at each goal's T: on the lane ``events/reached``, and as the label of the bat
    centre at T (``world/reached``, the label below it: the goal's is above); the desired speed at T in the
    bat speed plot. Goals without a State at T are left out."""
    reached = [o for o in outcomes if o.reached]
    if not reached:
        return
    n = len(reached)
    index = _at_ns([o.goal.hit_time_ns for o in reached])
    texts = [outcome_text(o) for o in reached]
    # On the lane, which starts where goal N's aim ends, the errors come first: a segment is narrow.
    lane = [f"{error_text(o)}, goal {o.goal.id}" for o in reached]
    rec.send_columns("events/reached", indexes=index, columns=rr.StateChange.columns(state=lane))
    positions = np.array([o.reached_position_m for o in reached])
    rec.send_columns("world/reached", indexes=index, columns=rr.Points3D.columns(
        positions=positions, radii=np.full(n, 0.012), colors=_colours(REACHED_COLOUR, n)))
    rec.send_columns("world/reached/label", indexes=index, columns=rr.Points3D.columns(
        positions=positions - [0.0, 0.0, LABEL_ABOVE_M], radii=np.full(n, 0.004),
        colors=_colours(REACHED_COLOUR, n), labels=texts, show_labels=np.full(n, True)))
    rec.send_columns("plots/bat_speed/goal", indexes=index, columns=rr.Scalars.columns(
        scalars=[float(np.linalg.norm(o.goal.velocity)) for o in reached]))


# --------------------------------------------------------------- ball game


def log_throws(rec: rr.RecordingStream, throws: Iterable[msg.Throw]) -> None:
    """Each throw's target, shown from its release time, labelled with its ball id."""
    throws = sorted(throws, key=lambda t: t.release_time_ns)
    if not throws:
        return
    n = len(throws)
    rec.send_columns("world/target", indexes=_at_ns([t.release_time_ns for t in throws]), columns=rr.Points3D.columns(
        positions=np.array([t.target for t in throws]), radii=np.full(n, 0.05), colors=_colours(TARGET_COLOUR, n),
        labels=[f"target of ball {t.ball_id}" for t in throws], show_labels=np.full(n, True)))


def log_observations(rec: rr.RecordingStream, ball: Ball, frames: Iterable[msg.BallObservation]) -> None:
    """The camera frames that measured the ball: each measured centre as a point (``ball/measured``), and the
    ball, drawn at its radius, at the latest one (``ball``)."""
    seen = [f for f in frames if f.seen]
    if not seen:
        return
    n = len(seen)
    index = _at_ns([f.sim_time_ns for f in seen])
    positions = np.array([f.position for f in seen])
    rec.send_columns("world/ball", indexes=index, columns=rr.Points3D.columns(
        positions=positions, radii=np.full(n, ball.radius_m), colors=_colours(BALL_COLOUR, n)))
    rec.send_columns("world/ball/measured", indexes=index, columns=rr.Points3D.columns(
        positions=positions, radii=np.full(n, MEASURED_RADIUS_M), colors=_colours(MEASURED_COLOUR, n)))


def predicted_path(ball: Ball, estimate: msg.BallEstimate) -> np.ndarray:
    """The tracker's predicted flight from its state at the frame's tick, (K, 3) [m]: a point every 10 ms up to
    its intercept's T (the last point at T), or 1 s ahead without one; it stops at the ground."""
    start_ns = estimate.tick * TICK_NS
    span_s = max(0.0, (estimate.hit_time_ns - start_ns) * 1e-9) if estimate.playable else UNPLAYABLE_PREDICTION_S
    steps = max(1, int(np.ceil(span_s / PREDICTION_STEP_S)))
    path = flight_path(ball, estimate.state, span_s / steps, steps)[:, :3]
    above = path[:, 2] >= ball.landing_height_m
    return path[: int(np.argmin(above)) if not above.all() else len(path)]


def log_estimates(rec: rr.RecordingStream, ball: Ball, estimates: Iterable[msg.BallEstimate]) -> None:
    """Per tracked frame: the predicted flight (``ball/prediction``); per playable one, the intercept, the bat
    position at T (``ball/intercept``; unlabelled: the hit goal's label, on it, has its T)."""
    tracked = [e for e in estimates if e.state is not None]
    if tracked:
        n = len(tracked)
        rec.send_columns("world/ball/prediction", indexes=_at_ns([e.tick * TICK_NS for e in tracked]),
                         columns=rr.LineStrips3D.columns(strips=[predicted_path(ball, e) for e in tracked],
                                                         radii=np.full(n, FORECAST_RADIUS_M),
                                                         colors=_colours(PREDICTION_COLOUR, n)))
    playable = [e for e in tracked if e.playable]
    if playable:
        n = len(playable)
        rec.send_columns("world/ball/intercept", indexes=_at_ns([e.tick * TICK_NS for e in playable]),
                         columns=rr.Points3D.columns(
                             positions=np.array([e.hit_position for e in playable]), radii=np.full(n, 0.015),
                             colors=_colours(PREDICTION_COLOUR, n)))


def log_goal_revisions(rec: rr.RecordingStream, sent: Iterable[tuple[int, msg.Goal]]) -> None:
    """Each revision of a hit goal from the frame tick that sent it: (tick, Goal) pairs. The goal, its velocity
    arrow and a label with its revision and T (``hit_goal``, ``hit_goal/velocity``)."""
    sent = sorted(sent, key=lambda pair: (pair[0], pair[1].id, pair[1].revision))
    if not sent:
        return
    n = len(sent)
    index = time_columns(*_ticks_ns([tick for tick, _ in sent]))
    goals = [g for _, g in sent]
    positions = np.array([g.position for g in goals])
    rec.send_columns("world/hit_goal", indexes=index, columns=rr.Points3D.columns(
        positions=positions, radii=np.full(n, 0.02), colors=_colours(GOAL_COLOUR, n),
        labels=[f"goal {g.id} rev {g.revision}, T = {g.hit_time_ns * 1e-9:.3f} s" for g in goals]))
    rec.send_columns("world/hit_goal/velocity", indexes=index, columns=rr.Arrows3D.columns(
        origins=positions, vectors=VELOCITY_ARROW_S * np.array([g.velocity for g in goals]),
        radii=np.full(n, 0.008), colors=_colours(GOAL_COLOUR, n)))


def log_impacts(rec: rr.RecordingStream, ball: Ball, impacts: Iterable[msg.Impact],
                targets_m: dict[int, np.ndarray]) -> None:
    """From each hit's contact time: the ball's flight after it to the ground (``ball/after_hit``) and where it
    lands (``ball/landing``), labelled with the flight's closest distance to the ball's target
    (``targets_m``, by ball id; unlabelled without)."""
    impacts = sorted(impacts, key=lambda m: m.contact_time_ns)
    if not impacts:
        return
    n = len(impacts)
    index = _at_ns([m.contact_time_ns for m in impacts])
    paths = [flight_after_impact(ball, m) for m in impacts]
    rec.send_columns("world/ball/after_hit", indexes=index, columns=rr.LineStrips3D.columns(
        strips=paths, radii=np.full(n, PATH_RADIUS_M), colors=_colours(AFTER_HIT_COLOUR, n)))
    labels = [f"ball {m.ball_id} lands {closest_approach_m(path, targets_m[m.ball_id]) * 100:.1f} cm from its "
              "target" if m.ball_id in targets_m else f"ball {m.ball_id} lands" for m, path in zip(impacts, paths, strict=True)]
    rec.send_columns("world/ball/landing", indexes=index, columns=rr.Points3D.columns(
        positions=np.array([path[-1] for path in paths]), radii=np.full(n, 0.03),
        colors=_colours(AFTER_HIT_COLOUR, n), labels=labels, show_labels=np.full(n, True)))


# ------------------------------------------------------------------- status


def log_statuses(rec: rr.RecordingStream, statuses: Iterable[msg.Status], latest: dict[str, msg.Status]) -> None:
    """Status messages as text lines on ``status/<node>``, at their sim time, and after each, on
    ``status_board``, the latest Status of every node so far (``latest``, by node, updated here).

    The board is a text document: a node's counters wrap instead of running off a log row.
    """
    items = sorted(statuses, key=lambda s: s.sim_time_ns)
    by_node: dict[str, list[msg.Status]] = {}
    boards = []
    for s in items:
        by_node.setdefault(s.node, []).append(s)
        latest[s.node] = s
        boards.append(_status_board(latest))
    for node, mine in by_node.items():
        text = [_status_text(s) for s in mine]
        level = ["ERROR" if s.state == msg.NodeState.FAILED else "WARN" if s.last_error else "INFO" for s in mine]
        rec.send_columns(f"status/{node}", indexes=_at_ns([s.sim_time_ns for s in mine]),
                         columns=rr.TextLog.columns(text=text, level=level))
    if items:
        rec.send_columns("status_board", indexes=_at_ns([s.sim_time_ns for s in items]),
                         columns=rr.TextDocument.columns(text=boards, media_type=np.full(len(boards), "text/markdown")))


def _status_board(latest: dict[str, msg.Status]) -> str:
    """Markdown: one paragraph per node, its name and state in bold, from its latest Status."""
    return "\n\n".join(f"**{s.node} {s.state.name}**{_status_details(s)}" for _, s in sorted(latest.items()))


def _status_text(s: msg.Status) -> str:
    return f"{s.node} {s.state.name}{_status_details(s)}"


def _status_details(s: msg.Status) -> str:
    counters = ", ".join(f"{k} {v}" for k, v in sorted(s.counters.items()))
    error = f"; last error: {s.last_error}" if s.last_error else ""
    return f": {counters}{error}"


# ---------------------------------------------------------------- blueprint


def _cursor_history() -> list[rrb.VisibleTimeRange]:
    """Everything up to the time cursor, on both timelines."""
    return [rrb.VisibleTimeRange("sim_time", start=rrb.TimeRangeBoundary.infinite(),
                                 end=rrb.TimeRangeBoundary.cursor_relative(nanos=0)),
            rrb.VisibleTimeRange("tick", start=rrb.TimeRangeBoundary.infinite(),
                                 end=rrb.TimeRangeBoundary.cursor_relative(seq=0))]


def _series_view(origin: str, name: str) -> rrb.TimeSeriesView:
    """A time series without a legend (it would cover data; the name says the colours), its time axis linked."""
    return rrb.TimeSeriesView(origin=origin, name=name, plot_legend=rrb.PlotLegend(visible=False),
                              axis_x=rrb.TimeAxis(link=rrb.components.LinkAxis.LinkToGlobal))


def _scene_view(ball_game: bool) -> rrb.Spatial3DView:
    # The URDF's collision sphere is the visual one again, opaque: not drawn.
    eye = BALL_GAME_EYE if ball_game else ROBOT_EYE
    return rrb.Spatial3DView(
        origin="world", name="Doggy: bat path orange, forecast cyan, goal magenta, reached white; ball yellow, "
                             "measured grey, predicted green, after the hit red, target gold",
        contents=["+ $origin/**", f"- /{ROBOT_ENTITY}/{ROBOT_NAME}/collision_geometries/**"],
        # The path's segments and the measured ball centres up to the cursor.
        overrides={"world/bat_path": _cursor_history(), "world/ball/measured": _cursor_history()},
        eye_controls=rrb.EyeControls3D(kind=rrb.Eye3DKind.Orbital, position=eye[0], look_target=eye[1],
                                       eye_up=(0.0, 0.0, 1.0)))


def blueprint(*, ball_game: bool = False) -> rrb.Blueprint:
    """The 3D view over optimiser time and node status on the left; on the right the event lanes (updates,
    goals, errors at T) over the paper's time series and the bat speed, three plots per row; sim_time selected.

    ``ball_game``: the 3D view's eye stands back so that thrower, robot and targets are all in view (the
    ball flies about 6 m); else it is close to the robot.

    Two rows of plots leave each enough height for y-axis labels every 1 rad/s
    on a batting run (Rerun labels powers of ten only); the event lanes share
    the plots' time axis, so that an update or a T lines up with the data below.
    """
    plots = [_series_view(p.path, f"{p.title} · {AXIS_KEY}" + (", pale τ_dist" if p.key == "u" else ""))
             for p in PANELS]
    plots.append(_series_view("plots/bat_speed", "bat speed [m/s] · magenta: desired at T"))
    events = rrb.StateTimelineView(origin="events", name="updates, goals aimed at, errors at T",
                                   time_view=rrb.TimeAxis(link=rrb.components.LinkAxis.LinkToGlobal))
    optimiser = _series_view("plots/optimiser", "optimiser wall time [ms]: " + ", ".join(
        f"{name.removesuffix('_ms')} {colour_name}" for name, (_, _, colour_name) in TIMING_STYLE.items()))
    # No entity path column: the body starts with the node's name.
    history = rrb.TextLogView(origin="status", name="status history", columns=rrb.archetypes.TextLogColumns(
        timeline_columns=[rrb.encodings.TimelineColumn("sim_time")],
        text_log_columns=[rrb.encodings.TextLogColumn("LogLevel"), rrb.encodings.TextLogColumn("Body")]))
    board = rrb.TextDocumentView(origin="status_board", name="node status at the cursor")
    status = rrb.Tabs(board, history, active_tab=0)
    left = rrb.Vertical(_scene_view(ball_game), optimiser, status, row_shares=[4, 1.5, 1.5])
    right = rrb.Vertical(events, rrb.Grid(*plots, grid_columns=3), row_shares=[1.4, 6])  # room for three lanes
    return rrb.Blueprint(
        rrb.Horizontal(left, right, column_shares=[2, 3]),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        rrb.TimePanel(timeline="sim_time", state="collapsed"),  # collapsed: the play bar only, more room for plots
    )


# -------------------------------------------------------------------- sinks


def rerun_command() -> str:
    """How to start the Rerun viewer here: ``rerun`` on PATH, else the one installed next to this interpreter."""
    if shutil.which("rerun"):
        return "rerun"
    beside = Path(sys.executable).with_name("rerun")  # the venv's bin/, not on PATH unless activated
    return str(beside) if beside.exists() else "rerun"


def has_display() -> bool:
    """Whether a native viewer window could open here (X11 or Wayland)."""
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def add_sink_arguments(parser: argparse.ArgumentParser) -> None:
    group = parser.add_argument_group("where the Rerun data goes (--save with --spawn or --serve)")
    group.add_argument("--save", type=Path, metavar="OUT.rrd", help="write an .rrd file")
    viewer = group.add_mutually_exclusive_group()  # both would want --grpc-port
    viewer.add_argument("--spawn", action="store_true", help="start a native Rerun viewer and stream to it")
    viewer.add_argument("--serve", action="store_true",
                        help="host a gRPC server (and a web viewer on --web-port) that viewers connect to")
    group.add_argument("--grpc-port", type=int, default=9876, help="port for --spawn/--serve (default: %(default)s)")
    group.add_argument("--bind", default="127.0.0.1",
                       help="address --serve listens on; 0.0.0.0 for other hosts (default: %(default)s)")
    group.add_argument("--web-port", type=int, default=9090, help="web viewer port for --serve (default: %(default)s)")


def check_sink_arguments(parser: argparse.ArgumentParser, args: argparse.Namespace) -> None:
    """Refuse --spawn without a display: the native viewer would die at once, and the data with it."""
    if args.spawn and not has_display():
        parser.error("--spawn needs a display (DISPLAY or WAYLAND_DISPLAY); use --save FILE.rrd or --serve")


def open_sinks(rec: rr.RecordingStream, args: argparse.Namespace, default_save: Path, *,
               ball_game: bool = False) -> list[str]:
    """Attach the sinks the command line asks for, with the blueprint (``blueprint(ball_game=…)``); return
    what to tell the user.

    Without --save/--spawn/--serve: spawn a viewer where a display exists, else save to ``default_save``.
    """
    save, spawn = args.save, args.spawn
    if not (save or spawn or args.serve):
        spawn = has_display()
        save = None if spawn else default_save
    sinks: list[rr.FileSink | rr.GrpcSink | rr.GrpcServerSink] = []
    notes = []
    if save:
        save.parent.mkdir(parents=True, exist_ok=True)
        sinks.append(rr.FileSink(save))
        notes.append(f"writing {save}; open it with: {rerun_command()} {save}")
    if spawn:
        rr.spawn(port=args.grpc_port, connect=False, executable_path=shutil.which(rerun_command()), recording=rec)
        sinks.append(rr.GrpcSink(f"rerun+http://127.0.0.1:{args.grpc_port}/proxy"))
        notes.append(f"streaming to a Rerun viewer on port {args.grpc_port}")
    server = rr.GrpcServerSink(bind_ip=args.bind, port=args.grpc_port) if args.serve else None
    if server is not None:
        sinks.append(server)
        notes.append(f"serving: {rerun_command()} {server.uri}  "
                     f"(web viewer: http://localhost:{args.web_port}/?url={server.uri})")
    rec.set_sinks(*sinks, default_blueprint=blueprint(ball_game=ball_game))
    if server is not None:
        rr.serve_web_viewer(web_port=args.web_port, open_browser=False, connect_to=server.uri)
    return notes
