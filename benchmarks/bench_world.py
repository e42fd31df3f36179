"""Median time of one 1 ms world step (robot + ball) in each situation, against plant_step alone.

    python benchmarks/bench_world.py [--repeat 200] [--json FILE]

Situations (the reference ball, the robot upright at rest, u held):
    no ball        the path every run without a ball takes
    ball far       a ball in flight 4 m away
    ball near      a ball 2 cm from the bat sphere, approaching at 10 m/s (the screen rejects it)
    grazing        a ball passing 0.5 mm from the bat sphere inside the step (within the screen's
                   1.25 mm: the cubic-Hermite minimum and one trial integration show it misses)
    contact        the ball touches the bat in mid-step (root finding, impact, rest of the step)
Each situation repeats the same step from the same state; one timing is a batch of 100 calls, and
the situations' batches take turns.
Numba kernels are warmed up first, so compilation is not timed.
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import json
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from tloc_core.ball import default_ball_world, flight_step  # noqa: E402
from tloc_core.params import default_parameters  # noqa: E402
from tloc_core.plant import Plant, plant_step  # noqa: E402
from tloc_core.world import BallPhase, World, WorldState, contact_gap_m, world_step  # noqa: E402

from _machine import argument_parser, count, machine  # noqa: E402

DT = 1e-3
BATCH = 100


def medians_us(calls: dict[str, Callable[[], object]], repeat: int) -> dict[str, float]:
    """Median over ``repeat`` batches of the time of one call [µs], for each call.

    The batches of the calls take turns, so a busy neighbour on the shared host slows all of them alike
    and the ratios stay comparable.
    """
    times: dict[str, list[float]] = {name: [] for name in calls}
    for call in calls.values():
        call()
    for _ in range(repeat):
        for name, call in calls.items():
            t0 = time.perf_counter()
            for _ in range(BATCH):
                call()
            times[name].append((time.perf_counter() - t0) * 1e6 / BATCH)
    return {name: float(np.median(values)) for name, values in times.items()}


def situations(world: World) -> dict[str, WorldState]:
    """The world at the start of the timed step in each situation."""
    x = np.zeros(12)
    bat = np.array([0.0, 0.0, 1.9])
    reach = world.reach_m
    v = np.array([-10.0, 0.0, 0.0])
    up = np.array([0.0, 0.0, 1.0])

    def flying(s: np.ndarray) -> WorldState:
        return WorldState(x=x, ball_state=s, ball_id=1, phase=BallPhase.FLYING)

    return {
        "no ball": WorldState(x=x),
        "ball far": flying(np.array([4.0, 0.5, 1.6, -8.0, -1.0, 3.0])),
        "ball near": flying(np.concatenate([bat + np.array([reach + 0.02, 0.0, 0.0]), v])),
        # closest to the bat sphere (0.5 mm) half-way through the step
        "grazing": flying(np.concatenate([bat + (reach + 5e-4) * up - v * DT / 2, v])),
        "contact": flying(np.concatenate([bat + np.array([reach * 0.8, 0.0, reach * 0.6]) - v * DT / 2, v])),
    }


def main(argv: list[str] | None = None) -> int:
    parser = argument_parser(__doc__.split("\n\n")[0])
    parser.add_argument("--repeat", type=count(), default=200, help="timed batches of 100 steps per situation (default: %(default)s)")
    parser.add_argument("--json", type=Path, metavar="FILE", help="write the medians as JSON")
    args = parser.parse_args(argv)
    params = default_parameters()
    ball_world = default_ball_world()
    plant = Plant.from_robot(params.robot)
    world = World(robot=params.robot, plant=plant, ball=ball_world.ball, contact=ball_world.contact)
    u = np.zeros(3)
    states = situations(world)
    expected = {"no ball": BallPhase.NONE, "contact": BallPhase.HIT}
    for name, state in states.items():  # each situation is what it says
        after = world_step(world, state, u, None, DT, t_s=0.0)
        assert after.phase is expected.get(name, BallPhase.FLYING), (name, after.phase)
        if state.ball_state is not None and name != "contact":
            assert contact_gap_m(world, after.x, after.ball_state) > 0.0, name

    info = machine()
    print(f"machine: {info.get('cpu_model', info['processor'])}, {info['cpus']} cpus, {info['platform']}")
    print(f"numpy {info['numpy']}, scipy {info['scipy']}, numba {info['numba']}; "
          f"medians of {args.repeat} batches of {BATCH} calls")
    x, s = states["ball far"].x, states["ball far"].ball_state
    calls: dict[str, Callable[[], object]] = {
        "plant_step": lambda: plant_step(plant, x, u, None, DT),
        "flight_step": lambda: flight_step(world.ball, s, DT),
    }
    for name, state in states.items():
        calls[f"world_step {name}"] = lambda state=state: world_step(world, state, u, None, DT, t_s=0.0)
    medians = medians_us(calls, args.repeat)
    base = medians["plant_step"]
    for name, value in medians.items():
        print(f"{name:>22}: {value:8.1f} µs  ({value / base:4.2f} × plant_step)")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({"median_us": medians, "repeat": args.repeat, "batch": BATCH,
                                         "machine": info}, indent=2))
        print(f"written {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
