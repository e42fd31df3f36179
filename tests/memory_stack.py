"""The stack's node step functions wired together on the in-memory transport.

Messages go through encode/decode exactly as on Zenoh; only processes and
timing are gone. A round-robin loop delivers every queued message until the
plant reaches its end tick, so tests exercise the node logic deterministically.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from nodes import firmware as F
from nodes import goal as G
from nodes import optimiser as O
from nodes import plant as P
from nodes import tracker as T
from nodes.bus.transport import MemoryBus, MemoryTransport, PeerAlive
from nodes.run.scenarios import Scenario, plant_for
from tloc_core.optimiser import Optimiser, OptimiserSettings


@dataclass
class MemoryStack:
    scenario: Scenario
    latency_ticks: int = 0
    settings: OptimiserSettings | None = None
    bus: MemoryBus = field(default_factory=MemoryBus)
    states_at: dict[int, np.ndarray] = field(default_factory=dict)  # x at the goal ticks
    trajectory: dict[int, np.ndarray] = field(default_factory=dict)  # x at every tick

    def __post_init__(self) -> None:
        sc, params = self.scenario, self.scenario.params
        self.tp = self.bus.endpoint("plant", ("command", "disturbance", "clock", "status", "throw"))
        self.tf = self.bus.endpoint("firmware", ("state", "gains", "status"))
        self.to = self.bus.endpoint("optimiser", ("update_state", "goal", "status", "ball", "impact"))
        self.tg = self.bus.endpoint("goal", ("status",))
        robot, plant = plant_for(sc)
        self.plant = P.PlantState(robot=robot, plant=plant, dt_ns=params.timing.firmware_period_ns,
                                  end_tick=sc.end_tick, header=self.tp.header,
                                  game=P.ball_game(sc, plant) if sc.ball_game else None)
        self.firmware = F.FirmwareState(lockstep=True, latency_ticks=self.latency_ticks,
                                        update_period_ticks=params.timing.ticks_per_update, header=self.tf.header)
        self.optimiser = O.OptimiserNodeState(
            optimiser=Optimiser(params.robot, params.timing, settings=self.settings), timing=params.timing,
            latency_ticks=self.latency_ticks, lockstep=True, header=self.to.header, await_tracker=sc.ball_game)
        self.goal = G.GoalState(scenario=sc, header=self.tg.header)
        self.nodes: list[tuple[MemoryTransport, object, object]] = [
            (self.tp, P.step, self.plant), (self.tf, F.step, self.firmware),
            (self.to, O.step, self.optimiser), (self.tg, G.step, self.goal),
        ]
        announced = [(self.tp, P.status(self.plant)), (self.tf, F.status(self.firmware)),
                     (self.to, O.status(self.optimiser))]
        peers = ["plant", "firmware", "optimiser"]
        if sc.ball_game:
            self.tt = self.bus.endpoint("tracker", ("throw", "camera", "gains", "status"))
            self.tracker = T.make_state(lockstep=True, latency_ticks=self.latency_ticks, header=self.tt.header,
                                        camera=sc.camera)
            self.nodes.append((self.tt, T.step, self.tracker))
            announced.append((self.tt, T.status(self.tracker)))
            peers.append("tracker")
        # Each node announces itself with a Status, as nodes.bus.node.serve does.
        for transport, output in announced:
            transport.publish(*output)
        # Liveliness: the firmware watches the optimiser, the goal node watches everyone.
        for transport, node_step, state in self.nodes:
            if transport.node in ("firmware", "goal"):
                for peer in peers:
                    self._handle(transport, node_step, state, PeerAlive(peer))

    @staticmethod
    def _handle(transport, node_step, state, event) -> None:
        _, outputs = node_step(state, event)
        for topic, message in outputs:
            transport.publish(topic, message)

    def run(self, max_rounds: int = 10_000_000) -> MemoryStack:
        goal_ticks = set(self.scenario.goal_ticks())
        for _ in range(max_rounds):
            if self.plant.done:
                return self
            progressed = False
            for transport, node_step, state in self.nodes:
                while (event := transport.receive(0)) is not None:
                    progressed = True
                    self._handle(transport, node_step, state, event)
                self.trajectory[self.plant.tick] = self.plant.x.copy()
                if self.plant.tick in goal_ticks:
                    self.states_at[self.plant.tick] = self.plant.x.copy()
            if not progressed:
                raise RuntimeError(f"stalled at tick {self.plant.tick} (firmware waiting: {self.firmware.waiting is not None})")
        raise RuntimeError("did not finish")
