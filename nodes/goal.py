"""The goal node: plays a scenario's goals (and scripted disturbances), then starts the clock.

    python -m nodes.goal --config FILE | --connect ENDPOINT

It waits until plant, firmware and optimiser are alive (liveliness tokens),
publishes every goal of the scenario (id 1, 2, …, T absolute) and its
disturbances, re-sends until the optimiser and the plant acknowledge them on
Status, and then publishes Clock(tick = 0), which starts the plant. Goals are
all known before tick 0, so a lockstep run is deterministic.

It then stays on the bus, idle, until stopped (launch stops it at the end of
the run; exit code 0 once it has started the run, 1 if it could not): a peer
that leaves mid-run makes every other Zenoh session update its routes, ~1 ms
on the tick CPU, and a realtime run missed a tick 0.2 s after every start
when the goal node left then.

In a ball game it is also the thrower: it publishes the scenario's throws
(``Throw``) and starts the clock only once the plant (``throws_received``)
and the tracker (``throws_known``) have them all; the hits' goals are then
the tracker's business.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from nodes.bus.node import (
    EXIT_DUPLICATE,
    POSITIVE,
    Output,
    StopRequested,
    configured,
    install_stop_handler,
    node_parser,
    setup_logging,
)
from nodes.bus.transport import DuplicateRole, Event, PeerAlive, Received, Transport
from nodes.run.scenarios import Scenario
from protocol import messages as msg
from protocol.messages import Header

log = logging.getLogger("tloc.goal")

NODE = "goal"
PEERS = ("plant", "firmware", "optimiser")


def goal_messages(sc: Scenario, header: Callable[[str], Header]) -> list[msg.Goal]:
    return [
        msg.Goal(header=header("goal"), id=i, position=np.asarray(g.p_m), velocity=np.asarray(g.v_mps),
                 hit_time_ns=round(g.hit_time_s * 1e9), q_p=g.weights.q_p, q_v=g.weights.q_v,
                 q_vib=g.weights.q_vib, r_tau=g.weights.r_tau)
        for i, g in enumerate(sc.goals, start=1)
    ]


def throw_messages(sc: Scenario, header: Callable[[str], Header]) -> list[msg.Throw]:
    return [
        msg.Throw(header=header("throw"), ball_id=t.ball_id, release_time_ns=round(t.release_time_s * 1e9),
                  release_position=t.release_m, release_velocity=t.velocity_mps, target=t.target_m)
        for t in sc.throws
    ]


def disturbance_messages(sc: Scenario, header: Callable[[str], Header]) -> list[msg.Disturbance]:
    return [
        msg.Disturbance(header=header("disturbance"), torque=np.asarray(d.torque_nm), start_ns=round(d.start_s * 1e9),
                        end_ns=None if d.end_s is None else round(d.end_s * 1e9))
        for d in sc.disturbances
    ]


@dataclass
class GoalState:
    """Progress of the scenario set-up: peers seen, acknowledgements, started."""

    scenario: Scenario
    header: Callable[[str], Header]
    alive: set[str] = field(default_factory=set)
    goals_acknowledged: bool = False
    disturbances_acknowledged: bool = False
    firmware_sees_optimiser: bool = False
    throws_acknowledged: dict[str, bool] = field(default_factory=dict)
    sent: bool = False
    started: bool = False
    outbox: list[Output] = field(default_factory=list)

    def __post_init__(self) -> None:
        # Built once: a re-send carries the same sequence numbers, so receivers can tell it is one.
        self.outbox = ([("goal", g) for g in goal_messages(self.scenario, self.header)]
                       + [("disturbance", d) for d in disturbance_messages(self.scenario, self.header)]
                       + [("throw", t) for t in throw_messages(self.scenario, self.header)])

    @property
    def peers(self) -> tuple[str, ...]:
        return (*PEERS, "tracker") if self.scenario.ball_game else PEERS

    @property
    def ready(self) -> bool:
        return self.alive >= set(self.peers)

    @property
    def acknowledged(self) -> bool:
        """Everyone has what tick 0 needs (goals, disturbances, a firmware that will wait for the optimiser),
        and hears the peers it depends on."""
        throws = not self.scenario.ball_game or (self.throws_acknowledged.get("plant", False)
                                                  and self.throws_acknowledged.get("tracker", False))
        return self.goals_acknowledged and self.disturbances_acknowledged and self.firmware_sees_optimiser and throws


def send_all(state: GoalState) -> list[Output]:
    state.sent = True
    return list(state.outbox)


def step(state: GoalState, event: Event) -> tuple[GoalState, list[Output]]:
    """Track peers and acknowledgements; send the scenario once all peers are up, start once acknowledged."""
    if isinstance(event, PeerAlive):
        state.alive.add(event.node)
        if state.ready and not state.sent:
            return state, send_all(state)
        return state, []
    if isinstance(event, Received) and event.topic == "status":
        s = event.message
        # Each acknowledgement also proves the data paths tick 0 needs: Zenoh peers reached
        # through gossip may link up after their liveliness tokens are seen.
        heard = lambda *peers: all(s.counters.get(f"heard_{p}", 0) for p in peers)  # noqa: E731
        if s.node == "optimiser":
            state.goals_acknowledged = s.counters.get("goals_known", 0) >= len(state.scenario.goals) and heard("plant")
        if s.node == "plant":
            state.disturbances_acknowledged = (
                s.counters.get("disturbances_received", 0) >= len(state.scenario.disturbances) and heard("firmware"))
        if s.node in ("plant", "tracker") and state.scenario.ball_game:
            counter = "throws_received" if s.node == "plant" else "throws_known"
            state.throws_acknowledged[s.node] = s.counters.get(counter, 0) >= len(state.scenario.throws)
        if s.node == "firmware":
            state.firmware_sees_optimiser = bool(s.counters.get("optimiser_alive", 0)) and heard("plant", "optimiser")
        if s.node == "plant" and s.state == msg.NodeState.RUNNING:
            state.started = True
        if state.acknowledged and not state.started:
            return state, [("clock", msg.Clock(header=state.header("clock"), tick=0, sim_time_ns=0))]
    return state, []


def run(state: GoalState, transport: Transport, *, timeout_s: float, resend_s: float = 1.0) -> bool:
    start = last_send = time.monotonic()
    while not state.started:
        now = time.monotonic()
        if now - start > timeout_s:
            missing = sorted(set(state.peers) - state.alive)
            log.error("scenario not started within %.0f s (missing peers: %s, goals acknowledged: %s, disturbances: %s)",
                      timeout_s, missing or "none", state.goals_acknowledged, state.disturbances_acknowledged)
            return False
        event = transport.receive(0.05)
        outputs: list[Output] = []
        if event is not None:
            state, outputs = step(state, event)
        elif state.sent and now - last_send > resend_s:
            outputs = send_all(state) if not state.acknowledged else [
                ("clock", msg.Clock(header=state.header("clock"), tick=0, sim_time_ns=0))]
        if outputs:
            last_send = now
        for topic, message in outputs:
            transport.publish(topic, message)
    log.info("scenario %s started: %d goals, %d disturbances, %d throws", state.scenario.name,
             len(state.scenario.goals), len(state.scenario.disturbances), len(state.scenario.throws))
    return True


def main(argv: list[str] | None = None) -> int:
    parser = node_parser("python -m nodes.goal", __doc__.split("\n\n")[0], run_config=True)
    parser.add_argument("--timeout-s", type=POSITIVE, default=120.0, help="give up if the stack is not up by then (default: %(default)s)")
    args = parser.parse_args(argv)
    setup_logging(NODE, args.log_level)
    from nodes.bus.transport import ZenohTransport

    config, bus = configured(parser, args)
    install_stop_handler()
    transport = ZenohTransport(bus, NODE, subscribe=("status",), watch=True)
    state = GoalState(scenario=config.scenario, header=transport.header)
    ok = False
    try:
        transport.announce()
        ok = run(state, transport, timeout_s=args.timeout_s)
        while ok:  # on the bus until stopped (module docstring)
            transport.receive(None)
    except DuplicateRole as error:
        log.error("refusing to start: %s", error)
        return EXIT_DUPLICATE
    except StopRequested as stop:
        log.info("stopped (%s)", stop)
    finally:
        transport.close()
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
