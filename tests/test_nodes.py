"""Node logic through the in-memory transport: no sessions, real encode/decode."""

import dataclasses
import logging
import os
import threading
import time

import numpy as np
import pytest

from nodes import firmware as F
from nodes import optimiser as O
from nodes import plant as P
from nodes.bus.node import StopRequested
from nodes.bus.transport import MemoryBus, PeerAlive, PeerLost, Received, Rejected
from nodes.experiments import run_experiment
from nodes.run.placement import TICK_PRIORITY, tick_priority
from nodes.run.scenarios import plant_for, scenario
from protocol import keys
from protocol import messages as msg
from protocol import tloc_pb2 as pb
from tloc_core.kinematics import f_kin, f_vel
from tloc_core.optimiser import Optimiser

from acceptance import assert_batting_goals
from memory_stack import MemoryStack


def _header(publisher="test", sequence=0):
    return msg.Header(robot="doggy", publisher=publisher, sequence=sequence)


def _state(tick, x=None):
    return msg.State(header=_header("plant", tick), tick=tick, sim_time_ns=tick * 1_000_000,
                     x=np.zeros(12) if x is None else x, bat_position=np.zeros(3), bat_velocity=np.zeros(3))


def _schedule(first_tick, N=60, value=1.0, sid=1):
    return msg.GainSchedule(header=_header("optimiser", sid), id=sid, first_tick=first_tick,
                            gains=np.full((N, 3, 13), value), forecast=np.zeros((N + 1, 12)), goal_id=1,
                            timing=msg.OptimiserTiming(forecast_ms=0, linearise_ms=0, discretise_ms=0, dp_ms=0, total_ms=0))


@pytest.mark.parametrize("name", ["a", "c"])
def test_lockstep_stack_equals_in_process_simulation(params, name):
    """Same functions, same arithmetic: the node logic reproduces tloc_core.sim bit for bit."""
    stack = MemoryStack(scenario(name)).run()
    expected = run_experiment(scenario(name))
    T = scenario(name).goal_ticks()[0]
    np.testing.assert_array_equal(stack.states_at[T], expected["final_state"])


def test_batting_reaches_every_goal():
    sc = scenario("batting")
    stack = MemoryStack(sc).run()
    assert len(sc.goals) >= 8 and len(stack.states_at) == len(sc.goals)
    robot = sc.params.robot
    reached = [stack.states_at[tick] for tick in sc.goal_ticks()]
    assert_batting_goals([np.linalg.norm(f_kin(robot, x[:3]) - g.p_m) for g, x in zip(sc.goals, reached, strict=True)],
                         [np.linalg.norm(f_vel(robot, x[:3], x[3:6]) - g.v_mps) for g, x in zip(sc.goals, reached, strict=True)])
    rests = sc.goals[1::2]
    assert all(g.v_mps == (0.0, 0.0, 0.0) and g.p_m == (0.0, 0.0, 1.9) for g in rests)


def _firmware(lockstep=True, latency=0):
    bus = MemoryBus()
    t = bus.endpoint("firmware", ())
    return F.FirmwareState(lockstep=lockstep, latency_ticks=latency, update_period_ticks=50, header=t.header)


def test_the_firmwares_warm_up_runs_its_tick_path_and_leaves_no_trace_in_the_run():
    bus = MemoryBus()
    t, listener = bus.endpoint("firmware", ()), bus.endpoint("plant", ("command", "status"))
    fw = F.FirmwareState(lockstep=True, latency_ticks=10, update_period_ticks=50, header=t.header)
    before = (dict(fw.health.counters), fw.health.last_error)
    calls = []
    rehearse = t.rehearse
    t.rehearse = lambda topic, message: calls.append(topic) or rehearse(topic, message)
    F.warm_up(fw, t, horizon=20)
    assert calls == ["gains", "state"] * F.WARM_UP_ROUNDS  # a schedule taken in, then a State on it, each round
    assert (dict(fw.health.counters), fw.health.last_error) == before and fw.active is None and fw.pending == []
    assert t.published == {} and t.header("command").sequence == 0 and listener.receive(0) is None
    # What it rehearses is what a State on the wire becomes: the same message through encode and decode.
    s = _state(3)
    ours = dataclasses.replace(s, header=dataclasses.replace(s.header, run_id=t.run_id))
    assert t.rehearse("state", ours) == Received("state", ours, 0)
    assert isinstance(t.rehearse("state", s), Rejected)  # checked as on the wire: of another run


def test_the_plants_warm_up_runs_its_tick_path_and_leaves_no_trace_in_the_run():
    bus = MemoryBus()
    t, listener = bus.endpoint("plant", ()), bus.endpoint("firmware", ("state", "update_state", "status"))
    robot, plant = plant_for(scenario("a"))
    ps = P.PlantState(robot=robot, plant=plant, dt_ns=1_000_000, end_tick=100, header=t.header)
    ps.x[0] = 0.1
    before = (dict(ps.health.counters), ps.health.state, ps.x.copy(), ps.tick, ps.started)
    calls = []
    rehearse = t.rehearse
    t.rehearse = lambda topic, message: calls.append((topic, message.tick)) or rehearse(topic, message)
    P.warm_up(ps, t)
    assert calls == [("command", k) for k in range(P.WARM_UP_ROUNDS)]  # a Command for each rehearsed tick
    after = (dict(ps.health.counters), ps.health.state, ps.x, ps.tick, ps.started)
    assert after[:2] == before[:2] and np.array_equal(after[2], before[2]) and after[3:] == before[3:]
    assert t.published == {} and t.header("state").sequence == 0 and listener.receive(0) is None


def test_a_realtime_firmware_takes_a_schedule_in_only_with_room_before_the_next_state():
    fw = _firmware(lockstep=False)
    assert F.intake_fits(fw, 123)  # no State yet: nothing to hold up
    fw, _ = F.step(fw, Received("state", _state(5), 10_000_000))
    assert fw.state_received_ns == 10_000_000
    room = fw.tick_ns - F.INTAKE_NS
    assert F.intake_fits(fw, 10_000_000 + 200_000) and F.intake_fits(fw, 10_000_000 + room)
    assert not F.intake_fits(fw, 10_000_000 + room + 1)  # State(6) is too near: after its Command
    assert not F.intake_fits(fw, 10_000_000 + 2 * fw.tick_ns - 1)
    assert F.intake_fits(fw, 10_000_000 + 2 * fw.tick_ns)  # a tick overdue: the plant is not ticking


def test_firmware_waits_for_the_update_answer_in_lockstep():
    fw = _firmware()
    fw, out = F.step(fw, PeerAlive("optimiser"))
    fw, out = F.step(fw, Received("state", _state(0)))
    assert out == [] and fw.waiting is not None  # tick 0 is an update tick: wait
    fw, out = F.step(fw, Received("gains", _schedule(0)))
    (topic, command), = [o for o in out if o[0] == "command"]
    assert command.tick == 0 and command.gain_schedule_id == 1
    np.testing.assert_allclose(command.torque, 1.0)  # K x̄ with x = 0 is the affine column
    fw, out = F.step(fw, Received("state", _state(1)))
    assert [o[0] for o in out] == ["command"]  # no update due: answer at once


def test_firmware_acknowledgement_keeps_the_schedule():
    fw = _firmware()
    F.step(fw, PeerAlive("optimiser"))
    F.step(fw, Received("state", _state(0)))
    F.step(fw, Received("gains", _schedule(0, N=100, value=2.0)))
    F.step(fw, Received("state", _state(50)))
    ack = msg.GainSchedule(header=_header("optimiser", 2), id=2, first_tick=50, gains=np.zeros((0, 3, 13)),
                           forecast=np.zeros((1, 12)), goal_id=0,
                           timing=msg.OptimiserTiming(forecast_ms=0, linearise_ms=0, discretise_ms=0, dp_ms=0, total_ms=0))
    fw, out = F.step(fw, Received("gains", ack))
    command = out[0][1]
    assert command.tick == 50 and command.gain_schedule_id == 1
    np.testing.assert_allclose(command.torque, 2.0)


def test_firmware_goes_on_when_the_optimiser_is_lost():
    fw = _firmware()
    F.step(fw, PeerAlive("optimiser"))
    F.step(fw, Received("state", _state(0)))
    fw, out = F.step(fw, PeerLost("optimiser"))
    commands = [m for t, m in out if t == "command"]
    assert len(commands) == 1 and commands[0].gain_schedule_id == 0  # no schedule yet: the safe command
    assert fw.health.counters["optimiser_lost"] == 1 and "optimiser lost" in fw.health.last_error
    fw, out = F.step(fw, Received("state", _state(50)))
    assert [t for t, _ in out if t == "command"] == ["command"]  # no more waiting


def test_firmware_safe_command_past_the_schedule_and_realtime_never_waits():
    fw = _firmware(lockstep=False)
    F.step(fw, PeerAlive("optimiser"))
    F.step(fw, Received("gains", _schedule(0, N=10)))
    fw, out = F.step(fw, Received("state", _state(50)))
    command = out[0][1]
    assert command.gain_schedule_id == 0 and not command.torque.any()
    assert fw.health.counters["safe_commands"] == 1


def _policy() -> tuple[int, int]:
    """The calling thread's scheduling policy and priority."""
    return os.sched_getscheduler(0), os.sched_getparam(0).sched_priority


class _Scripted:
    """A transport whose receive hands out ``events`` and then stops the loop, and whose deferred topics hold
    ``later``, come in while the first event was being handled (deferred() has them once anything went out)."""

    def __init__(self, events, later) -> None:
        self.events, self.later, self.published = list(events), list(later), []
        self.policies: list[tuple[str, tuple[int, int]]] = []  # (a topic published or "deferred", _policy() then)

    def receive(self, timeout):
        if not self.events:
            raise StopRequested("script done")
        return self.events.pop(0)

    def deferred_waiting(self):
        return bool(self.later and self.published)

    def deferred(self):
        later, self.later = (self.later, []) if self.published else ([], self.later)
        self.policies.append(("deferred", _policy()))
        return later

    def publish(self, topic, message):
        self.published.append((topic, message))
        self.policies.append((topic, _policy()))


def test_realtime_firmware_takes_in_a_schedule_after_the_command_it_came_during():
    fw = _firmware(lockstep=False)
    transport = _Scripted([Received("state", _state(5)), Received("state", _state(6))], [Received("gains", _schedule(0, N=10))])
    with pytest.raises(StopRequested):
        F.run(fw, transport, optimiser_timeout_s=1.0)
    commands = [m for topic, m in transport.published if topic == "command"]
    assert [(c.tick, c.gain_schedule_id) for c in commands] == [(5, 0), (6, 1)]
    assert fw.health.counters["schedules"] == 1


@pytest.mark.skipif(tick_priority(True)[0] is None, reason="SCHED_FIFO not permitted here")
def test_under_sched_fifo_the_firmware_sends_its_commands_at_once_and_does_the_rest_in_the_background():
    """Threads of one SCHED_FIFO priority do not preempt each other: a periodic Status due and a
    schedule's intake run one priority lower, so that the Command's way to the plant goes first."""
    fw = _firmware(lockstep=False)
    due = F.STATUS_PERIOD_TICKS
    transport = _Scripted([Received("state", _state(due)), Received("state", _state(due + 1))],
                          [Received("gains", _schedule(0, N=due + 100))])
    after: list[int] = []

    def firmware_thread() -> None:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(TICK_PRIORITY))
        with pytest.raises(StopRequested):
            F.run(fw, transport, optimiser_timeout_s=1.0)
        after.extend((os.sched_getscheduler(0), os.sched_getparam(0).sched_priority))

    thread = threading.Thread(target=firmware_thread)
    thread.start()
    thread.join(timeout=60)
    below = TICK_PRIORITY - 1  # still above every process under the normal policy
    assert transport.policies == [("command", (os.SCHED_FIFO, TICK_PRIORITY)), ("status", (os.SCHED_FIFO, below)),
                                  ("deferred", (os.SCHED_FIFO, below)), ("command", (os.SCHED_FIFO, TICK_PRIORITY))]
    assert after == [os.SCHED_FIFO, TICK_PRIORITY]
    assert [m.gain_schedule_id for topic, m in transport.published if topic == "command"] == [0, 1]


@pytest.mark.filterwarnings("ignore:overflow encountered in matmul:RuntimeWarning")  # the overflow is the point
def test_firmware_commands_zero_torque_when_its_gains_overflow():
    """A state of 1e308 (diverged, or forged by someone who knows the run id) makes K·(x, 1) infinite: no Command
    can carry that; the firmware sends the safe one, says so once, and goes on."""
    fw = F.FirmwareState(lockstep=False, latency_ticks=0, update_period_ticks=50, header=MemoryBus().endpoint("f", ()).header)
    F.step(fw, Received("gains", _schedule(0, N=10)))
    for tick in (1, 2):
        _, out = F.step(fw, Received("state", _state(tick, x=np.full(12, 1e308))))
        assert out[0][1].torque.tolist() == [0.0, 0.0, 0.0] and out[0][1].gain_schedule_id == 0
    _, out = F.step(fw, Received("state", _state(3)))
    assert out[0][1].torque.tolist() == [1.0, 1.0, 1.0] and out[0][1].gain_schedule_id == 1  # K = 1: u = 1·(0, 1)
    assert fw.health.counters["nonfinite_commands"] == 2 and "is not finite" in fw.health.last_error


def test_the_firmwares_periodic_status_is_built_after_its_command_is_out():
    bus = MemoryBus()
    t, plant = bus.endpoint("firmware", ()), bus.endpoint("plant", ("command", "status"))
    fw = F.FirmwareState(lockstep=False, latency_ticks=0, update_period_ticks=50, header=t.header)
    for tick in (0, 1, F.STATUS_PERIOD_TICKS):
        _, out = F.step(fw, Received("state", _state(tick)))
        assert [topic for topic, _ in out] == ["command"]  # the Status is not built on the Command's way
        assert fw.status_due == (tick == F.STATUS_PERIOD_TICKS)  # none at tick 0, where every path is still cold
        F.publish(t, out, fw)
    got = [(e.topic, e.message) for e in iter(lambda: plant.receive(0), None)]
    assert [topic for topic, _ in got] == ["command", "command", "command", "status"]
    assert got[-1][1].counters["commands"] == 3 and not fw.status_due and F.due_status(fw) == []


def test_firmware_latency_shifts_the_waits():
    fw = _firmware(latency=5)
    F.step(fw, PeerAlive("optimiser"))
    _, out = F.step(fw, Received("state", _state(0)))
    assert out and out[0][0] == "command"  # tick 0 is not due with latency 5
    _, out = F.step(fw, Received("state", _state(5)))
    assert out == []  # tick 5 is


# ------------------------------------------------------------------ plant

def _plant(end_tick=100):
    sc = scenario("a")
    bus = MemoryBus()
    t = bus.endpoint("plant", ())
    robot, plant = plant_for(sc)
    return P.PlantState(robot=robot, plant=plant, dt_ns=1_000_000, end_tick=end_tick, header=t.header)


def _started_realtime_plant(end_tick: int, subscribe=("clock", "command"), defer=()):
    """A plant for run_realtime on a MemoryBus, the clock's start in its inbox: (bus, its transport, a firmware
    endpoint that hears State, the plant's state, a Header for the others' messages)."""
    bus = MemoryBus()
    t, firmware = bus.endpoint("plant", subscribe, defer=defer), bus.endpoint("firmware", ("state",))
    robot, plant = plant_for(scenario("a"))
    ps = P.PlantState(robot=robot, plant=plant, dt_ns=1_000_000, end_tick=end_tick, header=t.header)
    header = msg.Header(robot=bus.robot, publisher="goal", sequence=0, run_id=bus.run_id)
    bus.deliver(None, "clock", msg.Clock(header=header, tick=0, sim_time_ns=0).encode())
    return bus, t, firmware, ps, header


def _answer(bus: MemoryBus, header: msg.Header, tick: int) -> None:
    """Command(tick) from the firmware, zero torque."""
    bus.deliver(None, "command", msg.Command.fast(dataclasses.replace(header, publisher="firmware"), tick=tick,
                                                  torque=np.zeros(3), gain_schedule_id=0).encode())


def test_a_realtime_plant_sends_its_start_status_before_state_0():
    """Every Status goes out before its tick's State: after State(0), the start's Status held the tick CPU
    (one SCHED_FIFO priority for plant and firmware) while the firmware waited with State(0)."""
    bus, t, _, ps, _ = _started_realtime_plant(2, ("clock",))
    listener = bus.endpoint("listener", ("state", "update_state", "status"))
    stats = P.run_realtime(ps, t, command_timeout_s=0.01, stop=lambda: False)  # no firmware: zero torque, missed
    got = [(e.topic, e.message) for e in iter(lambda: listener.receive(0), None)]
    first_state = next(i for i, (topic, _) in enumerate(got) if topic == "state")
    assert got[first_state][1].tick == 0 and stats["missed_ticks"] == 2
    assert [topic for topic, _ in got[:first_state]] == ["status"] and got[0][1].state == msg.NodeState.RUNNING


def test_a_realtime_plant_does_not_count_its_own_stall_as_the_firmwares_silence():
    """Plant and firmware frozen together for longer than the command timeout (the kernel's real-time throttling,
    seen in CI): the plant's wait returns 0.15 s late, the firmware answers right after. Not a lost firmware: no
    zero torque, only a late tick."""
    bus, t, firmware, ps, header = _started_realtime_plant(4)
    receive, frozen, due = t.receive, [], []

    def receive_with_a_stall(timeout):
        if (event := firmware.receive(0)) is not None:  # the firmware takes State(k) ...
            due.append(event.message.tick)
            if event.message.tick == 2 and not frozen:  # ... and at tick 2 both freeze before it answers
                frozen.append(time.sleep(0.15))
                return None
        for k in due:
            _answer(bus, header, k)
        due.clear()
        return receive(timeout)

    t.receive = receive_with_a_stall
    stats = P.run_realtime(ps, t, command_timeout_s=0.1, stop=lambda: False)
    assert frozen and ps.tick == 4 and not ps.firmware_lost
    assert ps.health.counters["ticks_without_command"] == 0 and ps.health.counters["commands"] == 4
    assert stats["missed_ticks"] >= 1  # tick 2 was late, and counted so (a loaded host may make others late too)


def _realtime_plant_answered(slow_tick: int, delay_s: float) -> tuple[P.PlantState, dict]:
    """A realtime plant run to tick 4 whose firmware answers State(k) at once, but State(slow_tick) only
    after delay_s."""
    bus, t, firmware, ps, header = _started_realtime_plant(4)
    receive = t.receive

    def answering(timeout):
        while (event := firmware.receive(0)) is not None:
            if event.message.tick == slow_tick:
                time.sleep(delay_s)
            _answer(bus, header, event.message.tick)
        return receive(timeout)

    t.receive = answering
    return ps, P.run_realtime(ps, t, command_timeout_s=0.1, stop=lambda: False)


def test_a_realtime_plants_clock_starts_with_command_0(caplog):
    """Command(0) 5 ms after State(0) is no missed tick (the robot rests until its controller answers), the
    same delay at tick 1 is; either way the run goes on with the firmware's commands."""
    for slow_tick in (0, 1):
        caplog.clear()
        with caplog.at_level(logging.INFO, logger=P.log.name):
            ps, stats = _realtime_plant_answered(slow_tick, 0.005)
        assert ps.tick == 4 and ps.health.counters["ticks_without_command"] == 0
        assert "ticking from Command(0)" in caplog.text
        # Only the slow tick is asserted on: a loaded host may make another tick late too.
        if slow_tick == 0:
            assert "missed tick 0:" not in caplog.text
        else:
            assert "missed tick 1: Command came" in caplog.text and stats["missed_ticks"] >= 1


def test_a_realtime_plant_whose_firmware_is_lost_before_command_0_ticks_on_zero_torque_at_once(caplog):
    """The firmware's token gone before it answered State(0): the clock starts at once on zero torque (no wait
    for the command timeout, no wait for ever), a missed tick each, at 1 kHz."""
    _, t, _, ps, _ = _started_realtime_plant(3)
    receive, lost = t.receive, []
    t.receive = lambda timeout: (lost.append(PeerLost("firmware")) or lost[-1]) if ps.started and not lost else receive(timeout)
    began = time.monotonic()
    with caplog.at_level(logging.INFO, logger=P.log.name):
        stats = P.run_realtime(ps, t, command_timeout_s=10.0, stop=lambda: False)
    assert ps.tick == 3 and ps.firmware_lost and stats["missed_ticks"] == 3
    assert "ticking from zero torque" in caplog.text and time.monotonic() - began < 2.0  # not the 10 s timeout


def test_a_realtime_plant_takes_a_disturbance_in_only_after_the_ticks_command():
    """A disturbance that comes while the plant waits for Command(1) waits too (DEFERRED): taken in, applied and
    acknowledged (a Status to every peer) once Command(1) is in, not while the firmware computes it."""
    bus, t, firmware, ps, header = _started_realtime_plant(3, ("clock", "command", "disturbance"), defer=P.DEFERRED)
    peer = bus.endpoint("disturb", ("status",))
    receive, unanswered, at_command_1 = t.receive, [], []

    def acknowledgements() -> int:  # the plant's Status messages since the last call that acknowledge it
        return sum(e.message.counters.get("disturbances_from.disturb", 0) for e in iter(lambda: peer.receive(0), None))

    def answering(timeout):
        if unanswered:  # the plant has been back to its inbox with the disturbance waiting: now the firmware answers
            at_command_1.append((len(ps.disturbances), acknowledgements()))
            _answer(bus, header, unanswered.pop())
        while (event := firmware.receive(0)) is not None:
            if event.message.tick == 1:
                acknowledgements()  # none: nothing was sent yet
                bus.deliver(None, "disturbance", msg.Disturbance(header=dataclasses.replace(header, publisher="disturb"),
                                                                 torque=np.array([1.0, 0, 0]), start_ns=0, end_ns=None).encode())
                unanswered.append(1)
            else:
                _answer(bus, header, event.message.tick)
        return receive(timeout)

    t.receive = answering
    P.run_realtime(ps, t, command_timeout_s=1.0, stop=lambda: False)
    assert at_command_1 == [(0, 0)]  # neither taken in nor acknowledged while the firmware computed ...
    assert ps.tick == 3 and len(ps.disturbances) == 1 and ps.health.counters["ticks_without_command"] == 0
    assert acknowledgements() >= 1  # ... but after (and the end's Status too)


def test_plant_advances_on_the_matching_command_only():
    ps = _plant()
    ps, out = P.step(ps, Received("clock", msg.Clock(header=_header(), tick=0, sim_time_ns=0)))
    assert out[0][0] == "state" and out[0][1].tick == 0
    stale = msg.Command(header=_header(), tick=7, torque=np.ones(3), gain_schedule_id=1)
    ps, out = P.step(ps, Received("command", stale))
    assert out == [] and ps.tick == 0 and ps.health.counters["stale_commands"] == 1
    good = msg.Command(header=_header(), tick=0, torque=np.ones(3), gain_schedule_id=1)
    ps, out = P.step(ps, Received("command", good))
    assert ps.tick == 1 and out[0][1].tick == 1


def test_plant_repeats_the_states_of_update_ticks_on_update_state():
    ps = _plant(end_tick=120)
    _, out = P.step(ps, Received("clock", msg.Clock(header=_header(), tick=0, sim_time_ns=0)))
    published = [out]
    for tick in range(120):
        _, out = P.step(ps, Received("command", msg.Command(header=_header(), tick=tick, torque=np.ones(3), gain_schedule_id=1)))
        published.append(out)
    states = {m.tick: m for out in published for topic, m in out if topic == "state"}
    repeats = [(topic, m) for out in published for topic, m in out if topic == "update_state"]
    assert sorted(states) == list(range(121))
    assert [m.tick for _, m in repeats] == [0, 50, 100]
    for _, m in repeats:
        same = states[m.tick]
        assert m.sim_time_ns == same.sim_time_ns and np.array_equal(m.x, same.x)
        assert np.array_equal(m.bat_position, same.bat_position) and np.array_equal(m.bat_velocity, same.bat_velocity)
    # Each key counts its own sequence, so a recording shows no gaps on either.
    assert [m.header.sequence for _, m in repeats] == [0, 1, 2]
    # Right after State(k): the firmware hears of tick k first, and in realtime both go out at t_k.
    for out in published:
        topics = [topic for topic, _ in out]
        if "update_state" in topics:
            assert topics.index("update_state") == topics.index("state") + 1


def test_plant_without_firmware_applies_zero_torque_and_reports():
    ps = _plant(end_tick=5)
    P.step(ps, Received("clock", msg.Clock(header=_header(), tick=0, sim_time_ns=0)))
    ps, out = P.step(ps, P.NoCommand("none for 500 ms"))
    assert ps.tick == 1 and ps.firmware_lost
    assert ps.health.counters["ticks_without_command"] == 1 and "no command at tick 0" in ps.health.last_error
    ps, _ = P.step(ps, PeerLost("firmware"))
    for _ in range(4):
        ps, out = P.step(ps, P.NoCommand("firmware lost"))
    assert ps.done and ps.tick == 5


def test_plant_applies_a_disturbance_once_even_if_resent():
    ps = _plant()
    d = msg.Disturbance(header=_header("disturb", 3), torque=np.array([10.0, 0, 2]), start_ns=0, end_ns=None)
    P.step(ps, Received("disturbance", d))
    P.step(ps, Received("disturbance", d))
    assert len(ps.disturbances) == 1 and ps.health.counters["disturbances_received"] == 1
    np.testing.assert_array_equal(P.disturbance_torque(ps), [10.0, 0, 2])
    other = msg.Disturbance(header=_header("disturb-2", 3), torque=np.array([1.0, 0, 0]), start_ns=0, end_ns=None)
    P.step(ps, Received("disturbance", other))  # another injector, same sequence: not a re-send
    np.testing.assert_array_equal(P.disturbance_torque(ps), [11.0, 0, 2])
    assert ps.health.counters["disturbances_from.disturb"] == ps.health.counters["disturbances_from.disturb-2"] == 1


def test_plant_refuses_a_disturbance_beyond_the_configured_limit():
    ps = _plant()
    limit = ps.robot.max_disturbance_nm
    P.step(ps, Received("disturbance", msg.Disturbance(header=_header("disturb", 0), torque=np.array([0, -1.01 * limit, 0]),
                                                       start_ns=0)))
    assert ps.disturbances == [] and ps.health.counters["disturbances_rejected"] == 1
    assert "expected |torque| <= 1000 N m per axis (robot.max_disturbance_nm)" in ps.health.last_error
    P.step(ps, Received("disturbance", msg.Disturbance(header=_header("disturb", 1), torque=np.array([0, -limit, 0]),
                                                       start_ns=0)))
    assert len(ps.disturbances) == 1  # the limit itself is allowed


# --------------------------------------------------------------- optimiser

def _optimiser(params, lockstep=True, optimiser=None):
    bus = MemoryBus()
    t = bus.endpoint("optimiser", ())
    return O.OptimiserNodeState(optimiser=optimiser or Optimiser(params.robot, params.timing), timing=params.timing,
                                latency_ticks=0, lockstep=lockstep, header=t.header)


def _goal(gid, hit_time_s, p=(0.0, 0.0, 1.9), v=(5.0, 0.0, 0.0), revision=0):
    return msg.Goal(header=_header("goal", gid), id=gid, position=np.array(p), velocity=np.array(v),
                    hit_time_ns=round(hit_time_s * 1e9), q_p=5e6, q_v=5e6, q_vib=1.0, r_tau=0.01, revision=revision)


def test_optimiser_rejects_a_goal_in_the_past_and_keeps_running(params):
    opt = _optimiser(params)
    O.step(opt, Received("update_state", _state(100)))
    opt, out = O.step(opt, Received("goal", _goal(1, 0.05)))
    assert opt.health.counters["goals_rejected"] == 1 and not opt.goals
    assert "goal 1: expected T after the current time 0.100 s" in opt.health.last_error
    assert out[0][0] == "status" and "expected T after" in out[0][1].last_error
    opt, out = O.step(opt, Received("goal", _goal(2, 0.4)))
    assert 2 in opt.goals
    opt, out = O.step(opt, Received("update_state", _state(150)))
    schedules = [m for t, m in out if t == "gains"]
    assert schedules[0].horizon == 250 and schedules[0].goal_id == 2


def test_optimiser_sends_its_status_when_it_starts_planning_and_every_status_period_not_every_update(params):
    """Every node hears the optimiser's Status, the tick CPU's two while a schedule arrives: after the first
    update of a run (WAITING -> RUNNING) and the updates of every STATUS_PERIOD_TICKS-th tick only."""
    opt = _optimiser(params)
    O.step(opt, Received("goal", _goal(1, 1.2)))
    with_status = []
    for k in range(0, 1100, 50):
        opt, out = O.step(opt, Received("update_state", _state(k)))
        assert [t for t, _ in out][0] == "gains"
        if any(t == "status" for t, _ in out):
            with_status.append(k)
    assert with_status == [0, 500, 1000] and opt.health.counters["updates"] == 22


def test_optimiser_rejects_a_goal_beyond_its_horizon_and_plans_the_next(params):
    """T = 1 h (the protocol's longest run) would make the plan's arrays ~15 GB: rejected, counted; 10 s is the limit."""
    opt = _optimiser(params)
    O.step(opt, Received("update_state", _state(100)))
    opt, out = O.step(opt, Received("goal", _goal(1, 3600.0)))
    assert opt.health.counters["goals_rejected"] == 1 and not opt.goals
    assert "goal 1: expected T at most 10.000 s (--max-horizon-s) after the current time 0.100 s" in opt.health.last_error
    opt, _ = O.step(opt, Received("goal", _goal(2, 10.1)))  # exactly the limit ahead
    opt, _ = O.step(opt, Received("goal", _goal(3, 10.1011)))  # one tick more
    assert list(opt.goals) == [2] and opt.health.counters["goals_rejected"] == 2


class _Junk:
    """A transport whose receive returns a Rejected event every ``every_s`` (a flood the node must reject)."""

    def __init__(self, every_s: float, for_s: float) -> None:
        self.every_s, self.until = every_s, time.monotonic() + for_s
        self.published: list[str] = []

    def receive(self, timeout):
        if time.monotonic() < self.until:
            time.sleep(min(self.every_s, timeout))
            return Rejected("command", "junk")
        time.sleep(timeout)
        return None

    def publish(self, topic, message):
        self.published.append(topic)


def test_plant_lockstep_timeout_counts_only_waiting_not_rejecting_junk():
    """0.4 s of junk, rejected one by one, with a 0.15 s command timeout: no zero-torque tick, because the plant
    was never idle that long; then, with nothing coming, zero torque after the timeout."""
    ps = _plant(end_tick=3)
    P.step(ps, Received("clock", msg.Clock(header=_header(), tick=0, sim_time_ns=0)))
    start = time.monotonic()
    P.run_lockstep(ps, _Junk(every_s=0.01, for_s=0.4), command_timeout_s=0.15, stop=lambda: ps.tick >= 1)
    assert time.monotonic() - start >= 0.4 + 0.15
    assert ps.health.counters["ticks_without_command"] == 1 and ps.health.counters["rejected"] >= 20


def test_rejections_are_counted_each_and_logged_at_a_bounded_rate(caplog):
    from nodes.bus.node import REJECTIONS_LOGGED, NodeHealth, housekeeping

    health = NodeHealth("x")
    with caplog.at_level("ERROR"):
        statuses = sum(bool(housekeeping(health, Rejected("state", f"bad {i}"), lambda: ("status", None), P.log))
                       for i in range(10_000))
    assert health.counters["rejected"] == 10_000 and health.last_error == "rejected a state message: bad 9999"
    assert REJECTIONS_LOGGED + 1 <= len(caplog.records) <= REJECTIONS_LOGGED + 3, len(caplog.records)  # 10 000 in < 1 s
    assert statuses == len(caplog.records)  # a Status only with a log line
    assert "more state messages rejected" in caplog.records[-1].getMessage()


def test_optimiser_acknowledges_without_goal_and_plans_goals_in_time_order(params):
    opt = _optimiser(params)
    opt, out = O.step(opt, Received("update_state", _state(0)))
    assert out[0][1].horizon == 0  # nothing to plan: acknowledgement
    O.step(opt, Received("goal", _goal(2, 0.6, p=(0, 0, 1.9), v=(0, 0, 0))))
    O.step(opt, Received("goal", _goal(1, 0.3)))
    _, out = O.step(opt, Received("update_state", _state(50)))
    assert out[0][1].goal_id == 1 and out[0][1].horizon == 250
    _, out = O.step(opt, Received("update_state", _state(300)))
    assert out[0][1].goal_id == 2 and out[0][1].first_tick == 300  # the next goal is planned the tick the first is due
    _, out = O.step(opt, Received("update_state", _state(51)))
    assert out == []  # not an update tick


def test_optimiser_keeps_the_highest_revision_of_a_goal_and_rejects_stale_ones(params):
    opt = _optimiser(params)
    O.step(opt, Received("goal", _goal(1, 0.3)))
    O.step(opt, Received("goal", _goal(1, 0.5, revision=2)))
    assert len(opt.goals) == 1 and O.goal_tick(opt, opt.goals[1]) == 500 and opt.goals[1].revision == 2
    _, out = O.step(opt, Received("goal", _goal(1, 0.4, revision=1)))
    assert opt.health.counters["goals_stale"] == 1 and O.goal_tick(opt, opt.goals[1]) == 500
    assert out[0][1].last_error == ("goal 1 revision 1: stale, revision 2 was received "
                                    "(a refinement needs a higher revision); ignored")
    O.step(opt, Received("goal", _goal(1, 0.45, revision=2)))  # the same revision with other content: stale too
    assert opt.health.counters["goals_stale"] == 2 and O.goal_tick(opt, opt.goals[1]) == 500
    O.step(opt, Received("goal", _goal(1, 0.5, revision=2)))  # an identical re-send is no error
    assert opt.health.counters["goals_stale"] == 2 and opt.health.counters["goals_received"] == 2
    O.step(opt, Received("update_state", _state(100)))
    _, out = O.step(opt, Received("goal", _goal(1, 0.1, revision=3)))  # a refinement whose T has passed
    assert opt.health.counters["goals_rejected"] == 1 and opt.goals[1].revision == 2


def test_optimiser_rejects_a_goal_id_reused_at_a_lower_revision_after_its_goal_ended(params):
    opt = _optimiser(params)
    O.step(opt, Received("goal", _goal(1, 0.1, revision=3)))
    O.step(opt, Received("update_state", _state(0)))
    O.step(opt, Received("update_state", _state(100)))  # goal 1 is over and dropped; the optimiser still has it
    _, out = O.step(opt, Received("goal", _goal(1, 0.4)))
    assert opt.health.counters["goals_stale"] == 1 and 1 not in opt.goals
    assert out[0][1].last_error.startswith("goal 1 revision 0: stale, revision 3 was received")
    O.step(opt, Received("goal", _goal(2, 0.5)))
    _, out = O.step(opt, Received("update_state", _state(150)))
    assert [m.goal_id for t, m in out if t == "gains"] == [2] and not opt.health.counters["update_errors"]


def test_a_refinement_of_the_goal_being_planned_warm_starts_and_a_queued_one_is_replaced(params):
    """Goal 1 refined at 50 (T 300 → 310): the update warm-starts, no initial guess. Goal 2, queued,
    refined to T = 620: the hand-over at 310 plans that revision, from the initial guess (a new id)."""
    from tloc_core.initial_guess import straight_line_forecast

    calls = []

    def counted(robot, model, x, p, v, N):
        calls.append(N)
        return straight_line_forecast(robot, model, x, p, v, N)

    node = _optimiser(params, optimiser=Optimiser(params.robot, params.timing, initial_guess=counted))
    O.step(node, Received("goal", _goal(1, 0.3)))
    O.step(node, Received("goal", _goal(2, 0.6, v=(0, 0, 0))))
    O.step(node, Received("update_state", _state(0)))
    assert calls == [300]
    O.step(node, Received("goal", _goal(1, 0.31, p=(0.0, 0.004, 1.9), revision=1)))
    _, out = O.step(node, Received("update_state", _state(50)))
    (schedule,) = [m for t, m in out if t == "gains"]
    assert (schedule.goal_id, schedule.horizon) == (1, 260) and calls == [300]
    O.step(node, Received("goal", _goal(2, 0.62, v=(0, 0, 0), revision=1)))
    _, out = O.step(node, Received("update_state", _state(300)))
    handover, last = [m for t, m in out if t == "gains"]
    assert (handover.goal_id, handover.first_tick, handover.horizon) == (2, 310, 310) and calls == [300, 310]
    assert (last.goal_id, last.horizon) == (1, 10)
    _, out = O.step(node, Received("update_state", _state(350)))
    assert [m.goal_id for t, m in out if t == "gains"] == [2] and calls == [300, 310]


def test_unreachable_goal_is_planned_not_rejected(params):
    opt = _optimiser(params)
    O.step(opt, Received("goal", _goal(1, 0.4, p=(0.5, 0.5, 2.5), v=(0, 0, 0))))
    _, out = O.step(opt, Received("update_state", _state(0)))
    assert out[0][1].horizon == 400 and not opt.health.last_error


# ----------------------------------------------------------- bad messages

def _garbage_payloads():
    wrong_version = pb.State()
    wrong_version.header.schema_version = 99
    wrong_version.header.type = pb.MESSAGE_TYPE_STATE
    nan_state = pb.State(tick=1, x=[float("nan")] * 12, bat_position=[0] * 3, bat_velocity=[0] * 3)
    nan_state.header.schema_version = msg.SCHEMA_VERSION
    nan_state.header.type = pb.MESSAGE_TYPE_STATE
    nan_state.header.robot, nan_state.header.publisher = "doggy", "x"
    good = _state(3).encode()
    return {
        "garbage": b"\xff\x00 not protobuf \x13\x37" * 3,
        "empty": b"",
        "wrong version": wrong_version.SerializeToString(),
        "truncated": good[: len(good) // 2],
        "nan": nan_state.SerializeToString(),
    }


RUN = MemoryBus().run_id  # every MemoryStack's run


def _pb(message: msg.Message, **changes) -> bytes:
    """A well-formed message of this run, with protobuf fields set beyond what the dataclass allows."""
    m = type(message)._PB.FromString(message.encode())
    for name, value in changes.items():
        target = m.header if name in ("robot", "run_id") else m
        setattr(target, name, value)
    return m.SerializeToString()


def _hostile_payloads() -> dict[str, dict[str, bytes]]:
    """Per kind, per topic: well-formed payloads of this run that a node must reject, not act on."""
    ours = msg.Header(robot="doggy", publisher="x", sequence=0, run_id=RUN)
    state = msg.State(header=ours, tick=0, sim_time_ns=0, x=np.zeros(12), bat_position=np.zeros(3), bat_velocity=np.zeros(3))
    goal = msg.Goal(header=ours, id=1, position=np.zeros(3), velocity=np.zeros(3), hit_time_ns=200_000_000,
                    q_p=1.0, q_v=1.0, q_vib=1.0, r_tau=1.0)
    samples = {
        "state": state, "update_state": state,
        "command": msg.Command(header=ours, tick=0, torque=np.zeros(3), gain_schedule_id=0),
        "gains": dataclasses.replace(_schedule(0, N=2), header=ours),
        "goal": goal,
        "disturbance": msg.Disturbance(header=ours, torque=np.zeros(3), start_ns=0),
        "clock": msg.Clock(header=ours, tick=0, sim_time_ns=0),
        "status": msg.Status(header=ours, node="plant", state=msg.NodeState.RUNNING, sim_time_ns=0),
        "throw": msg.Throw(header=ours, ball_id=1, release_time_ns=0, release_position=np.array([4.0, 0.0, 1.5]),
                           release_velocity=np.array([-4.0, 0.0, 4.0]), target=np.array([4.0, 0.0, 1.5])),
        "camera": msg.BallObservation(header=ours, tick=0, sim_time_ns=0, ball_id=1, position=np.array([4.0, 0.0, 1.5])),
        "ball": msg.BallEstimate(header=ours, tick=0, ball_id=1),
        "impact": msg.Impact(header=ours, ball_id=1, contact_time_ns=0, impulse=1.0, inverse_effective_mass=1.0,
                             **{name: np.array([1.0, 0.0, 0.0]) for name in (
                                 "normal", "ball_position", "ball_velocity_before", "ball_velocity_after",
                                 "bat_position", "bat_velocity_before", "bat_velocity_after")}),
    }
    huge = {"state": "tick", "update_state": "tick", "command": "tick", "gains": "first_tick", "clock": "tick",
            "goal": "hit_time_ns", "disturbance": "start_ns", "status": "sim_time_ns", "throw": "release_time_ns",
            "camera": "tick", "ball": "tick", "impact": "contact_time_ns"}
    return {
        "tick or time 2**64-1 or 2**63-1": {t: _pb(m, **{huge[t]: 2**63 - 1 if huge[t].endswith("_ns") else 2**64 - 1})
                                            for t, m in samples.items()},
        "header naming another robot": {t: _pb(m, robot="evil") for t, m in samples.items()},
        "header of this run, non-canonical": {t: _pb(m, run_id=RUN + 1) + msg.header_tail(RUN) for t, m in samples.items()},
    }


def _bad_kinds() -> dict[str, dict[str, bytes]]:
    """Garbage of every kind as it comes (no run: dropped before decoding) and ending with this run's id
    (decoded, rejected), and the hostile well-formed payloads."""
    garbage = _garbage_payloads()
    kinds = {f"{kind}, foreign": {t: p for t in keys.TOPIC_MESSAGES} for kind, p in garbage.items()}
    kinds |= {f"{kind}, this run's id": {t: p + msg.header_tail(RUN) for t in keys.TOPIC_MESSAGES} for kind, p in garbage.items()}
    return kinds | _hostile_payloads()


@pytest.mark.parametrize("kind", list(_bad_kinds()))
def test_every_node_rejects_bad_payloads_and_keeps_running(params, kind):
    """Every topic of every node gets the payload once: each is dropped (foreign) or rejected, counted,
    and the run still completes with the undisturbed result."""
    payloads = _bad_kinds()[kind]
    stack = MemoryStack(scenario("a"))
    for topic, payload in payloads.items():
        stack.bus.inject(topic, payload)
    stack.run()
    foreign = kind.endswith("foreign")
    for transport, state in ((stack.tp, stack.plant), (stack.tf, stack.firmware), (stack.to, stack.optimiser), (stack.tg, stack.goal)):
        dropped = sum(n for key, n in transport.counters.items() if key.startswith("foreign."))
        rejected = getattr(state, "health", None) and state.health.counters["rejected"]
        assert (dropped, rejected or 0) == ((len(transport.subscriptions), 0) if foreign else (0, len(transport.subscriptions))) \
            or state is stack.goal, (kind, transport.node, dropped, rejected)
    assert stack.plant.done and len(stack.states_at) == 1  # and the run completed
    reference = MemoryStack(scenario("a")).run()
    np.testing.assert_array_equal(stack.states_at[300], reference.states_at[300])


def test_rejected_event_names_the_field():
    from nodes.bus.transport import _decode

    event = _decode("state", _garbage_payloads()["nan"], 0)
    assert isinstance(event, Rejected) and "x" in event.error and "finite" in event.error


def test_plant_stops_cleanly_when_the_run_diverges():
    ps = _plant()
    P.step(ps, Received("clock", msg.Clock(header=_header(), tick=0, sim_time_ns=0)))
    huge = msg.Command(header=_header(), tick=0, torque=np.array([1e308, -1e308, 1e308]), gain_schedule_id=1)
    ps, out = P.step(ps, Received("command", huge))
    assert ps.done and ps.health.counters["diverged"] == 1 and "non-finite" in ps.health.last_error
    assert [t for t, _ in out] == ["status"] and np.all(np.isfinite(ps.x))


def test_disturbance_estimate_is_clipped(params):
    """A wildly wrong prediction must not turn into a huge 'disturbance' in the plan."""
    from tloc_core.optimiser import Goal as CoreGoal

    opt = Optimiser(params.robot, params.timing)
    opt.set_goal(CoreGoal(p_m=np.array([0, 0, 1.9]), v_mps=np.array([5.0, 0, 0]), T_tick=300))
    opt.update(np.zeros(12), 0)
    x = np.zeros(12)
    x[9:] = 500.0  # motor speeds no torque in 50 ms could explain
    opt.update(x, 50)
    assert np.all(np.abs(opt.plan.disturbance) <= opt.settings.disturbance_limit_nm)


def test_lockstep_with_latency_equals_in_process_simulation(params):
    """A schedule built from State(k) applies from k + D in both; the runs agree to the last bit."""
    stack = MemoryStack(scenario("c"), latency_ticks=7).run()
    expected = run_experiment(dataclasses.replace(scenario("c"), latency_ms=7))
    np.testing.assert_array_equal(stack.states_at[300], expected["final_state"])


def test_optimiser_update_ticks_lockstep_and_realtime(params):
    lock = _optimiser(params)
    assert [t for t in range(0, 151) if O.update_due(lock, t)] == [0, 50, 100, 150]
    real = _optimiser(params, lockstep=False)
    real, _ = O.step(real, Received("update_state", _state(3)))  # the first state from tick 0 on: an update
    assert real.next_update_tick == 50
    assert not O.update_due(real, 49) and O.update_due(real, 52)  # a late state must not skip the update
    real, out = O.step(real, Received("update_state", _state(52)))
    assert out and out[0][1].first_tick == 52 and real.next_update_tick == 100


def test_optimiser_reports_a_goal_whose_time_passed_before_it_was_planned(params):
    opt = _optimiser(params)
    O.step(opt, Received("update_state", _state(0)))
    O.step(opt, Received("goal", _goal(1, 0.3)))
    O.step(opt, Received("goal", _goal(2, 0.32, p=(0, 0, 1.9), v=(0, 0, 0))))
    _, out = O.step(opt, Received("update_state", _state(50)))
    assert out[0][1].goal_id == 1
    _, out = O.step(opt, Received("update_state", _state(350)))  # goal 2's T (tick 320) passed while goal 1 was planned
    assert opt.health.counters["goals_missed"] == 1  # goal 2 only: goal 1, planned, ends without an error
    assert "goal 2: its time T = 0.320 s passed before it could be planned for" in opt.health.last_error


def test_optimiser_hands_over_to_the_next_goal_when_the_next_update_would_start_after_t(params):
    """Lockstep with D = 10: the update at 250 plans goal 1 from 260 to T = 300, and the next update's
    schedule would only start at 310; so goal 2 is planned from the forecast state at 300, and published
    first (the firmware is waiting for the update's own answer)."""
    opt = _optimiser(params)
    opt.latency_ticks = 10
    O.step(opt, Received("goal", _goal(1, 0.3)))
    O.step(opt, Received("goal", _goal(2, 0.6, v=(0, 0, 0))))
    _, out = O.step(opt, Received("update_state", _state(200)))
    assert [m.goal_id for t, m in out if t == "gains"] == [1] and opt.handover is None  # not goal 1's last update
    _, out = O.step(opt, Received("update_state", _state(250)))
    handover, current = [m for t, m in out if t == "gains"]
    assert (handover.goal_id, handover.first_tick, handover.horizon) == (2, 300, 300)
    assert (current.goal_id, current.first_tick, current.horizon) == (1, 260, 40)
    np.testing.assert_array_equal(handover.forecast[0], current.forecast[-1])  # from where goal 1's schedule ends
    assert opt.health.counters["handovers"] == 1 and opt.handover is None
    _, out = O.step(opt, Received("update_state", _state(300)))  # goal 2's first own update warm-starts from the hand-over
    (nxt,) = [m for t, m in out if t == "gains"]
    assert (nxt.goal_id, nxt.first_tick) == (2, 310) and opt.optimiser.plan.first_tick == 310


def test_optimiser_hand_over_comes_after_the_update_in_realtime_and_not_on_the_grid_in_lockstep(params):
    real = _optimiser(params, lockstep=False)
    real.latency_ticks = 10
    O.step(real, Received("goal", _goal(1, 0.3)))
    O.step(real, Received("goal", _goal(2, 0.6, v=(0, 0, 0))))
    real.next_update_tick = 250
    _, out = O.step(real, Received("update_state", _state(251)))
    assert [m.goal_id for t, m in out if t == "gains"] == [1]  # the update's own schedule goes out alone
    assert real.handover is not None and real.handover.first_tick == 300
    (handover,) = [m for t, m in O.hand_over(real) if t == "gains"]
    assert (handover.goal_id, handover.first_tick) == (2, 300)
    lock = _optimiser(params)  # D = 0, T on the update grid: the next update starts at T itself
    O.step(lock, Received("goal", _goal(1, 0.3)))
    O.step(lock, Received("goal", _goal(2, 0.6, v=(0, 0, 0))))
    _, out = O.step(lock, Received("update_state", _state(250)))
    assert [m.goal_id for t, m in out if t == "gains"] == [1] and lock.handover is None


def test_batting_with_latency_commands_safe_torque_only_before_the_first_schedule():
    """Without hand-overs the firmware would hold zero torque for D ticks after each of the 7 transitions."""
    stack = MemoryStack(scenario("batting"), latency_ticks=10).run()
    # Ticks 0-9, before the first schedule applies, and the end tick 3600, past the last goal (81 without hand-overs).
    assert stack.firmware.health.counters["safe_commands"] == 11
    assert stack.optimiser.health.counters["handovers"] == len(scenario("batting").goals) - 1
