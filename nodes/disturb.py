"""Inject a disturbance torque into a running stack.

    python -m nodes.disturb --torque 10 0 2 --at 0.054 [--until 0.2] --connect tcp/127.0.0.1:7447 --run-id ID

Publishes one Disturbance on tloc/<robot>/disturbance and waits until the
plant acknowledges it on Status (its counter ``disturbances_from.<publisher>``).
Each process publishes as ``disturb-<random hex>``: the plant tells a re-send
(same publisher and sequence, applied once) from another injector's disturbance.
The torque is added to u on the plant's motor equation while
at <= t < until (sim time); a start already in the past acts from the
plant's next tick. launch.py prints the endpoint to connect to and the run id.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import secrets
import time

import numpy as np

from nodes.bus.node import POSITIVE, check_finite_vector, node_parser, setup_logging
from nodes.bus.transport import BusConfig, Received, ZenohTransport, bus_config_from_args
from nodes.run.config import RunConfigError, fetch_run_config
from protocol import messages as msg
from protocol.messages import ProtocolError
from tloc_core.params import default_parameters

log = logging.getLogger("tloc.disturb")


MAX_TIME_S = 1e6
"""Latest --at/--until accepted [s of sim time]: 11 days, far past any run, and well inside the
protocol's int64 ns (9.2e9 s)."""


def disturbance(torque: list[float], at_s: float, until_s: float | None, header: msg.Header,
                *, max_torque_nm: float) -> msg.Disturbance:
    """The message, or a ValueError saying what was wrong with the input."""
    torque_nm = check_finite_vector(np.asarray(torque, dtype=float), 3, "--torque")
    if np.any(np.abs(torque_nm) > max_torque_nm):
        raise ValueError(f"--torque: expected at most {max_torque_nm:g} N m per axis (robot.max_disturbance_nm), "
                         f"got {torque_nm.tolist()}")
    if not (math.isfinite(at_s) and 0 <= at_s <= MAX_TIME_S):
        raise ValueError(f"--at: expected a time in [0, {MAX_TIME_S:g}] s, got {at_s}")
    if until_s is not None and not (math.isfinite(until_s) and at_s < until_s <= MAX_TIME_S):
        raise ValueError(f"--until: expected a time after --at = {at_s} s and at most {MAX_TIME_S:g} s, got {until_s}")
    try:
        return msg.Disturbance(header=header, torque=torque_nm, start_ns=round(at_s * 1e9),
                               end_ns=None if until_s is None else round(until_s * 1e9))
    except ProtocolError as error:
        raise ValueError(str(error)) from None


def _bus_of_the_run(args) -> BusConfig:
    """The bus, on the run of ``--run-id``, or else of the run configuration launch serves on the bus (so that
    ``--connect ENDPOINT`` is all an injector on another host needs)."""
    bus = bus_config_from_args(args)
    if args.run_id:
        return bus
    config = fetch_run_config(bus, args.robot, args.config_timeout_s)
    log.info("injecting into run %d of robot %r", config.run_id, config.robot)
    return dataclasses.replace(bus, robot=config.robot, run_id=config.run_id)


def main(argv: list[str] | None = None) -> int:
    parser = node_parser("python -m nodes.disturb", __doc__.split("\n\n")[0])
    parser.add_argument("--torque", type=float, nargs=3, required=True, metavar=("T1", "T2", "T3"),
                        help="torque per axis, added to u on the motor side [N m]")
    parser.add_argument("--at", type=float, default=0.0, metavar="SECONDS", help="sim time it starts [s] (default: 0 = now)")
    parser.add_argument("--until", type=float, metavar="SECONDS", help="sim time it ends [s] (default: never)")
    parser.add_argument("--timeout-s", type=POSITIVE, default=10.0, help="wait this long for the plant's acknowledgement")
    parser.add_argument("--config-timeout-s", type=POSITIVE, default=10.0,
                        help="without --run-id: wait this long for the running stack's run configuration (default: %(default)s)")
    args = parser.parse_args(argv)
    name = f"disturb-{secrets.token_hex(8)}"
    try:
        # Checked before the session opens: a mistake costs no Zenoh start-up and leaves nothing behind.
        message = disturbance(args.torque, args.at, args.until, msg.Header(robot=args.robot, publisher=name, sequence=0),
                              max_torque_nm=default_parameters().robot.max_disturbance_nm)
    except ValueError as error:
        parser.error(str(error))
    setup_logging("disturb", args.log_level)
    try:
        bus = _bus_of_the_run(args)
    except RunConfigError as error:
        parser.exit(1, f"{parser.prog}: error: {error}\n")
    # A client of the peer it connects to, not one more peer of the run (see fetch_run_config).
    transport = ZenohTransport(dataclasses.replace(bus, client=bool(bus.connect)), name, subscribe=("status",))
    acknowledged = f"disturbances_from.{name}"
    try:
        message = dataclasses.replace(message, header=transport.header("disturbance"))
        seen = False
        deadline = time.monotonic() + args.timeout_s
        sent_at = -math.inf
        while time.monotonic() < deadline:
            event = transport.receive(0.1)
            if isinstance(event, Received) and event.message.node == "plant":
                if event.message.counters.get(acknowledged, 0):
                    log.info("plant acknowledged the disturbance at sim time %.3f s", event.message.sim_time_ns * 1e-9)
                    return 0
                seen = True
            if seen and time.monotonic() - sent_at > 2.0:
                transport.publish("disturbance", message)  # once the plant is seen; again if unacknowledged
                sent_at = time.monotonic()
        log.error("no acknowledgement from a plant of robot %r within %.0f s: is the stack running, and is --connect right?",
                  args.robot, args.timeout_s)
        return 1
    finally:
        transport.close()


if __name__ == "__main__":
    raise SystemExit(main())
