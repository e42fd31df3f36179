"""launch.py's CPU placement, its PM QoS request and its monitor's gates (the parts without processes)."""

from __future__ import annotations

import contextlib
import gc
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from nodes.bus.node import settle_after_warm_up
from nodes.bus.transport import Received
from nodes.plant import sleep_until
from nodes.run.monitor import RunMonitor
from nodes.run.placement import (
    TICK_PRIORITY,
    TickCpusTaken,
    background,
    claim_tick_cpus,
    cpu_placement,
    idle_cpus_awake,
    tick_cpus,
    tick_priority,
)
from nodes.run.results import goal_results
from nodes.run.scenarios import scenario
from protocol import keys
from protocol import messages as msg
from protocol import tloc_pb2 as pb

from recordings import ROBOT, RUN_ID, run_scenario, write_recording

ROOT = Path(__file__).resolve().parent.parent
CPUS = sorted(os.sched_getaffinity(0))


@pytest.mark.skipif(len(CPUS) < 2, reason="needs two CPUs")
def test_auto_puts_the_tick_on_the_last_cpu_and_the_rest_elsewhere():
    auto = cpu_placement("auto")
    assert auto["plant"] == auto["firmware"] == {CPUS[-1]}
    assert "optimiser" not in auto and auto["rest"] == set(CPUS[:-1])  # the optimiser goes with the rest


def test_explicit_and_off_placements():
    assert cpu_placement("off") == {}
    assert cpu_placement(f"plant={CPUS[0]};rest={CPUS[-1]}") == {"plant": {CPUS[0]}, "rest": {CPUS[-1]}}
    for bad in ("plant=99", "plant", "=0", "plant=x"):
        with pytest.raises(ValueError, match="--cpus: expected auto, off or NAME=CPU"):
            cpu_placement(bad)


def test_a_bad_cpus_option_is_a_usage_error():
    done = subprocess.run([sys.executable, str(ROOT / "launch.py"), "--cpus", "plant=99"], cwd=ROOT,
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 2 and "--cpus: expected auto, off or NAME=CPU" in done.stderr


def test_tick_cpus_are_those_the_placement_gives_plant_and_firmware():
    assert tick_cpus({"plant": {CPUS[-1]}, "firmware": {CPUS[-1]}, "rest": {CPUS[0]}}) == {CPUS[-1]}
    assert tick_cpus({"plant": {CPUS[0]}, "rest": {CPUS[-1]}}) == {CPUS[0], CPUS[-1]}  # the firmware with the rest
    assert tick_cpus({}) == set(CPUS)
    assert tick_cpus({"plant": {CPUS[0]}, "rest": {CPUS[-1]}}, without=("firmware",)) == {CPUS[0]}
    assert tick_cpus({}, without=("plant", "firmware")) == set()


def test_a_tick_cpu_is_claimed_by_one_realtime_run_at_a_time(tmp_path):
    with claim_tick_cpus({0, 1}, directory=tmp_path):
        assert (tmp_path / "tloc-realtime-cpu1.lock").read_text() == f"{os.getpid()}\n"
        with pytest.raises(TickCpusTaken, match=rf"CPU 1 runs the plant and firmware of another realtime run "
                                                rf"\(launch PID {os.getpid()};"):
            with claim_tick_cpus({1, 2}, directory=tmp_path):
                pass
        with claim_tick_cpus({2}, directory=tmp_path):  # another CPU is free
            pass
    with claim_tick_cpus({1, 2}, directory=tmp_path):  # released at the end of the block ...
        pass
    with pytest.raises(RuntimeError, match="boom"), claim_tick_cpus({1}, directory=tmp_path):
        raise RuntimeError("boom")
    with claim_tick_cpus({1}, directory=tmp_path):  # ... also after an exception
        pass


def test_a_second_realtime_launch_on_the_same_cpus_is_refused_in_one_line(tmp_path):
    """TMPDIR: the claim files (and the run's socket directory) of this test only, not of a real run here."""
    env = {**os.environ, "TMPDIR": str(tmp_path)}
    with claim_tick_cpus({CPUS[-1]}, directory=tmp_path):
        done = subprocess.run([sys.executable, str(ROOT / "launch.py"), "--scenario", "a", "--mode", "realtime",
                               "--recordings", str(tmp_path / "recordings")], cwd=ROOT, env=env,
                              capture_output=True, text=True, timeout=120)
    assert done.returncode == 2 and done.stderr.count("\n") == 1, done.stderr
    assert done.stderr.startswith(f"python launch.py: error: CPU {CPUS[-1]} runs the plant and firmware of another "
                                  f"realtime run (launch PID {os.getpid()};"), done.stderr
    assert list((tmp_path / "recordings").iterdir()) == []  # refused before anything was made in it


def _holds_cpu_latency_request() -> bool:
    """Whether this process has /dev/cpu_dma_latency open (the kernel keeps the request while it does)."""
    fds = (Path(f"/proc/self/fd/{fd}") for fd in os.listdir("/proc/self/fd"))
    return any(fd.exists() and fd.resolve() == Path("/dev/cpu_dma_latency") for fd in fds)


def test_idle_cpus_awake_says_what_it_did_and_releases_the_request():
    with idle_cpus_awake(False) as what:
        assert what == "off"
    with idle_cpus_awake(True) as what:
        assert what == "held at 0 µs" or what.startswith("not available")
        if what == "held at 0 µs":
            assert _holds_cpu_latency_request()
    assert not _holds_cpu_latency_request()


def test_tick_priority_says_what_it_found_and_leaves_launch_as_it_was():
    assert tick_priority(False) == (None, "off")
    priority, said = tick_priority(True)
    assert (priority, said) == (TICK_PRIORITY, f"SCHED_FIFO {TICK_PRIORITY}") or (priority is None and "not permitted" in said)
    assert os.sched_getscheduler(0) == os.SCHED_OTHER  # tried on a thread of its own


@pytest.mark.skipif(os.geteuid() != 0, reason="needs root to drop to an unprivileged user")
def test_tick_priority_without_the_privilege_says_so():
    code = ("import os, resource, sys; sys.path.insert(0, sys.argv[1]); from nodes.run.placement import tick_priority\n"
            "resource.setrlimit(resource.RLIMIT_RTPRIO, (0, 0)); os.setgid(65534); os.setuid(65534)\n"
            "print(tick_priority(True))")  # imported first: the interpreter's files may be root's alone
    done_run = subprocess.run([sys.executable, "-c", code, str(ROOT)], capture_output=True, text=True, timeout=120)
    assert done_run.stdout.strip() == "(None, 'not permitted (Operation not permitted); normal scheduling')", done_run.stderr


def test_background_is_a_no_op_under_the_normal_policy_and_one_fifo_priority_lower_until_the_end_even_on_an_error():
    with background():
        assert os.sched_getscheduler(0) == os.SCHED_OTHER
    assert os.sched_getscheduler(0) == os.SCHED_OTHER
    if tick_priority(True)[0] is None:
        return  # SCHED_FIFO not permitted here: the rest needs it
    seen: list[int] = []

    def fifo_thread() -> None:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(TICK_PRIORITY - 1))
        with contextlib.suppress(KeyError), background():
            seen.extend((os.sched_getscheduler(0), os.sched_getparam(0).sched_priority))
            raise KeyError("inside")
        seen.extend((os.sched_getscheduler(0), os.sched_getparam(0).sched_priority))

    thread = threading.Thread(target=fifo_thread)
    thread.start()
    thread.join(timeout=60)
    assert seen == [os.SCHED_FIFO, TICK_PRIORITY - 2, os.SCHED_FIFO, TICK_PRIORITY - 1]


@pytest.mark.skipif(tick_priority(True)[0] is None, reason="SCHED_FIFO not permitted here")
def test_a_tick_child_runs_every_thread_under_sched_fifo(tmp_path):
    """The policy is set before exec, so the node's threads (Zenoh's, started later) inherit it."""
    from nodes.run.supervise import Child

    code = ("import os, threading; out = []\n"
            "t = threading.Thread(target=lambda: out.append(os.sched_getscheduler(0))); t.start(); t.join()\n"
            "print(os.sched_getscheduler(0) == os.SCHED_FIFO, out[0] == os.SCHED_FIFO, os.sched_getparam(0).sched_priority)")
    child = Child("plant", [sys.executable, "-c", code], tmp_path / "plant.log", fifo=TICK_PRIORITY)
    child.start(dict(os.environ))
    assert child.process.wait(timeout=60) == 0
    assert child.log_path.read_text().split() == ["True", "True", str(TICK_PRIORITY)]


def test_sleep_until_returns_at_the_time_not_before():
    """Measured side by side with a plain sleep to the same time, which is late by the timer's slack and wake-up.

    The best of 50 each: on a loaded host a preemption only adds lateness to either (medians of 1-14 ms
    at load averages near 12), while the best case is what the poll itself does.
    """
    poll, plain = [], []
    for _ in range(50):
        t = time.perf_counter() + 0.002
        sleep_until(t)
        now = time.perf_counter()
        assert now >= t
        poll.append(now - t)
        t = time.perf_counter() + 0.002
        time.sleep(t - time.perf_counter())
        plain.append(time.perf_counter() - t)
    # Measured (20 runs of 20 pairs, load averages 6-12): best poll 0.3-4.4 µs, best plain sleep 18-117 µs.
    # A poll no better than a plain sleep fails.
    assert min(poll) <= min(plain) / 4, (min(poll), min(plain))
    start = time.perf_counter()
    sleep_until(start - 1.0)  # in the past: at once
    assert time.perf_counter() - start < 0.01


def test_settle_after_warm_up_freezes_what_exists():
    try:
        settle_after_warm_up()
        assert gc.get_freeze_count() > 1000
    finally:
        gc.unfreeze()


def _command(tick: int, torque) -> pb.Command:
    return pb.Command(tick=tick, torque=list(torque))


def _state(tick: int) -> pb.State:
    return pb.State(tick=tick)


def test_the_monitor_wakes_only_for_what_the_result_needs():
    sc = scenario("batting")
    mon = RunMonitor(sc, sc.goal_ticks(), sc.end_tick)
    gates = mon.gates()
    wanted = [t for t in range(sc.end_tick + 1) if gates["state"](_state(t))]
    assert wanted == sc.goal_ticks()  # progress and timing come from the plant's Status
    assert gates["command"](_command(5, (1.0, -2.0, 0.0)))  # a new peak
    mon.peak_torque = np.array([1.0, 2.0, 0.0])
    assert not gates["command"](_command(6, (0.5, -2.0, 0.0)))
    assert gates["command"](_command(7, (0.0, 0.0, -0.1)))
    assert not gates["command"](_command(sc.end_tick, (9.0, 9.0, 9.0)))  # after the end: not part of the run


def test_lower_own_priority_reaches_every_thread():
    code = ("import os, sys, threading; sys.path.insert(0, sys.argv[1]); from nodes.run import supervise\n"
            "e = threading.Event(); t = threading.Thread(target=e.wait, args=(10,)); t.start()\n"
            "supervise.lower_own_priority(5)\n"
            "print(sorted({os.getpriority(os.PRIO_PROCESS, int(tid)) for tid in os.listdir('/proc/self/task')})); e.set()")
    # In a child process: niceness cannot be lowered again without privileges.
    done_run = subprocess.run([sys.executable, "-c", code, str(ROOT)], capture_output=True, text=True, timeout=120)
    base = os.getpriority(os.PRIO_PROCESS, 0)
    assert done_run.stdout.strip() == f"[{min(base + 5, 19)}]", done_run.stderr


@pytest.mark.skipif(not Path("/proc/self/autogroup").exists(), reason="no Linux autogroups here")
def test_an_observer_child_is_niced_in_its_own_session_group_too(tmp_path):
    """Each child runs in a session of its own, and Linux schedules sessions (autogroups) fairly first:
    a niced process in its own group would take as much CPU as the optimiser's group beside it. The
    observer's group gets its niceness, a control node's keeps 0."""
    from nodes.run.supervise import OBSERVER_NICE, Child

    code = "import os; print(open('/proc/self/autogroup').read().strip(), os.getpriority(os.PRIO_PROCESS, 0))"
    groups = {}
    for name, nice in (("recorder", OBSERVER_NICE), ("optimiser", 0)):
        child = Child(name, [sys.executable, "-c", code], tmp_path / f"{name}.log", nice=nice)
        child.start(dict(os.environ))
        assert child.process.wait(timeout=60) == 0
        groups[name] = child.log_path.read_text().split()  # "/autogroup-<id>", "nice", "<n>", "<niceness>"
    base = os.getpriority(os.PRIO_PROCESS, 0)
    assert groups["recorder"][1:] == ["nice", str(OBSERVER_NICE), str(min(base + OBSERVER_NICE, 19))]
    assert groups["optimiser"][1:3] == ["nice", "0"] and groups["recorder"][0] != groups["optimiser"][0]
    # The test's own process may sit in the kernel's default group, whose file reads empty (as under CI).
    own = open("/proc/self/autogroup").read().split()[:1]
    assert not set(own) & {groups["recorder"][0], groups["optimiser"][0]}


def test_the_monitor_reads_the_same_result_from_the_recording_as_from_the_bus(tmp_path):
    """Launch reads the result from the finished recording instead of following 1 kHz topics; the same
    messages give the same result either way."""
    sc = scenario("c")
    live = RunMonitor(sc, sc.goal_ticks(), sc.end_tick)
    for r in run_scenario("c"):
        topic = keys.parse_key(r.key)
        live.handle(Received(topic.topic, topic.message_class.decode(r.payload)))
    read = RunMonitor(sc, sc.goal_ticks(), sc.end_tick)
    read.take_recording(write_recording(tmp_path / "c.mcap", garbage=3), ROBOT, RUN_ID)
    assert read.complete and live.complete and read.rejected == 0  # garbage stays on the rejected channel
    assert goal_results(read) == goal_results(live)
    np.testing.assert_array_equal(read.peak_torque, live.peak_torque)
    assert read.peak_torque.max() > 0


def test_the_monitor_times_the_run_by_the_plants_status():
    """The real-time factor spans the plant's first RUNNING Status to its Status at the end tick: checked
    against the test's own clock readings around those two, 50 ms apart from the other Statuses."""
    sc = scenario("a")
    mon = RunMonitor(sc, sc.goal_ticks(), sc.end_tick)

    def plant(state, tick):
        h = msg.Header(robot="doggy", publisher="plant", sequence=tick)
        s = msg.Status(header=h, node="plant", state=state, counters={}, last_error="", sim_time_ns=tick * 1_000_000)
        mon.handle(Received("status", s))

    plant(msg.NodeState.WAITING, 0)
    time.sleep(0.05)
    assert mon.started_wall is None
    before_start = time.monotonic()
    plant(msg.NodeState.RUNNING, 0)
    after_start = time.monotonic()
    time.sleep(0.05)
    plant(msg.NodeState.RUNNING, 100)
    assert mon.last_tick == 100 and mon.ended_wall is None
    time.sleep(0.05)
    before_end = time.monotonic()
    plant(msg.NodeState.STOPPED, sc.end_tick)
    after_end = time.monotonic()
    # Timed from WAITING (0.15 s) or from tick 100 (0.05 s) instead of 0.10 s, the factor would be outside.
    sim_s = sc.end_tick * sc.params.timing.firmware_period_s
    assert sim_s / (after_end - before_start) <= mon.rtf() <= sim_s / (before_end - after_start)


def _status(node: str, counters: dict[str, int], state=msg.NodeState.STOPPED, last_error: str = "") -> Received:
    header = msg.Header(robot=ROBOT, publisher=node, sequence=10**6)
    return Received("status", msg.Status(header=header, node=node, state=state, counters=counters,
                                         last_error=last_error, sim_time_ns=0))


def test_a_run_is_complete_only_if_every_goal_was_planned_and_reached_under_control():
    """A clean run (the node logic in memory) has no failure; each way of going wrong is one reason."""
    sc = scenario("c")

    def monitor() -> RunMonitor:
        mon = RunMonitor(sc, sc.goal_ticks(), sc.end_tick)
        for r in run_scenario("c"):
            topic = keys.parse_key(r.key)
            mon.handle(Received(topic.topic, topic.message_class.decode(r.payload)))
        return mon

    clean = monitor()
    assert clean.failures() == [] and clean.status["optimiser"].counters["goals_planned"] == 1
    plant, optimiser = dict(clean.status["plant"].counters), dict(clean.status["optimiser"].counters)
    cases = [
        ("plant", {**plant, "ticks_without_command": 7, "firmware_lost": 1},
         "the plant applied zero torque on 7 ticks without a command (it lost the firmware 1 time)"),
        ("plant", {**plant, "unscheduled_commands": 3},
         "the firmware held safe (zero-torque) commands on 3 ticks after the first schedule (the plant's unscheduled_commands)"),
        ("optimiser", {**optimiser, "goals_missed": 2}, "the optimiser missed 2 goals (its last error: why)"),
        ("optimiser", {**optimiser, "goals_rejected": 1}, "the optimiser rejected 1 goal (its last error: why)"),
        ("optimiser", {**optimiser, "goals_planned": 0}, "the optimiser planned 0 of 1 goals"),
    ]
    for node, counters, reason in cases:
        mon = monitor()
        mon.handle(_status(node, counters, last_error="why"))
        assert mon.failures() == [reason]
    mon = monitor()
    mon.handle(_status("firmware", {}, msg.NodeState.FAILED, "broken"))
    del mon.states_at_goals[sc.goal_ticks()[0]]
    assert mon.failures() == ["node firmware reported FAILED: broken",
                              "goal 1 (T = 0.300 s) not reached: no State at T (the plant got to tick 300 of 300)"]


def test_two_runs_started_in_the_same_second_get_a_folder_each(tmp_path):
    """launch names a run's files by its start second and scenario; a second run in that second (or one whose
    recording or Rerun file is there) gets the next suffix, and its own log folder."""
    from nodes.run.supervise import claim_stem

    stems = [claim_stem(tmp_path, "20260101T000000Z-a", logs=True) for _ in range(3)]
    assert [s.name for s in stems] == ["20260101T000000Z-a", "20260101T000000Z-a-1", "20260101T000000Z-a-2"]
    assert all(Path(f"{s}-logs").is_dir() for s in stems)
    (tmp_path / "20260101T000001Z-b.mcap").write_bytes(b"")
    assert claim_stem(tmp_path, "20260101T000001Z-b", logs=False).name == "20260101T000001Z-b-1"
    assert not Path(f"{tmp_path}/20260101T000001Z-b-1-logs").exists()  # with --run-dir no folder is made
