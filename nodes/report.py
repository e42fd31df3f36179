"""Figures like the paper's Figures 6-10 and a Markdown summary from a tloc MCAP recording.

    python -m nodes.report recordings/run.mcap                # -> recordings/run-report/
    python -m nodes.report run.mcap --out /tmp/report

Writes into the output directory:

* ``states_and_torque.png``: joint angles q, joint velocities q̇, motor angles
  θ, motor velocities θ̇ and commanded torque u over time (Figure 6);
* ``joints_and_torque.png``: q, q̇ and u (Figures 7-10);
* in a ball game, ``goal_refinements.png``: each hit goal's revisions over the
  time of the camera frame that sent them, p and v per axis and T (against
  the last revision's T);
* in a ball game, ``ball_path.png``: from the side (x, z) and from above (x, y),
  the measured ball centres, the ball's flight after the hit, its landing point
  and the target;
* ``summary.md``: desired against reached p and v at each goal time T, the
  errors, in a ball game the catch table (per throw: hit, contact time,
  planned T, revisions, landing error, landing point, peak torque), peak
  torque per axis, optimiser timing (median and maximum of the total and of
  each part), overruns, and messages per topic.

Axis 1 blue, 2 green, 3 red; the disturbance torque dashed in the u panel.
The update times (each new policy) are short grey ticks along each panel's
top edge, so that they mark without covering the data; each goal's T is a
pink line through every panel, its id above the first, and a table under
the panels gives each goal's T and the errors |Δp|, |Δv| reached at T. Exit codes: 0 done; 2 bad
command line, missing file or not an MCAP recording.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Final

import matplotlib

matplotlib.use("Agg")  # files only: no display needed

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from nodes.logs.recording import (  # noqa: E402
    TICK_NS,
    TIMING_FIELDS,
    CatchRow,
    Recording,
    RecordingError,
    catch_rows,
    goal_outcomes,
    load_printing_warnings,
)

EXIT_OK, EXIT_USAGE = 0, 2

AXIS_COLOURS: Final = ("tab:blue", "tab:green", "tab:red")  # the paper: axis 1 blue, 2 green, 3 red
UPDATE_COLOUR: Final = "0.45"
UPDATE_TICK: Final = 0.06  # update ticks reach this fraction of the panel's height down from its top
GOAL_COLOUR: Final = "tab:pink"

# (title, y label, which data): "x" slices of State.x, or "u" for the command.
QUANTITIES: Final = {
    "q": ("joint angles", "q [rad]", slice(0, 3)),
    "qd": ("joint velocities", r"$\dot{q}$ [rad/s]", slice(3, 6)),
    "theta": ("motor angles", "θ [rad]", slice(6, 9)),
    "thetad": ("motor velocities", r"$\dot{\theta}$ [rad/s]", slice(9, 12)),
    "u": ("commanded torque", "u [N m]", None),
}
FIGURES: Final = {
    "states_and_torque.png": ("q", "qd", "theta", "thetad", "u"),
    "joints_and_torque.png": ("q", "qd", "u"),
}


# ------------------------------------------------------------------ figures


def _series(rec: Recording, key: str) -> tuple[np.ndarray, np.ndarray]:
    """(time [s], values (n, 3)) of one quantity."""
    columns = QUANTITIES[key][2]
    if columns is None:
        return rec.command_sim_time_ns * 1e-9, rec.u
    return rec.sim_time_s, rec.x[:, columns]


def _plot_panel(ax: plt.Axes, rec: Recording, key: str) -> None:
    title, label, _ = QUANTITIES[key]
    t, values = _series(rec, key)
    for axis in range(3):
        ax.plot(t, values[:, axis], color=AXIS_COLOURS[axis], linewidth=1.2, label=f"axis {axis + 1}")
    if key == "u" and rec.disturbances:
        torque = rec.disturbance_at(rec.command_sim_time_ns)
        for axis in np.flatnonzero(np.any(torque != 0, axis=0)):
            ax.step(t, torque[:, axis], where="post", color=AXIS_COLOURS[axis], linestyle="--", linewidth=1.0,
                    label=f"τ_dist {axis + 1}")
    _mark_times(ax, rec)
    ax.set_ylabel(f"{title}\n{label}", fontsize=8)  # no title above: the goal ids sit there
    ax.grid(True, linewidth=0.3)


def _mark_times(ax: plt.Axes, rec: Recording) -> None:
    """Update times as ticks down from the top edge, goal times T as lines through the panel."""
    top = ax.get_xaxis_transform()  # x in data, y in axes fractions: the ticks keep their length at any y-range
    ax.vlines(rec.update_ticks * TICK_NS * 1e-9, 1.0 - UPDATE_TICK, 1.0, transform=top, colors=UPDATE_COLOUR,
              linewidth=0.8, zorder=3)
    for goal in rec.goals:
        ax.axvline(goal.hit_time_ns * 1e-9, color=GOAL_COLOUR, linewidth=1.0, zorder=1)


def _label_goals(ax: plt.Axes, rec: Recording) -> None:
    """Each goal's id above the panel, at its line (the table under the panels has its T and errors)."""
    for goal in rec.goals:
        ax.text(goal.hit_time_ns * 1e-9, 1.0, str(goal.id), transform=ax.get_xaxis_transform(), ha="center",
                va="bottom", fontsize=7, color=GOAL_COLOUR)


def _outcome_table(ax: plt.Axes, rec: Recording) -> None:
    """A table under the panels: per goal, T [s] and the errors reached at T, |Δp| [mm] and |Δv| [mm/s]."""
    outcomes = goal_outcomes(rec)
    ax.axis("off")
    if not outcomes:
        return
    cells = [[f"{o.goal.hit_time_ns * 1e-9:.3f}" for o in outcomes],
             [f"{o.position_error_m * 1e3:.2f}" if o.reached else "–" for o in outcomes],
             [f"{o.velocity_error_mps * 1e3:.2f}" if o.reached else "–" for o in outcomes]]
    table = ax.table(cellText=cells, colLabels=[f"goal {o.goal.id}" for o in outcomes],
                     rowLabels=["T [s]", "|Δp| at T [mm]", "|Δv| at T [mm/s]"], loc="center", cellLoc="center")
    table.auto_set_font_size(False)
    table.set_fontsize(7)
    for (row, _), cell in table.get_celld().items():
        cell.set_linewidth(0.3)
        if row == 0:
            cell.get_text().set_color(GOAL_COLOUR)


def figure(rec: Recording, keys: Sequence[str]) -> plt.Figure:
    """One column of panels over sim time [s] (series, update ticks, goal times) over a table of the errors at T."""
    fig, axes = plt.subplots(len(keys) + 1, 1, figsize=(7.5, 1.9 * len(keys) + 1.5), squeeze=False,
                             gridspec_kw={"height_ratios": [1.0] * len(keys) + [0.45]}, layout="constrained")
    panels = axes[:-1, 0]
    for ax, key in zip(panels, keys, strict=True):
        ax.sharex(panels[0])
        _plot_panel(ax, rec, key)
    for ax in panels[:-1]:
        ax.tick_params(labelbottom=False)
    _label_goals(panels[0], rec)
    _outcome_table(axes[-1, 0], rec)
    # Legends outside the data: to the right of the first panel and of the u panel.
    for i in {0} | ({list(keys).index("u")} if "u" in keys else set()):
        panels[i].legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=7, borderaxespad=0)
    panels[-1].set_xlabel("t [s]   (grey ticks at the top: update times; pink lines: goal times T)")
    fig.suptitle(_title(rec), fontsize=10)
    return fig


def plot_figure(rec: Recording, keys: Sequence[str], path: Path) -> Path:
    """:func:`figure` written as a PNG; returns ``path``."""
    return _save(figure(rec, keys), path)


def refinements_figure(rows: Sequence[CatchRow]) -> plt.Figure:
    """Each hit goal's revisions against the time of the frame that sent them [s]: p [m] and v [m/s] per axis
    (axis colours; one line per throw) and T, as its offset from the throw's last T [ms]. The values are the
    tracker's intercept (BallEstimate)."""
    fig, axes = plt.subplots(3, 1, figsize=(7.5, 6.5), sharex=True, layout="constrained")
    for row in rows:
        if not row.revisions:
            continue
        t = np.array([e.tick * TICK_NS for e in row.revisions]) * 1e-9
        p = np.array([e.hit_position for e in row.revisions])
        v = np.array([e.hit_velocity for e in row.revisions])
        for axis in range(3):
            label = f"axis {axis + 1}" if row is rows[0] else None
            axes[0].plot(t, p[:, axis], ".-", color=AXIS_COLOURS[axis], linewidth=1.0, markersize=3, label=label)
            axes[1].plot(t, v[:, axis], ".-", color=AXIS_COLOURS[axis], linewidth=1.0, markersize=3)
        T_ms = (np.array([e.hit_time_ns for e in row.revisions]) - row.revisions[-1].hit_time_ns) * 1e-6
        axes[2].plot(t, T_ms, ".-", color="k", linewidth=1.0, markersize=3)
        axes[2].annotate(f"ball {row.throw.ball_id}: last T = {row.planned_T_s:.3f} s", (t[0], T_ms[0]), fontsize=7,
                         xytext=(0, 4), textcoords="offset points")
    for ax, label in zip(axes, ("goal p [m]", "goal v [m/s]", "T − last T [ms]"), strict=True):
        ax.set_ylabel(label, fontsize=8)
        ax.grid(True, linewidth=0.3)
    axes[0].legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=7, borderaxespad=0)
    axes[-1].set_xlabel("time of the camera frame that sent the revision [s]")
    fig.suptitle("hit goal refinements: one point per revision", fontsize=10)
    return fig


def ball_path_figure(rec: Recording, rows: Sequence[CatchRow]) -> plt.Figure:
    """The ball from the side (x, z) and from above (x, y) [m]: measured centres (grey), the flight after the
    hit (red) to its landing point (red cross), each target (gold star), the bat centre's path (orange)."""
    fig, axes = plt.subplots(1, 2, figsize=(10.0, 4.5), layout="constrained")
    seen = np.array([f.position for f in rec.observations if f.seen]).reshape(-1, 3)
    for ax, (i, j), name in zip(axes, ((0, 2), (0, 1)), ("side", "top"), strict=True):
        ax.plot(rec.bat_position_m[:, i], rec.bat_position_m[:, j], color="tab:orange", linewidth=0.8,
                label="bat centre")
        ax.plot(seen[:, i], seen[:, j], ".", color="0.55", markersize=3, label="measured ball")
        for row in rows:
            first = row is rows[0]
            ax.plot(*row.throw.target[[i, j]], "*", color="gold", markeredgecolor="k", markersize=12,
                    label="target" if first else None)
            if row.hit:
                path = row.path_after_m
                ax.plot(path[:, i], path[:, j], color="tab:red", linewidth=1.2,
                        label="flight after the hit" if first else None)
                ax.plot(*row.landing_point_m[[i, j]], "x", color="tab:red", markersize=9,
                        label="landing point" if first else None)
        ax.set_xlabel("x [m]")
        ax.set_ylabel(("z" if name == "side" else "y") + " [m]")
        ax.set_title(f"from the {name}", fontsize=9)
        ax.set_aspect("equal", adjustable="datalim")
        ax.grid(True, linewidth=0.3)
    axes[1].legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=7, borderaxespad=0)
    fig.suptitle(f"the ball: {_title(rec)}", fontsize=10)
    return fig


def _save(fig: plt.Figure, path: Path) -> Path:
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _title(rec: Recording) -> str:
    scenario = rec.run.get("scenario")
    return f"tloc: scenario {scenario} ({rec.path.name})" if scenario else f"tloc: {rec.path.name}"


# ------------------------------------------------------------------ summary


def _vector(v: np.ndarray, scale: float, digits: int) -> str:
    return "(" + ", ".join(f"{value * scale:.{digits}f}" for value in v) + ")"


def goals_table(rec: Recording) -> list[str]:
    """Markdown rows: desired vs reached p [mm] and v [m/s] at each goal's T, and the errors."""
    lines = ["| goal | T [s] | desired p [mm] | reached p [mm] | \\|Δp\\| [mm] | desired v [m/s] | reached v [m/s] "
             "| \\|Δv\\| [m/s] |", "|---:|---:|---|---|---:|---|---|---:|"]
    for o in goal_outcomes(rec):
        g = o.goal
        head = f"| {g.id} | {g.hit_time_ns * 1e-9:.3f} | {_vector(g.position, 1e3, 1)} |"
        if not o.reached:
            lines.append(f"{head} not reached: no State at T | – | {_vector(g.velocity, 1, 3)} | – | – |")
            continue
        lines.append(f"{head} {_vector(o.reached_position_m, 1e3, 2)} | {o.position_error_m * 1e3:.3f} | "
                     f"{_vector(g.velocity, 1, 3)} | {_vector(o.reached_velocity_mps, 1, 4)} | "
                     f"{o.velocity_error_mps:.5f} |")
    return lines


def _optional(value: float | None, scale: float, digits: int) -> str:
    return "–" if value is None else f"{value * scale:.{digits}f}"


def catch_table(rows: Sequence[CatchRow]) -> list[str]:
    """Markdown rows: per throw, hit, contact time, the last revision's T, revisions, landing error, landing
    point and peak torque per axis."""
    lines = ["| ball | hit | contact [s] | planned T [s] | revisions | landing error [mm] | landing point [m] "
             "| peak torque [N m] |", "|---:|---|---:|---:|---:|---:|---|---|"]
    for r in rows:
        landing = "–" if r.landing_point_m is None else _vector(r.landing_point_m, 1, 3)
        lines.append(f"| {r.throw.ball_id} | {'yes' if r.hit else 'no'} | {_optional(r.contact_time_s, 1, 4)} | "
                     f"{_optional(r.planned_T_s, 1, 4)} | {len(r.revisions)} | "
                     f"{_optional(r.landing_error_m, 1e3, 1)} | {landing} | {_vector(r.peak_torque_nm, 1, 2)} |")
    return lines


def peak_torque(rec: Recording) -> np.ndarray:
    """max |u| per axis over all recorded commands, (3,) [N m] (zeros without commands)."""
    return np.max(np.abs(rec.u), axis=0) if rec.u.size else np.zeros(3)


def timing_table(rec: Recording) -> list[str]:
    """Markdown rows: median and maximum optimiser wall time of each part and the total [ms]."""
    timing = rec.timing_ms
    lines = [f"{timing.shape[0]} updates with a policy.", "", "| part | median [ms] | max [ms] |", "|---|---:|---:|"]
    if timing.size:
        for name, column in zip(TIMING_FIELDS, timing.T, strict=True):
            lines.append(f"| {name.removesuffix('_ms')} | {np.median(column):.3f} | {column.max():.3f} |")
    return lines


def counts_table(rec: Recording) -> list[str]:
    lines = ["| topic | messages | failed to decode |", "|---|---:|---:|"]
    for c in rec.counts.values():
        note = " (rejected by the recorder; not decoded)" if c.rejected_channel else ""
        lines.append(f"| `{c.topic}`{note} | {c.messages} | {c.invalid} |")
    return lines


def summary_markdown(rec: Recording) -> str:
    """The whole summary.md."""
    lines = [f"# {_title(rec)}", ""]
    if rec.run:
        lines += [", ".join(f"{k}: {v}" for k, v in sorted(rec.run.items()) if "\n" not in v), ""]  # not the TOML
    lines += [f"{rec.tick.size} states, {rec.command_tick.size} commands, "
              f"{'truncated file' if rec.truncated else 'complete file'}.", ""]
    lines += [f"- warning: {w}" for w in rec.warnings] + ([""] if rec.warnings else [])
    lines += ["## Goals: desired against reached at T", "", *goals_table(rec), ""]
    if rec.throws:
        lines += ["## Catch: per throw", "", *catch_table(catch_rows(rec)), ""]
    peak = peak_torque(rec)
    lines += ["## Peak torque", "", "| axis 1 [N m] | axis 2 [N m] | axis 3 [N m] |", "|---:|---:|---:|",
              "| " + " | ".join(f"{value:.2f}" for value in peak) + " |", ""]
    lines += ["## Optimiser timing", "", *timing_table(rec), ""]
    overruns = rec.overruns
    lines += ["Overruns (Status counter `overruns`): "
              + (", ".join(f"{node} {n}" for node, n in overruns.items()) if overruns else "no Status reports one"), ""]
    lines += ["## Messages per topic", "", *counts_table(rec), ""]
    return "\n".join(lines)


# -------------------------------------------------------------------- main


def write_report(rec: Recording, out: Path) -> list[Path]:
    """Every figure and summary.md into ``out``; returns the files written."""
    out.mkdir(parents=True, exist_ok=True)
    written = [plot_figure(rec, keys, out / name) for name, keys in FIGURES.items()]
    if rec.throws:
        rows = catch_rows(rec)
        written += [_save(refinements_figure(rows), out / "goal_refinements.png"),
                    _save(ball_path_figure(rec, rows), out / "ball_path.png")]
    summary = out / "summary.md"
    summary.write_text(summary_markdown(rec), encoding="utf-8")
    return [*written, summary]


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="python -m nodes.report", description=__doc__.split("\n\n")[0])
    parser.add_argument("recording", type=Path, metavar="FILE.mcap", help="a tloc MCAP recording")
    parser.add_argument("--out", type=Path, metavar="DIR", help="output directory (default: FILE-report next to FILE)")
    return parser.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    try:
        rec = load_printing_warnings(args.recording)
    except RecordingError as error:
        print(f"error: {error}", file=sys.stderr)
        return EXIT_USAGE
    out = args.out or args.recording.with_name(f"{args.recording.stem}-report")
    for path in write_report(rec, out):
        print(path)
    return EXIT_OK


if __name__ == "__main__":
    raise SystemExit(main())
