"""The result of a run: desired versus reached bat position and velocity at each goal's T, the table and the JSON."""

from __future__ import annotations

import json
import os
import platform
import sys
from pathlib import Path
from typing import Any

import numpy as np

from nodes.run.monitor import EXIT_FAILED, EXIT_OK, RunMonitor
from nodes.run.scenarios import Scenario
from nodes.run.supervise import Child
from protocol.messages import NodeState

__all__ = ["goal_results", "format_results", "report"]


def goal_results(mon: RunMonitor) -> list[dict[str, Any]]:
    out = []
    for g, tick in zip(mon.scenario.goals, mon.goal_ticks, strict=True):
        s = mon.states_at_goals.get(tick)
        row: dict[str, Any] = {"hit_time_s": g.hit_time_s, "tick": tick, "desired_position_m": list(g.p_m),
                               "desired_velocity_mps": list(g.v_mps)}
        if s is not None:
            row.update(
                reached_position_m=s.bat_position.tolist(),
                reached_velocity_mps=s.bat_velocity.tolist(),
                position_error_m=float(np.linalg.norm(s.bat_position - np.asarray(g.p_m))),
                velocity_error_mps=float(np.linalg.norm(s.bat_velocity - np.asarray(g.v_mps))),
                final_state=s.x.tolist(),
            )
        out.append(row)
    return out


def format_results(rows: list[dict[str, Any]]) -> str:
    def vec(v, scale=1.0, digits=1):
        return "(" + ", ".join(f"{x * scale:.{digits}f}" for x in v) + ")"

    lines = [f"{'goal':>4} {'T [s]':>6}  {'desired p [mm]':<24} {'reached p [mm]':<26} {'|Δp| [mm]':>9}  "
             f"{'desired v [m/s]':<22} {'reached v [m/s]':<26} {'|Δv| [m/s]':>10}"]
    for i, r in enumerate(rows, start=1):
        if "reached_position_m" not in r:
            lines.append(f"{i:>4} {r['hit_time_s']:>6.3f}  not reached: the run ended before T")
            continue
        lines.append(
            f"{i:>4} {r['hit_time_s']:>6.3f}  {vec(r['desired_position_m'], 1e3):<24} {vec(r['reached_position_m'], 1e3, 2):<26} "
            f"{r['position_error_m'] * 1e3:>9.3f}  {vec(r['desired_velocity_mps'], 1, 3):<22} "
            f"{vec(r['reached_velocity_mps'], 1, 4):<26} {r['velocity_error_mps']:>10.5f}"
        )
    return "\n".join(lines)


def _write_json(path: Path, document: dict[str, Any]) -> str | None:
    """Write the result; why it could not be written, or None. (launch checked the path before the run,
    nodes/run/arguments.py; a disk can still fill up meanwhile.)"""
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(document, indent=2))
    except OSError as error:
        return f"cannot write the result to {path}: {error.strerror or error}"
    print(f"result written to {path}")
    return None


def report(args, sc: Scenario, mon: RunMonitor, children: dict[str, Child], code: int, interrupted: bool,
            wall_s: float, run_dir: Path, recording: Path | None, rerun_file: Path | None) -> int:
    if not args.no_progress:
        print(file=sys.stderr)
    rows = goal_results(mon)
    game = None
    if mon.catch is not None:
        from nodes.experiments import format_catch, format_throw
        from nodes.run.catch import catch_result

        game = catch_result(sc, mon.catch)
        for i, r in enumerate(game["throws"], start=1):
            print(f"throw {i}: " + format_throw(r).replace("\n", "\n         "))
        print(format_catch(game["summary"]))
    if rows:
        print(format_results(rows))
    rtf = mon.rtf()
    # The commands come from the recording: from an incomplete one the peak would be a guess.
    peak = None if recording is not None and mon.recording_incomplete else mon.peak_torque
    print(("peak |u| per axis: unknown (the recording is incomplete)" if peak is None else
           f"peak |u| per axis: ({', '.join(f'{u:.1f}' for u in peak)}) N m")
          + (f"; real-time factor {rtf:.2f}" if rtf else ""))
    node_reports = {name: {"state": NodeState(s.state).name, "counters": dict(s.counters), "last_error": s.last_error}
             for name, s in sorted(mon.status.items())}
    for name, info in node_reports.items():
        # Per-topic detail (keys with a dot, e.g. the recorder's "state.bytes") stays in the JSON.
        counters = ", ".join(f"{k} {v}" for k, v in sorted(info["counters"].items()) if "." not in k)
        print(f"  {name:<9} {info['state']:<8} {counters}" + (f"  last error: {info['last_error']}" if info["last_error"] else ""))
    reached = [r for r in rows if "reached_position_m" in r]
    failures = [] if interrupted else mon.failures()
    if failures and code == EXIT_OK:
        code = EXIT_FAILED
    if args.json:
        result = {
            **(max(reached, key=lambda r: r["position_error_m"]) if reached else {}),
            "peak_torque_nm": None if peak is None else peak.tolist(),
            "goals": rows,
            "mode": sc.mode,
            "latency_ms": sc.latency_ms,
            "real_time_factor": rtf,
            "wall_s": wall_s,
            "completed": not failures and not interrupted,
            "failures": failures,
            "interrupted": interrupted,
            "nodes": node_reports,
            "exit_codes": {name: child.returncode() for name, child in children.items()},
            "failed_nodes": mon.failed,
            "rejected_by_launch": mon.rejected,
            "run_id": args.run_id,
            "launch_bus_counters": dict(mon.bus_counters),
            "foreign_status_ignored": mon.foreign_status,
            "recording": str(recording) if recording else None,
            "rerun_file": str(rerun_file) if rerun_file else None,
            "machine": {"platform": platform.platform(), "cpus": os.cpu_count()},
            **(game or {}),
        }
        if (problem := _write_json(args.json, {"experiments": {sc.name: result}})) is not None:
            failures.append(problem)
            code = EXIT_FAILED if code == EXIT_OK else code
    print(f"node logs: {run_dir}")
    if recording is not None:
        print(f"recording: {recording}  (replay: python -m nodes.replay {recording}; figures: python -m nodes.report {recording})")
    if rerun_file is not None:
        print(f"Rerun view: {rerun_file}  (open it with: rerun {rerun_file})")
    for reason in failures:
        print(f"run FAILED: {reason}")
    if code == EXIT_OK:
        print(f"run complete: {len(reached)} of {len(rows)} goals reached in {wall_s:.1f} s")
    return code
