"""Warm start against restart on a moving goal: p, v, T refined every 50 ms, as a tracker would.

    python benchmarks/bench_refinement.py [--seeds 3] [--random-goals 8] [--latency-ms 0]
                                          [--first-T-error-ms 20] [--T-step-ms 3] [--json FILE]

Goals: experiments a, b and elasticity and seeded random reachable ones
(bat on the workspace sphere, z >= 1.3 m, tangent speed up to 5 m/s, T in
0.3 … 0.8 s). At every update tick k with k + D + 10 < T the optimiser is
given a revision: the final goal plus an error that starts at 30 mm,
0.3 m/s and ±20 ms, halves every frame and takes a random step of 3 mm,
0.03 m/s and 3 ms per axis (σ, itself halving every frame; the two T figures
are options); p is put back on
the sphere; the last revision is the final goal. Warm start: one goal id, a
higher revision each frame. Restart: a new id each frame, so every frame
starts again from the initial guess. Reported: at the final T, the bat's
distance from the final p and v, and the peak torque over the run.
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from nodes.run.scenarios import scenario  # noqa: E402
from tloc_core.experiments import random_reachable_goals  # noqa: E402
from tloc_core.optimiser import Goal, warm_up  # noqa: E402
from tloc_core.params import Parameters, default_parameters  # noqa: E402
from tloc_core.plant import Plant  # noqa: E402
from tloc_core.sim import SimResult, simulate  # noqa: E402

from _machine import argument_parser, count, machine  # noqa: E402

FIRST_ERROR = dict(p_m=0.03, v_mps=0.3)
STEP_SIGMA = dict(p_m=0.003, v_mps=0.03)
SHRINK_PER_FRAME = 0.5


def goals(params: Parameters, n_random: int, seed: int = 2014) -> list[tuple[np.ndarray, np.ndarray, float]]:
    """(p (3,) [m], v (3,) [m/s], T [s]): experiments a, b, elasticity, then n_random seeded reachable goals."""
    out = [(np.asarray(g.p_m), np.asarray(g.v_mps), g.hit_time_s)
           for g in (scenario(name).goals[0] for name in ("a", "b", "elasticity"))]
    return out + random_reachable_goals(params.robot, np.random.default_rng(seed), n_random)


def refinements(
    params: Parameters, p: np.ndarray, v: np.ndarray, T_tick: int, rng: np.random.Generator, *, restart: bool,
    latency_ticks: int = 0, first_T_error_ms: float = 20.0, T_step_ms: float = 3.0,
) -> list[tuple[int, Goal]]:
    """The (tick, Goal) events of one tracker-like run converging on (p, v, T_tick); see the module docstring."""
    robot, period = params.robot, params.timing.ticks_per_update
    ticks = list(range(0, T_tick - latency_ticks - 10, period))
    direction = rng.normal(size=(2, 3))
    dp = direction[0] / np.linalg.norm(direction[0]) * FIRST_ERROR["p_m"]
    dv = direction[1] / np.linalg.norm(direction[1]) * FIRST_ERROR["v_mps"]
    dT = first_T_error_ms * rng.choice([-1.0, 1.0])  # ticks are ms
    events = []
    for i, k in enumerate(ticks):
        if i == len(ticks) - 1:
            pk, vk, Tk = p, v, T_tick
        else:
            r = p + dp - robot.pivot_m
            pk = robot.pivot_m + robot.arm_length_m * r / np.linalg.norm(r)
            vk, Tk = v + dv, max(T_tick + int(round(dT)), k + latency_ticks + 10)
        goal_id, revision = (i + 1, 0) if restart else (1, i)
        events.append((k, Goal(p_m=pk, v_mps=vk, T_tick=Tk, goal_id=goal_id, revision=revision)))
        shrink = SHRINK_PER_FRAME ** i
        dp = SHRINK_PER_FRAME * dp + rng.normal(size=3) * STEP_SIGMA["p_m"] * shrink
        dv = SHRINK_PER_FRAME * dv + rng.normal(size=3) * STEP_SIGMA["v_mps"] * shrink
        dT = SHRINK_PER_FRAME * dT + rng.normal() * T_step_ms * shrink
    return events


def run(params: Parameters, p, v, hit_time_s: float, events, latency_ticks: int = 0) -> SimResult:
    return simulate(robot=params.robot, plant=Plant.from_robot(params.robot), timing=params.timing, p=p, v=v, hit_time_s=hit_time_s,
                    goal_events=events, latency_ticks=latency_ticks)


def compare(params: Parameters, *, seeds: int, random_goals: int, latency_ticks: int = 0, **errors: float) -> list[dict]:
    """One row per goal and seed: position error [m], velocity error [m/s], peak torque [N m], warm and restart.
    ``errors``: first_T_error_ms, T_step_ms of ``refinements``."""
    rows = []
    for g, (p, v, hit_time_s) in enumerate(goals(params, random_goals)):
        T_tick = int(round(hit_time_s / params.timing.firmware_period_s))
        for seed in range(seeds):
            row = {"goal": g, "seed": seed}
            for name, restart in (("warm", False), ("restart", True)):
                rng = np.random.default_rng(100 * g + seed)  # the same refinements for both
                events = refinements(params, p, v, T_tick, rng, restart=restart, latency_ticks=latency_ticks, **errors)
                r = run(params, p, v, hit_time_s, events, latency_ticks)
                row[name] = {"position_error_m": r.position_error, "velocity_error_mps": r.velocity_error,
                             "peak_torque_nm": float(r.peak_torque.max())}
            rows.append(row)
    return rows


def summary(rows: list[dict]) -> dict:
    """Median and max of each figure, for warm and restart."""
    out = {}
    for name in ("warm", "restart"):
        out[name] = {}
        for key in ("position_error_m", "velocity_error_mps", "peak_torque_nm"):
            values = np.array([row[name][key] for row in rows])
            out[name][key] = {"median": float(np.median(values)), "max": float(values.max())}
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argument_parser(__doc__.split("\n\n")[0])
    parser.add_argument("--seeds", type=count(), default=3, help="refinement sequences per goal (default: %(default)s)")
    parser.add_argument("--random-goals", type=count(0), default=8, help="random goals besides a, b, elasticity (default: %(default)s)")
    parser.add_argument("--latency-ms", type=int, default=0, help="optimiser latency D (default: %(default)s)")
    parser.add_argument("--first-T-error-ms", type=float, default=20.0, help="first revision's T error (default: %(default)s)")
    parser.add_argument("--T-step-ms", type=float, default=3.0, help="σ of T's first random step (default: %(default)s)")
    parser.add_argument("--json", type=Path, metavar="FILE", help="write every run and the summary as JSON")
    args = parser.parse_args(argv)
    if min(args.latency_ms, args.first_T_error_ms, args.T_step_ms) < 0:
        parser.error("latency-ms and the T errors: expected >= 0")
    params = default_parameters()
    warm_up(params.robot, params.timing)
    rows = compare(params, seeds=args.seeds, random_goals=args.random_goals, latency_ticks=args.latency_ms,
                   first_T_error_ms=args.first_T_error_ms, T_step_ms=args.T_step_ms)
    s = summary(rows)
    print(f"{len(rows)} runs, latency {args.latency_ms} ms, first T error {args.first_T_error_ms:g} ms: median (max) at the final T")
    for name in ("warm", "restart"):
        f = s[name]
        print(f"{name:8s} |Δp| {f['position_error_m']['median'] * 1e3:.3f} ({f['position_error_m']['max'] * 1e3:.3f}) mm"
              f"   |Δv| {f['velocity_error_mps']['median']:.4f} ({f['velocity_error_mps']['max']:.4f}) m/s"
              f"   peak |u| {f['peak_torque_nm']['median']:.1f} ({f['peak_torque_nm']['max']:.1f}) N m")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        settings = {key: getattr(args, key) for key in ("seeds", "random_goals", "latency_ms", "first_T_error_ms", "T_step_ms")}
        args.json.write_text(json.dumps({"runs": rows, "summary": s, "settings": settings, "machine": machine()}, indent=2))
        print(f"written {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
