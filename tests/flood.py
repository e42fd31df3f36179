"""A hostile publisher for tests: random bytes and well-formed messages of another run on every key of a robot.

    python tests/flood.py --robot R --listen tcp/127.0.0.1:P --rate 500 --seconds 20

Publishes, for ``--seconds`` (or until SIGTERM), ``--rate`` payloads per second on each key
(``tloc/<robot>/<topic>`` for every topic, ``status/plant`` and ``status/forged`` for status): by
turns random bytes and a well-formed message of that topic's type with a random run id (another
run's: a replay, a second stack). Prints the number published when it ends.
"""

from __future__ import annotations

import argparse
import os
import random
import signal
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import numpy as np  # noqa: E402
import zenoh  # noqa: E402

from nodes.bus.transport import BusConfig  # noqa: E402
from protocol import keys  # noqa: E402
from protocol import messages as msg  # noqa: E402


def foreign_messages(robot: str, run_id: int) -> dict[str, bytes]:
    """One well-formed message per topic, of run ``run_id``, that would drive the run if a node took it."""
    header = msg.Header(robot=robot, publisher="plant", sequence=0, run_id=run_id)
    state = msg.State(header=header, tick=0, sim_time_ns=0, x=np.ones(12), bat_position=np.zeros(3), bat_velocity=np.zeros(3))
    return {
        "state": state.encode(), "update_state": state.encode(),
        "command": msg.Command(header=header, tick=0, torque=np.full(3, 50.0), gain_schedule_id=1).encode(),
        "gains": msg.GainSchedule(header=header, id=1, first_tick=0, gains=np.ones((50, 3, 13)), forecast=np.zeros((51, 12)),
                                  goal_id=1, timing=msg.OptimiserTiming(forecast_ms=0, linearise_ms=0, discretise_ms=0,
                                                                       dp_ms=0, total_ms=0)).encode(),
        "goal": msg.Goal(header=header, id=1, position=np.array([0.0, 0.5, 1.5]), velocity=np.zeros(3),
                         hit_time_ns=100_000_000, q_p=1.0, q_v=1.0, q_vib=1.0, r_tau=1.0).encode(),
        "disturbance": msg.Disturbance(header=header, torque=np.full(3, 100.0), start_ns=0).encode(),
        "clock": msg.Clock(header=header, tick=0, sim_time_ns=0).encode(),
        "status": msg.Status(header=header, node="plant", state=msg.NodeState.RUNNING, sim_time_ns=0,
                             counters={"ticks": 99}).encode(),
        "throw": msg.Throw(header=header, ball_id=1, release_time_ns=0, release_position=np.array([4.0, 0.0, 1.5]),
                           release_velocity=np.array([-4.0, 0.0, 4.0]), target=np.array([4.0, 0.0, 1.5])).encode(),
        "camera": msg.BallObservation(header=header, tick=0, sim_time_ns=0, ball_id=1,
                                      position=np.array([4.0, 0.0, 1.5])).encode(),
        "ball": msg.BallEstimate(header=header, tick=0, ball_id=1, impacts=1).encode(),
        "impact": msg.Impact(header=header, ball_id=1, contact_time_ns=0, impulse=1.0, inverse_effective_mass=1.0,
                             **{name: np.array([1.0, 0.0, 0.0]) for name in (
                                 "normal", "ball_position", "ball_velocity_before", "ball_velocity_after",
                                 "bat_position", "bat_velocity_before", "bat_velocity_after")}).encode(),
    }


def main() -> int:
    parser = argparse.ArgumentParser()
    parser.add_argument("--robot", required=True)
    parser.add_argument("--listen", required=True)
    parser.add_argument("--rate", type=float, default=500.0, help="payloads per second on each key")
    parser.add_argument("--seconds", type=float, default=20.0)
    args = parser.parse_args()
    stop = []
    signal.signal(signal.SIGTERM, lambda *_: stop.append(1))
    rng = random.Random(os.getpid())
    session = zenoh.open(BusConfig(robot=args.robot, listen=(args.listen,), connect=()).zenoh_config())
    topics = [t for t in keys.TOPIC_MESSAGES if t != "status"]
    publishers = {f"tloc/{args.robot}/{t}": session.declare_publisher(f"tloc/{args.robot}/{t}") for t in topics}
    for node in ("plant", "forged"):
        publishers[keys.status(args.robot, node)] = session.declare_publisher(keys.status(args.robot, node))
    wellformed = foreign_messages(args.robot, rng.getrandbits(63) + 1)
    print("flooding", flush=True)
    start, sent = time.monotonic(), 0
    while not stop and (elapsed := time.monotonic() - start) < args.seconds:
        due = int(elapsed * args.rate)
        for _ in range(due - sent):
            for key, publisher in publishers.items():
                topic = keys.parse_key(key).topic
                publisher.put(rng.randbytes(rng.randrange(1, 200)) if sent % 2 else wellformed[topic])
            sent += 1
        time.sleep(0.002)
    session.close()
    print(f"published {sent * len(publishers)} payloads", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
