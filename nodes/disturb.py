"""Inject a disturbance torque into a running stack.

    python -m nodes.disturb --torque 10 0 2 --at 0.054 [--until 0.2] --connect tcp/127.0.0.1:7447 --run-id ID

Publishes one Disturbance on tloc/<robot>/disturbance and waits until the
plant acknowledges it on Status (its disturbances_received counter grows).
The torque is added to u on the plant's motor equation while
at <= t < until (sim time); a start already in the past acts from the
plant's next tick. launch.py prints the endpoint to connect to and the run id.
"""

from __future__ import annotations


import logging
import math
import time

import numpy as np

from protocol import messages as msg

from nodes.bus.node import check_finite_vector, node_parser, parse_run_node_args, setup_logging
from nodes.bus.transport import Received, ZenohTransport, bus_config_from_args

log = logging.getLogger("tloc.disturb")


def disturbance(torque: list[float], at_s: float, until_s: float | None, header: msg.Header) -> msg.Disturbance:
    """The message, or a ValueError saying what was wrong with the input."""
    torque_nm = check_finite_vector(np.asarray(torque, dtype=float), 3, "--torque")
    if not (math.isfinite(at_s) and at_s >= 0):
        raise ValueError(f"--at: expected a finite time >= 0 s, got {at_s}")
    if until_s is not None and not (math.isfinite(until_s) and until_s > at_s):
        raise ValueError(f"--until: expected a finite time after --at = {at_s} s, got {until_s}")
    return msg.Disturbance(header=header, torque=torque_nm, start_ns=round(at_s * 1e9),
                           end_ns=None if until_s is None else round(until_s * 1e9))


def main(argv: list[str] | None = None) -> int:
    parser = node_parser("python -m nodes.disturb", __doc__.split("\n\n")[0])
    parser.add_argument("--torque", type=float, nargs=3, required=True, metavar=("T1", "T2", "T3"),
                        help="torque per axis, added to u on the motor side [N m]")
    parser.add_argument("--at", type=float, default=0.0, metavar="SECONDS", help="sim time it starts [s] (default: 0 = now)")
    parser.add_argument("--until", type=float, metavar="SECONDS", help="sim time it ends [s] (default: never)")
    parser.add_argument("--timeout-s", type=float, default=10.0, help="wait this long for the plant's acknowledgement")
    args = parse_run_node_args(parser, argv)
    setup_logging("disturb", args.log_level)
    transport = ZenohTransport(bus_config_from_args(args), "disturb", subscribe=("status",))
    try:
        try:
            message = disturbance(args.torque, args.at, args.until, transport.header("disturbance"))
        except ValueError as error:
            parser.error(str(error))
        seen: int | None = None
        deadline = time.monotonic() + args.timeout_s
        sent_at = -math.inf
        while time.monotonic() < deadline:
            event = transport.receive(0.1)
            if isinstance(event, Received) and event.message.node == "plant":
                count = event.message.counters.get("disturbances_received", 0)
                if seen is not None and count > seen:
                    log.info("plant acknowledged the disturbance at sim time %.3f s", event.message.sim_time_ns * 1e-9)
                    return 0
                if seen is None:
                    seen = count
            if seen is not None and time.monotonic() - sent_at > 2.0:
                transport.publish("disturbance", message)  # once the plant is seen; again if unacknowledged
                sent_at = time.monotonic()
        log.error("no acknowledgement from a plant of robot %r within %.0f s: is the stack running, and is --connect right?",
                  args.robot, args.timeout_s)
        return 1
    finally:
        transport.close()


if __name__ == "__main__":
    raise SystemExit(main())
