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
      bat_path                the bat centre's path so far
      forecast                bat positions along the latest GainSchedule.forecast
      goal, goal/velocity     the goal aimed at, and its desired velocity as an arrow
    plots/q, qd, theta, thetad, u   per-axis time series as in the paper's Figures 6-10
    plots/<panel>/updates           the update times, as vertical lines
    plots/u/disturbance             the disturbance torque
    plots/optimiser                 optimiser wall time per update [ms]
    status/<node>                   node Status as text

Colours follow the paper: axis 1 blue, axis 2 green, axis 3 red.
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
import rerun as rr
import rerun.blueprint as rrb

from protocol import messages as msg
from tloc_core.kinematics import f_kin, joint_axes
from tloc_core.params import Robot
from tloc_core.urdf import BAT_CENTRE_LINK, JOINT_NAMES, ROBOT_NAME, urdf_text

from nodes.logs.recording import TICK_NS, TIMING_FIELDS

__all__ = [
    "APPLICATION_ID",
    "AXIS_COLOURS",
    "Panel",
    "PANELS",
    "time_columns",
    "log_static_scene",
    "log_states",
    "log_bat_path",
    "path_strips",
    "log_commands",
    "log_disturbance",
    "log_policies",
    "log_update_markers",
    "panel_ranges",
    "forecast_ranges",
    "merge_ranges",
    "log_goals",
    "log_statuses",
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
MARKER_COLOUR: Final = (128, 128, 128)
PATH_COLOUR: Final = (255, 140, 0)
FORECAST_COLOUR: Final = (0, 170, 220)
GOAL_COLOUR: Final = (220, 0, 220)
ROBOT_ENTITY: Final = "world/robot"
FRAME_PREFIX: Final = "doggy/"  # the URDF's link frames are doggy/base, doggy/hip, …
JOINTS_ENTITY: Final = "world/robot/joints"
JOINT_AXIS_LENGTH_M: Final = 0.35
VELOCITY_ARROW_S: Final = 0.1  # the desired velocity is drawn as the displacement over 0.1 s
PATH_SAMPLE_TICKS: Final = 5  # the bat path keeps one point per 5 ms: smooth enough, small enough
PATH_ROW_TICKS: Final = 10  # the file view logs the path so far every 10 ms
RANGE_MARGIN: Final = 0.05  # update lines reach 5 % beyond the data


@dataclass(frozen=True)
class Panel:
    """One time-series panel: entity ``plots/<key>``, and which columns of State.x it shows (None: u)."""

    key: str
    title: str
    columns: slice | None

    @property
    def path(self) -> str:
        return f"plots/{self.key}"


PANELS: Final = (
    Panel("q", "joint angles q [rad]", slice(0, 3)),
    Panel("qd", "joint velocities q̇ [rad/s]", slice(3, 6)),
    Panel("theta", "motor angles θ [rad]", slice(6, 9)),
    Panel("thetad", "motor velocities θ̇ [rad/s]", slice(9, 12)),
    Panel("u", "commanded torque u [N m]", None),
)

Ranges = dict[str, tuple[float, float]]
"""Panel key -> (lowest, highest) value shown [panel unit]."""


def time_columns(tick: np.ndarray, sim_time_ns: np.ndarray) -> list[rr.TimeColumn]:
    """The two timelines for rows at ``tick`` (sequence) and ``sim_time_ns`` (duration, exact ns)."""
    return [
        rr.TimeColumn("tick", sequence=np.asarray(tick, dtype=np.int64)),
        rr.TimeColumn("sim_time", duration=np.asarray(sim_time_ns, dtype=np.int64).astype("timedelta64[ns]")),
    ]


def _ticks_ns(ticks: Sequence[int] | np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    ticks = np.asarray(ticks, dtype=np.int64)
    return ticks, ticks * TICK_NS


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
    """The parts that never move, and the series' names and colours."""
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
    for panel in PANELS:
        rec.log(panel.path, rr.SeriesLines(colors=AXIS_COLOURS, names=AXIS_NAMES), static=True)
        # No aggregation: averaging neighbouring samples when zoomed out would shorten the 1 ns lines.
        rec.log(f"{panel.path}/updates", rr.SeriesLines(colors=MARKER_COLOUR, names="update", widths=1.0,
                                                        aggregation_policy="Off"), static=True)
    rec.log("plots/u/disturbance", rr.SeriesLines(colors=AXIS_COLOURS // 2 + 127, widths=1.0,
                                                  names=[f"τ_dist {i}" for i in (1, 2, 3)],
                                                  interpolation_mode="StepAfter"), static=True)
    rec.log("plots/optimiser", rr.SeriesPoints(names=list(TIMING_FIELDS), marker_sizes=2.0), static=True)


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


def path_strips(tick: np.ndarray, sim_time_ns: np.ndarray, bat_position_m: np.ndarray,
                every_ticks: int = PATH_ROW_TICKS) -> tuple[np.ndarray, np.ndarray, list[np.ndarray]]:
    """The bat path so far, every ``every_ticks`` ticks: (row ticks, row times [ns], strips (k, 3) [m]).

    Each strip holds one point per PATH_SAMPLE_TICKS up to its row, and the row's own point;
    the last State always gets a row, so that the whole path shows at the end.
    """
    if len(tick) == 0:
        return tick, sim_time_ns, []
    rows = np.union1d(np.flatnonzero(tick % every_ticks == 0), [len(tick) - 1])
    sampled = np.flatnonzero(tick % PATH_SAMPLE_TICKS == 0)
    strips = [bat_position_m[np.union1d(sampled[sampled <= i], [i])] for i in rows]
    return tick[rows], sim_time_ns[rows], strips


def log_bat_path(rec: rr.RecordingStream, tick: np.ndarray, sim_time_ns: np.ndarray,
                 strips: list[np.ndarray]) -> None:
    """One path strip (k, 3) [m] per row: latest-at shows the path up to the time cursor."""
    if strips:
        rec.send_columns("world/bat_path", indexes=time_columns(tick, sim_time_ns),
                         columns=rr.LineStrips3D.columns(strips=strips, radii=np.full(len(strips), 0.008),
                                                         colors=np.tile(PATH_COLOUR, (len(strips), 1))))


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
    """Each policy's forecast bat path and timings, at its first tick; acknowledgements (N = 0) change nothing."""
    policies = [s for s in schedules if s.horizon > 0]
    if not policies:
        return
    index = time_columns(*_ticks_ns([s.first_tick for s in policies]))
    strips = [f_kin(robot, s.forecast[:, 0:3]) for s in policies]
    rec.send_columns("world/forecast", indexes=index, columns=rr.LineStrips3D.columns(
        strips=strips, radii=np.full(len(strips), 0.006), colors=np.tile(FORECAST_COLOUR, (len(strips), 1))))
    timing = np.array([[getattr(s.timing, name) for name in TIMING_FIELDS] for s in policies])
    rec.send_columns("plots/optimiser", indexes=index, columns=rr.Scalars.columns(scalars=timing))


def log_update_markers(rec: rr.RecordingStream, ticks: Sequence[int] | np.ndarray, ranges: Ranges) -> None:
    """A vertical line in every panel that has a range, at each update tick, spanning that range.

    A time-series view has no vertical-line primitive, so each line is drawn
    as (t, low), (t + 1 ns, high), (t + 2 ns, NaN): Rerun 0.41 breaks a line
    at a NaN, so the lines are not joined. On the tick timeline all three
    rows share tick k, which draws the same line.
    """
    ticks, ns = _ticks_ns(ticks)
    if ticks.size == 0:
        return
    rows_tick = np.repeat(ticks, 3)
    rows_ns = (ns[:, None] + np.array([0, 1, 2])).ravel()
    index = time_columns(rows_tick, rows_ns)
    for panel in PANELS:
        if panel.key in ranges:
            low, high = ranges[panel.key]
            values = np.tile([low, high, np.nan], ticks.size)
            rec.send_columns(f"{panel.path}/updates", indexes=index, columns=rr.Scalars.columns(scalars=values))


def _span(values: np.ndarray) -> tuple[float, float] | None:
    finite = values[np.isfinite(values)]
    if finite.size == 0:
        return None
    low, high = float(finite.min()), float(finite.max())
    margin = RANGE_MARGIN * max(high - low, 1e-6)
    return low - margin, high + margin


def panel_ranges(x: np.ndarray, u: np.ndarray) -> Ranges:
    """Each panel's data range (with a margin) from states x (n, 12) and commands u (m, 3); empty data: no range."""
    spans = {p.key: _span(x[:, p.columns] if p.columns is not None else u) for p in PANELS}
    return {key: span for key, span in spans.items() if span is not None}


def forecast_ranges(schedule: msg.GainSchedule) -> Ranges:
    """The range a policy's forecast x* spans in each state panel (not u: x* is where the plan was
    linearised, and K̄ₙ·(x*ₙ, 1) there is not the torque the plan will command)."""
    x_star = schedule.forecast
    spans = {p.key: _span(x_star[:, p.columns]) for p in PANELS if p.columns is not None}
    return {key: span for key, span in spans.items() if span is not None}


def merge_ranges(*ranges: Ranges) -> Ranges:
    """The union of several panel ranges."""
    out: Ranges = {}
    for r in ranges:
        for key, (low, high) in r.items():
            old_low, old_high = out.get(key, (low, high))
            out[key] = (min(low, old_low), max(high, old_high))
    return out


# -------------------------------------------------------------------- goals


def log_goals(rec: rr.RecordingStream, goals: Iterable[msg.Goal]) -> None:
    """Each goal, shown from the previous goal's time T (the first from 0) until the next one takes over."""
    goals = sorted(goals, key=lambda g: (g.hit_time_ns, g.id))
    if not goals:
        return
    shown_from_ns = np.array([0] + [g.hit_time_ns for g in goals[:-1]], dtype=np.int64)
    index = time_columns(shown_from_ns // TICK_NS, shown_from_ns)
    positions = np.array([g.position for g in goals])
    labels = [f"goal {g.id}: T = {g.hit_time_ns * 1e-9:.3f} s" for g in goals]
    rec.send_columns("world/goal", indexes=index, columns=rr.Points3D.columns(
        positions=positions, radii=np.full(len(goals), 0.03), colors=np.tile(GOAL_COLOUR, (len(goals), 1)),
        labels=labels))
    rec.send_columns("world/goal/velocity", indexes=index, columns=rr.Arrows3D.columns(
        origins=positions, vectors=VELOCITY_ARROW_S * np.array([g.velocity for g in goals]),
        radii=np.full(len(goals), 0.01), colors=np.tile(GOAL_COLOUR, (len(goals), 1))))


# ------------------------------------------------------------------- status


def log_statuses(rec: rr.RecordingStream, statuses: Iterable[msg.Status]) -> None:
    """Status messages as text lines on ``status/<node>``, at their sim time."""
    by_node: dict[str, list[msg.Status]] = {}
    for s in statuses:
        by_node.setdefault(s.node, []).append(s)
    for node, items in by_node.items():
        ns = np.array([s.sim_time_ns for s in items], dtype=np.int64)
        text = [_status_text(s) for s in items]
        level = ["ERROR" if s.state == msg.NodeState.FAILED else "WARN" if s.last_error else "INFO" for s in items]
        rec.send_columns(f"status/{node}", indexes=time_columns(ns // TICK_NS, ns),
                         columns=rr.TextLog.columns(text=text, level=level))


def _status_text(s: msg.Status) -> str:
    counters = ", ".join(f"{k} {v}" for k, v in sorted(s.counters.items()))
    error = f"; last error: {s.last_error}" if s.last_error else ""
    return f"{s.node} {s.state.name}: {counters}{error}"


# ---------------------------------------------------------------- blueprint


def blueprint() -> rrb.Blueprint:
    """3D view and optimiser/status on the left, the paper's five time series on the right, sim_time selected.

    Five stacked plots leave little height: only the first shows a legend
    (axis 1/2/3 and the update lines), which holds for all of them.
    """
    series = [rrb.TimeSeriesView(origin=p.path, name=p.title, plot_legend=rrb.PlotLegend(visible=i == 0))
              for i, p in enumerate(PANELS)]
    # The URDF's collision sphere is the visual one again, opaque: not drawn.
    scene = rrb.Spatial3DView(origin="world", name="Doggy", contents=[
        "+ $origin/**", f"- /{ROBOT_ENTITY}/{ROBOT_NAME}/collision_geometries/**"], eye_controls=rrb.EyeControls3D(
        kind=rrb.Eye3DKind.Orbital, position=(1.5, -1.25, 2.0), look_target=(0.0, 0.0, 1.45), eye_up=(0.0, 0.0, 1.0)))
    left = rrb.Vertical(
        scene,
        rrb.Tabs(rrb.TimeSeriesView(origin="plots/optimiser", name="optimiser wall time per update [ms]"),
                 rrb.TextLogView(origin="status", name="node status")),
        row_shares=[3, 1],
    )
    return rrb.Blueprint(
        rrb.Horizontal(left, rrb.Vertical(*series), column_shares=[2, 3]),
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


def open_sinks(rec: rr.RecordingStream, args: argparse.Namespace, default_save: Path) -> list[str]:
    """Attach the sinks the command line asks for, with the blueprint; return what to tell the user.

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
    rec.set_sinks(*sinks, default_blueprint=blueprint())
    if server is not None:
        rr.serve_web_viewer(web_port=args.web_port, open_browser=False, connect_to=server.uri)
    return notes
