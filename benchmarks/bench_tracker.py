"""Time of one tracker frame: the filter, and the intercept with the inverse rebound.

    python benchmarks/bench_tracker.py [--throws 20] [--seed 1] [--repeat 5] [--json FILE]

For generated playable throws seen by the default camera (noise, misses),
every 50 ms frame from the release to the hit goes through ``tracker_step``
(the filter, then, once the track has a state, the inverse rebound
warm-started from the previous frame's intercept, as in the game and the
tracker node); the filter alone and the inverse rebound from scratch are
timed beside it. Each call is repeated ``--repeat`` times (they are pure) and
the median is kept, of the wall time and of the thread's CPU time (which
leaves out what a busy host takes away); the figures are medians, 95th
percentiles and maxima over the frames that produced an intercept. Numba
kernels are compiled before the timing. The target is ≤ 5 ms per frame.
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import json
import sys
import time
from functools import partial
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from tloc_core.ball import default_ball_world, flight_path  # noqa: E402
from tloc_core.camera import camera_frame  # noqa: E402
from tloc_core.dynamics import Model  # noqa: E402
from tloc_core.params import default_parameters  # noqa: E402
from tloc_core.rebound import inverse_rebound  # noqa: E402
from tloc_core.throws import random_throw  # noqa: E402
from tloc_core.tracker import TrackerState, tracker_step, tracker_update  # noqa: E402

from _machine import argument_parser, count, machine  # noqa: E402


def _timed(fn, repeat: int):
    """(result, (median wall time, median CPU time of this thread) [ms]) of ``repeat`` calls of the pure fn.

    The CPU time leaves out what the host's other processes took from this thread while it waited
    for a core; the wall time is what a frame has to fit in.
    """
    wall, cpu = [], []
    for _ in range(repeat):
        start, start_cpu = time.perf_counter(), time.thread_time()
        result = fn()
        wall.append((time.perf_counter() - start) * 1e3)
        cpu.append((time.thread_time() - start_cpu) * 1e3)
    return result, np.array([np.median(wall), np.median(cpu)])


def bench(throws: int, seed: int, repeat: int) -> dict[str, object]:
    world, robot = default_ball_world(), default_parameters().robot
    model = Model.from_robot(robot)
    rng = np.random.default_rng(seed)
    samples: dict[str, list[np.ndarray]] = {"filter": [], "rebound_cold": [], "frame": []}
    iterations: dict[str, list[int]] = {"warm": [], "cold": []}
    for ball_id in range(throws):
        draw = random_throw(rng, ball_id=ball_id, release_time_s=0.0, world=world, robot=robot, model=model)
        throw, dt = draw.throw, world.camera.frame_period_s
        frames = int(draw.intercept.T_s / dt)
        truth = flight_path(world.ball, throw.state, dt, frames)
        state = TrackerState()
        for k in range(frames + 1):
            frame = camera_frame(world.camera, truth[k, :3], time_s=k * dt, ball_id=ball_id, rng=rng)
            _, t_filter = _timed(partial(tracker_update, state.track, frame, world=world), repeat)
            (state, _, hit), t_frame = _timed(partial(tracker_step, state, frame, target_m=throw.target_m, world=world,
                                                                   robot=robot, model=model), repeat)
            if hit is None:
                continue
            cold, t_cold = _timed(partial(inverse_rebound, state.track.state, state.track.time_s, throw.target_m,
                                                          world=world, robot=robot, model=model), repeat)
            samples["filter"].append(t_filter)  # (wall, CPU) pairs
            samples["rebound_cold"].append(t_cold)
            samples["frame"].append(t_frame)
            iterations["warm"].append(hit.iterations)
            iterations["cold"].append(cold.iterations)

    def summary(values: np.ndarray) -> dict[str, float]:
        return {"p50": float(np.median(values)), "p95": float(np.percentile(values, 95)), "max": float(np.max(values))}

    stats = {clock: {name: summary(np.array(v)[:, column]) for name, v in samples.items()}
             for column, clock in enumerate(("wall", "cpu"))}
    turns = {name: {"p50": float(np.median(v)), "max": int(np.max(v))} for name, v in iterations.items()}
    return {"ms": stats, "fixed_point_turns": turns, "frames": len(samples["frame"])}


def main(argv: list[str] | None = None) -> int:
    parser = argument_parser(__doc__.split("\n\n")[0])
    parser.add_argument("--throws", type=count(), default=20, help="generated throws (default: %(default)s)")
    parser.add_argument("--seed", type=int, default=1, help="seed of the throws and the camera (default: %(default)s)")
    parser.add_argument("--repeat", type=count(), default=5, help="timed calls per frame (default: %(default)s)")
    parser.add_argument("--json", type=Path, metavar="FILE", help="write the figures as JSON")
    args = parser.parse_args(argv)
    bench(1, args.seed + 1, 1)  # warm-up: numba compilation or cache load
    info = machine()
    print(f"machine: {info.get('cpu_model', info['processor'])}, {info['cpus']} cpus, {info['platform']}")
    print(f"numpy {info['numpy']}, scipy {info['scipy']}, numba {info['numba']}")
    result = bench(args.throws, args.seed, args.repeat)
    print(f"{result['frames']} frames of {args.throws} throws, median of {args.repeat} calls each; over frames:")
    labels = {"filter": "tracker_update (the filter)", "rebound_cold": "inverse_rebound from scratch",
              "frame": "tracker_step (one frame, warm start)"}
    for clock in ("wall", "cpu"):
        print(f" {clock} time:")
        for name, label in labels.items():
            s = result["ms"][clock][name]
            print(f"  {label:<36} p50 {s['p50']:7.3f} ms   p95 {s['p95']:7.3f} ms   max {s['max']:7.3f} ms")
    turns = result["fixed_point_turns"]
    print(f"  fixed-point turns: warm p50 {turns['warm']['p50']:.0f} (max {turns['warm']['max']}), "
          f"cold p50 {turns['cold']['p50']:.0f} (max {turns['cold']['max']})")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({**result, "throws": args.throws, "seed": args.seed, "repeat": args.repeat,
                                         "machine": info}, indent=2))
        print(f"written {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
