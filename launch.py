#!/usr/bin/env python3
"""Start the whole distributed stack with one command, run a scenario to its end, report.

    python launch.py                          # scenario a, lockstep, embedded Zenoh peers on loopback
    python launch.py --scenario batting --json result.json
    python launch.py --scenario c --mode realtime

Every node (plant, firmware, optimiser, goal) runs as its own process and
talks over Eclipse Zenoh in peer mode: launch listens on one loopback
endpoint, every node connects to it and gossip completes the mesh; no router
is needed, multicast scouting is off. launch waits until all nodes are alive
(liveliness tokens), lets the goal node start the scenario, follows the run,
stops every child at the end or on Ctrl-C, and prints desired versus reached
bat position and velocity at each goal time T.

Exit codes: 0 the run completed; 1 a node failed or the run did not
complete; 2 bad command line; 130 interrupted.
"""

from __future__ import annotations

import argparse
import contextlib
import datetime as _dt
import json
import os
import platform
import random
import signal
import socket
import struct
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator

ROOT = Path(__file__).resolve().parent
sys.path.insert(0, str(ROOT))

import nodes  # noqa: E402,F401  (first: one BLAS thread and one Zenoh runtime thread, before numpy and zenoh load)
import numpy as np  # noqa: E402
from nodes.scenarios import SCENARIOS, Scenario, scenario  # noqa: E402
from nodes.transport import BusConfig, PeerAlive, PeerLost, Received, Rejected, ZenohTransport  # noqa: E402
from nodes.mcap_io import NotMcapError, Recording  # noqa: E402
from protocol import keys  # noqa: E402
from protocol.messages import NodeState, ProtocolError  # noqa: E402

NODES = ("plant", "firmware", "optimiser", "goal")
EXIT_OK, EXIT_FAILED, EXIT_USAGE, EXIT_INTERRUPTED = 0, 1, 2, 130


def _die_with_parent() -> None:
    """In the child, before exec: ask Linux for SIGTERM when the parent (launch) dies."""
    if sys.platform.startswith("linux"):
        import ctypes

        PR_SET_PDEATHSIG = 1
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGTERM)


def cpu_placement(spec: str) -> dict[str, set[int]]:
    """Which CPUs each process may use, by process name ("rest": everyone not named), or {} for the OS to decide.

    ``spec`` is "off", "auto", or explicit, e.g. "plant=1;firmware=0;rest=0".

    "auto" puts the processes of a tick (plant and firmware) on the last CPU
    and everything else (the optimiser, launch, the goal node, the recorder,
    the viewer) on the others. A tick is a chain of hand-offs (plant →
    firmware → plant) in which one process works at a time: between
    processes on one CPU a hand-off is a context switch, between CPUs a
    cross-CPU wake-up, which costs far more on this VM (a bare Zenoh round
    trip: 52-59 µs on one CPU, 176-324 µs across two). The optimiser joins
    the chain only at update ticks (20 per second); when it still received
    every state, lockstep batting ran 12 % faster with it on the other CPU
    (median RTF 1.42 vs 1.27, five runs each), and in realtime it computes
    while the chain runs. It now hears only the update ticks' states
    (update_state) and stays on the other CPU. Measured with
    benchmarks/bench_stack.py: see the README.
    """
    if spec == "off" or not hasattr(os, "sched_getaffinity"):
        return {}
    cpus = sorted(os.sched_getaffinity(0))
    if spec == "auto":
        if len(cpus) < 2:
            return {}
        return {name: {cpus[-1]} for name in TICK_PROCESSES} | {"rest": set(cpus[:-1])}
    placement: dict[str, set[int]] = {}
    for item in spec.split(";"):
        name, _, values = item.partition("=")
        try:
            chosen = {int(c) for c in values.split(",")}
        except ValueError:
            chosen = set()
        if not name.strip() or not chosen or not chosen <= set(cpus):
            raise ValueError(f"--cpus: expected auto, off or NAME=CPU[,CPU...][;NAME=...] with CPUs from {cpus}, got {item!r}")
        placement[name.strip()] = chosen
    return placement


CONTROL_NODES = ("plant", "firmware", "optimiser")
OBSERVER_NICE = 10
"""Niceness added to the children outside the control loop (recorder, viewer, goal): they may lag a
few ms behind, the optimiser sharing their CPU in realtime may not. With equal niceness an update of
~5 ms CPU took 27 ms of wall time in realtime batting, time-sliced with the recorder. (Not launch
itself until every child has started: Linux niceness is per thread and inherited, so a reniced
launch would start the control nodes reniced too.)"""


def lower_own_priority(nice: int) -> None:
    """Add ``nice`` to the niceness of every thread of this process (Zenoh's included; Linux), or of the process."""
    try:
        threads = [int(tid) for tid in os.listdir("/proc/self/task")]
    except OSError:
        os.nice(nice)
        return
    for tid in threads:
        try:
            os.setpriority(os.PRIO_PROCESS, tid, os.getpriority(os.PRIO_PROCESS, tid) + nice)
        except OSError:  # the thread has ended
            pass


TICK_PROCESSES = ("plant", "firmware")


@contextlib.contextmanager
def idle_cpus_awake(enabled: bool) -> Iterator[str]:
    """Hold Linux's CPU wake-up latency request at 0 µs (PM QoS) while the block runs, as cyclictest does.

    An idle CPU then polls instead of halting. On a VM a halted virtual CPU
    is descheduled by the host, and waking it for the next message of a tick
    took ~100 µs more here (a Zenoh round trip across CPUs: 169 µs median,
    84 µs with the request held). The request ends when the file is closed,
    so nothing outlives the run. Yields what happened, for the log.
    """
    if not enabled:
        yield "off"
        return
    try:
        fd = os.open("/dev/cpu_dma_latency", os.O_WRONLY)
    except OSError as error:
        yield f"not available ({error.strerror}); idle CPUs may halt between messages"
        return
    try:
        os.write(fd, struct.pack("i", 0))
        yield "held at 0 µs"
    finally:
        os.close(fd)


def format_placement(placement: dict[str, set[int]]) -> str:
    if not placement:
        return "as the OS decides"
    return ", ".join(f"{name} on {','.join(map(str, sorted(cpus)))}" for name, cpus in placement.items())


def stop_process(process: subprocess.Popen, timeout: float = 5.0) -> None:
    """SIGTERM, then SIGKILL after ``timeout`` [s]: by PID, never by name."""
    if process.poll() is not None:
        return
    process.send_signal(signal.SIGTERM)
    try:
        process.wait(timeout)
    except subprocess.TimeoutExpired:
        process.kill()
        process.wait(timeout)


def free_port() -> int:
    """A loopback TCP port nobody listens on right now, below Linux's ephemeral range.

    Nodes listen on port 0, which the kernel serves from the ephemeral range
    (32768 and up); a port picked there and released could be handed to such a
    listener before its intended owner binds it. Random picks below that range
    avoid the race.
    """
    rng = random.Random()
    for _ in range(200):
        port = rng.randrange(20000, 32768)
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
            try:
                s.bind(("127.0.0.1", port))
            except OSError:
                continue
            return port
    raise RuntimeError("no free loopback port found in 20000-32767")


@dataclass
class Child:
    name: str
    argv: list[str]
    log_path: Path
    process: subprocess.Popen | None = None
    cpus: set[int] | None = None  # CPU affinity, None: any
    nice: int = 0  # added to the scheduling niceness

    def _before_exec(self) -> None:
        _die_with_parent()
        if self.cpus:
            os.sched_setaffinity(0, self.cpus)  # before exec: every thread of the node inherits it
        if self.nice:
            os.nice(self.nice)

    def start(self, env: dict[str, str]) -> None:
        self.log_path.parent.mkdir(parents=True, exist_ok=True)
        with self.log_path.open("w") as log:
            # A new session: Ctrl-C reaches launch only, which then stops the children in order.
            # And a child gets SIGTERM if launch itself dies (Linux), so none is ever left behind.
            self.process = subprocess.Popen(self.argv, cwd=ROOT, env=env, stdout=log, stderr=subprocess.STDOUT,
                                            stdin=subprocess.DEVNULL, start_new_session=True,
                                            preexec_fn=self._before_exec)

    def returncode(self) -> int | None:
        return None if self.process is None else self.process.poll()

    def stop(self, timeout: float = 5.0) -> None:
        if self.process is not None:
            stop_process(self.process, timeout)

    def tail(self, lines: int = 15) -> str:
        try:
            return "\n".join(self.log_path.read_text(errors="replace").splitlines()[-lines:])
        except OSError:
            return ""


@dataclass
class RunMonitor:
    """What launch learns from the bus while the run goes on."""

    scenario: Scenario
    goal_ticks: list[int]
    end_tick: int
    states_at_goals: dict[int, Any] = field(default_factory=dict)
    last_tick: int = -1
    peak_torque: np.ndarray = field(default_factory=lambda: np.zeros(3))
    status: dict[str, Any] = field(default_factory=dict)
    alive: set[str] = field(default_factory=set)
    lost: list[str] = field(default_factory=list)
    rejected: int = 0
    started_wall: float | None = None
    ended_wall: float | None = None
    failed: list[str] = field(default_factory=list)

    def handle(self, event) -> None:
        if isinstance(event, PeerAlive):
            self.alive.add(event.node)
        elif isinstance(event, PeerLost):
            self.alive.discard(event.node)
            if self.started_wall is not None and self.ended_wall is None and event.node != "goal":
                self.lost.append(event.node)  # during the run; the goal node leaves once it has started it
        elif isinstance(event, Rejected):
            self.rejected += 1
        elif isinstance(event, Received):
            if event.topic == "status":
                self.status[event.message.node] = event.message
                if event.message.node == "plant":
                    self._follow_plant(event.message)
            else:
                self.take(event.topic, event.message)

    def _follow_plant(self, status) -> None:
        """Progress and the run's wall-clock span, from the plant's Status: it reports when the clock
        starts (RUNNING at tick 0), every 100 ticks, and when it reaches the end tick."""
        now = time.monotonic()
        tick = status.sim_time_ns // self.scenario.params.timing.firmware_period_ns
        if status.state == NodeState.RUNNING and self.started_wall is None:
            self.started_wall = now
        self.last_tick = max(self.last_tick, tick)
        if tick >= self.end_tick and self.started_wall is not None and self.ended_wall is None:
            self.ended_wall = now

    def take(self, topic: str, message) -> None:
        """A State or Command for the result: from the bus, or read back from the recording."""
        if topic == "state" and message.tick in self.goal_ticks:
            self.states_at_goals[message.tick] = message
        elif topic == "command" and message.tick < self.end_tick:
            self.peak_torque = np.maximum(self.peak_torque, np.abs(message.torque))

    def take_recording(self, path: Path, robot: str) -> None:
        """The result's states and commands from a finished recording (every message, as it was on the bus).

        Launch then needs no subscription to the 1 kHz topics during the run: every subscriber session
        costs the publishing plant or firmware a serialisation and a loopback write per message.
        """
        wanted = {keys.state(robot): "state", keys.command(robot): "command"}
        for item in Recording(path).messages():
            topic = wanted.get(item.key)
            if topic is None:
                continue
            try:
                self.take(topic, keys.TOPIC_MESSAGES[topic].decode(item.data))
            except ProtocolError:
                self.rejected += 1  # the recorder keeps what it could not decode on its own channels: not expected here

    def gates(self) -> dict[str, Any]:
        """What launch needs of the 1 kHz topics when it follows them live (no recording): the states of
        goal ticks and commands that raise the peak torque; the rest never wakes it."""
        goal_ticks = set(self.goal_ticks)
        return {
            "state": lambda m: m.tick in goal_ticks,
            "command": lambda m: m.tick < self.end_tick and bool(np.any(np.abs(m.torque) > self.peak_torque)),
        }

    @property
    def complete(self) -> bool:
        return all(t in self.states_at_goals for t in self.goal_ticks)

    def rtf(self) -> float | None:
        if self.started_wall is None or self.ended_wall is None or self.ended_wall <= self.started_wall:
            return None
        return self.end_tick * self.scenario.params.timing.firmware_period_s / (self.ended_wall - self.started_wall)


def goal_results(mon: RunMonitor) -> list[dict[str, Any]]:
    out = []
    for g, tick in zip(mon.scenario.goals, mon.goal_ticks):
        s = mon.states_at_goals.get(tick)
        row: dict[str, Any] = {"T_s": g.T_s, "tick": tick, "desired_position_m": list(g.p_m), "desired_velocity_mps": list(g.v_mps)}
        if s is not None:
            row.update(
                reached_position_m=s.bat_position.tolist(),
                reached_velocity_mps=s.bat_velocity.tolist(),
                position_error_m=float(np.linalg.norm(s.bat_position - np.asarray(g.p_m))),
                velocity_error_mps=float(np.linalg.norm(s.bat_velocity - np.asarray(g.v_mps))),
                final_state=s.x.tolist(),
            )
        out.append(row)
    return out


def format_results(rows: list[dict[str, Any]]) -> str:
    def vec(v, scale=1.0, digits=1):
        return "(" + ", ".join(f"{x * scale:.{digits}f}" for x in v) + ")"

    lines = [f"{'goal':>4} {'T [s]':>6}  {'desired p [mm]':<24} {'reached p [mm]':<26} {'|Δp| [mm]':>9}  "
             f"{'desired v [m/s]':<22} {'reached v [m/s]':<26} {'|Δv| [m/s]':>10}"]
    for i, r in enumerate(rows, start=1):
        if "reached_position_m" not in r:
            lines.append(f"{i:>4} {r['T_s']:>6.3f}  not reached: the run ended before T")
            continue
        lines.append(
            f"{i:>4} {r['T_s']:>6.3f}  {vec(r['desired_position_m'], 1e3):<24} {vec(r['reached_position_m'], 1e3, 2):<26} "
            f"{r['position_error_m'] * 1e3:>9.3f}  {vec(r['desired_velocity_mps'], 1, 3):<22} "
            f"{vec(r['reached_velocity_mps'], 1, 4):<26} {r['velocity_error_mps']:>10.5f}"
        )
    return "\n".join(lines)


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(
        prog="python launch.py",
        description=__doc__.split("\n\n")[0] + " Every node is its own process; they talk over Eclipse Zenoh.",
        epilog=("Nodes on other hosts: start them with python -m nodes.<name> --connect tcp/<this host>:<port>, "
                "or give --zenoh-config with a router's endpoint. Inject a disturbance into a running stack with "
                "python -m nodes.disturb --torque 10 0 2 --at 0.054 --connect <the endpoint launch prints>."),
    )
    parser.add_argument("--scenario", default="a", choices=SCENARIOS,
                        help="a, b, c, elasticity, friction (the paper's Section 8) or batting (8.5) (default: %(default)s)")
    parser.add_argument("--mode", default="lockstep", choices=("lockstep", "realtime"),
                        help="lockstep: deterministic, as fast as the machine allows; realtime: 1 kHz wall clock (default: %(default)s)")
    parser.add_argument("--latency-ms", type=int,
                        help="a schedule built from the state at t applies from t + this; in lockstep a simulated delay "
                             "(default 0), in realtime the optimiser's planning budget: it plans from where the running "
                             "policy will have brought the robot by then, so a schedule that arrives in time fits (default 10)")
    parser.add_argument("--robot", default="doggy", help="robot name; all keys are tloc/<robot>/... (default: %(default)s)")
    parser.add_argument("--port", type=int, default=0, help="loopback port launch listens on (default: a free one)")
    parser.add_argument("--listen", action="append", metavar="ENDPOINT",
                        help="endpoint(s) launch listens on instead of tcp/127.0.0.1:<port> (e.g. tcp/0.0.0.0:7447 for other hosts)")
    parser.add_argument("--connect", action="append", metavar="ENDPOINT", help="extra peer/router endpoint(s) every process connects to")
    parser.add_argument("--zenoh-config", type=Path, metavar="FILE", help="Zenoh JSON5 config every process starts from")
    parser.add_argument("--json", type=Path, metavar="FILE", help="write the result (experiments' keys plus per-node counters)")
    parser.add_argument("--record", action=argparse.BooleanOptionalAction, default=True,
                        help="record every message into recordings/<UTC time>-<scenario>.mcap with nodes.recorder (default: on)")
    parser.add_argument("--viewer", action="store_true",
                        help="also run the live Rerun viewer node, saving recordings/<UTC time>-<scenario>.rrd (open it with: rerun FILE)")
    parser.add_argument("--recordings", type=Path, default=ROOT / "recordings", metavar="DIR",
                        help="where the .mcap (and .rrd) go (default: recordings/ of this checkout)")
    parser.add_argument("--run-dir", type=Path, help="where node logs go (default: <recordings>/<UTC time>-<scenario>-logs)")
    parser.add_argument("--start-timeout-s", type=float, default=180.0,
                        help="give up if the nodes are not all alive by then (first run compiles; default: %(default)s)")
    parser.add_argument("--run-timeout-s", type=float, default=600.0, help="give up if the run has not ended by then (default: %(default)s)")
    parser.add_argument("--no-progress", action="store_true", help="no progress line")
    parser.add_argument("--cpus", default="auto", metavar="auto|off|NAME=CPUS;...",
                        help="CPU affinity of the processes: auto (measured best on 2 cores), off (the OS decides), or "
                             "explicit, e.g. 'plant=1;firmware=0;rest=0' (rest: every process not named, launch included) "
                             "(default: %(default)s)")
    parser.add_argument("--hold-cpus-awake", action=argparse.BooleanOptionalAction, default=True,
                        help="during the run, ask Linux to keep idle CPUs polling rather than halting (PM QoS "
                             "/dev/cpu_dma_latency = 0, as cyclictest does; needs root, skipped otherwise): a message "
                             "then wakes its receiver ~100 µs sooner on a VM (default: on)")
    args = parser.parse_args(argv)
    try:
        args.placement = cpu_placement(args.cpus)
    except ValueError as error:
        parser.error(str(error))
    if args.latency_ms is None:
        args.latency_ms = 10 if args.mode == "realtime" else 0
    if args.latency_ms < 0:
        parser.error(f"--latency-ms: expected >= 0, got {args.latency_ms}")
    return args


def node_commands(args: argparse.Namespace, bus: BusConfig, endpoint: str,
                  observer_endpoints: tuple[str, ...] = ()) -> dict[str, list[str]]:
    # Every node connects to the observers (recorder, viewer) directly: reached only through
    # gossip, an observer would miss what a node publishes in its first milliseconds.
    child_bus = BusConfig(robot=args.robot, listen=("tcp/127.0.0.1:0",),
                          connect=(endpoint, *observer_endpoints, *bus.connect), config_file=args.zenoh_config)
    common = child_bus.as_args()
    mode = ["--mode", args.mode]
    py = [sys.executable, "-m"]
    return {
        "plant": [*py, "nodes.plant", *common, *mode, "--scenario", args.scenario],
        "firmware": [*py, "nodes.firmware", *common, *mode, "--latency-ms", str(args.latency_ms)],
        "optimiser": [*py, "nodes.optimiser", *common, *mode, "--latency-ms", str(args.latency_ms)],
        "goal": [*py, "nodes.goal", *common, "--scenario", args.scenario],
    }


def observer_commands(args: argparse.Namespace, bus: BusConfig, endpoint: str, endpoints: dict[str, str],
                      stem: Path) -> dict[str, list[str]]:
    """The recorder (MCAP) and the live viewer (Rerun .rrd), each listening on its own endpoint."""
    def common(name: str) -> list[str]:
        return BusConfig(robot=args.robot, listen=(endpoints[name],), connect=(endpoint, *bus.connect),
                         config_file=args.zenoh_config).as_args()

    commands = {}
    if "recorder" in endpoints:
        commands["recorder"] = [sys.executable, "-m", "nodes.recorder", *common("recorder"), "--scenario", args.scenario,
                                "--file", str(stem.with_suffix(".mcap"))]
    if "viewer" in endpoints:
        commands["viewer"] = [sys.executable, "-m", "nodes.viewer", *common("viewer"), "--save", str(stem.with_suffix(".rrd"))]
    return commands


def _wait_alive(name: str, mon: RunMonitor, transport: ZenohTransport, child: Child, timeout_s: float) -> bool:
    """Wait for an observer's liveliness token (declared once it is ready)."""
    deadline = time.monotonic() + timeout_s
    while name not in mon.alive:
        if child.returncode() is not None or time.monotonic() > deadline:
            print(f"the {name} did not come up within {timeout_s:.0f} s; its log ends:\n{child.tail()}", file=sys.stderr)
            return False
        event = transport.receive(0.05)
        if event is not None:
            mon.handle(event)
    return True


def _recording_path(recorder: Child) -> Path:
    # The recorder prints "recording to <path>" (a suffix may have been added) before it declares its token.
    lines = recorder.log_path.read_text(errors="replace").splitlines()
    return Path(next(line for line in lines if line.startswith("recording to ")).removeprefix("recording to "))


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    sc = scenario(args.scenario)
    port = args.port or free_port()
    listen = tuple(args.listen or (f"tcp/127.0.0.1:{port}",))
    bus = BusConfig(robot=args.robot, listen=listen, connect=tuple(args.connect or ()), config_file=args.zenoh_config)
    endpoint = listen[0].replace("0.0.0.0", "127.0.0.1")
    stamp = _dt.datetime.now(_dt.timezone.utc).strftime("%Y%m%dT%H%M%SZ")
    args.recordings.mkdir(parents=True, exist_ok=True)
    run_dir = args.run_dir or args.recordings / f"{stamp}-{sc.name}-logs"
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    observers = [name for name, on in (("recorder", args.record), ("viewer", args.viewer)) if on]
    observer_endpoints = {name: f"tcp/127.0.0.1:{free_port()}" for name in observers}
    stem = args.recordings / f"{stamp}-{sc.name}"
    commands = {**observer_commands(args, bus, endpoint, observer_endpoints, stem),
                **node_commands(args, bus, endpoint, tuple(observer_endpoints.values()))}
    placement = args.placement
    children = {name: Child(name, argv_, run_dir / f"{name}.log", cpus=placement.get(name, placement.get("rest")),
                            nice=0 if name in CONTROL_NODES else OBSERVER_NICE)
                for name, argv_ in commands.items()}
    if own_cpus := placement.get("launch", placement.get("rest")):
        os.sched_setaffinity(0, own_cpus)
    recording: Path | None = None

    mon = RunMonitor(sc, sc.goal_ticks(), sc.end_tick)
    # With a recording the result is read from it at the end; only without one does launch follow the 1 kHz topics.
    live = ("status",) if "recorder" in observers else ("state", "command", "status")
    transport = ZenohTransport(bus, "launch", subscribe=live, watch=True, gates={t: g for t, g in mon.gates().items() if t in live})
    print(f"tloc: scenario {sc.name} ({sc.description}), {args.mode}, robot {args.robot!r}; bus endpoint {endpoint}")
    print(f"      node logs in {run_dir}")
    code = EXIT_FAILED
    interrupted = False
    t_launch = time.monotonic()
    previous_sigint = signal.getsignal(signal.SIGINT)

    def _interrupt(signum, frame):  # noqa: ARG001
        raise KeyboardInterrupt

    signal.signal(signal.SIGINT, _interrupt)
    signal.signal(signal.SIGTERM, _interrupt)
    awake = contextlib.ExitStack()
    try:
        print(f"      CPUs: {format_placement(placement)}; idle CPUs awake: "
              f"{awake.enter_context(idle_cpus_awake(args.hold_cpus_awake))}")
        # Observers first, alive before anything else starts, so that they miss nothing.
        for name in (*observers, *NODES):
            children[name].start(env)
            # Who is who, for tests and people that want to stop or kill one node.
            (run_dir / "pids.json").write_text(json.dumps({n: c.process.pid for n, c in children.items() if c.process}))
            if name in observers:
                if not _wait_alive(name, mon, transport, children[name], args.start_timeout_s):
                    break
                if name == "recorder":
                    recording = _recording_path(children["recorder"])
                    print(f"      recording to {recording}")
                else:
                    print(f"      Rerun view saved to {stem.with_suffix('.rrd')} at the end")
        else:
            lower_own_priority(OBSERVER_NICE)  # launch watches, like the recorder; every child has started
            code = _follow(args, mon, transport, children, t_launch)
    except KeyboardInterrupt:
        interrupted = True
        print("\ninterrupted: stopping the nodes …", file=sys.stderr)
        code = EXIT_INTERRUPTED
    finally:
        for name in ("goal", "firmware", "optimiser", "plant"):  # the firmware first: it watches the optimiser
            children[name].stop()
        _drain(mon, transport, 0.3)
        for name in ("viewer", "recorder"):  # last: they record everyone's final Status; finishing files takes a moment
            if name in children:
                children[name].stop(timeout=15.0)
        _drain(mon, transport, 0.3)
        transport.close()
        awake.close()
        signal.signal(signal.SIGINT, previous_sigint)
    if recording is not None and recording.exists():
        try:
            mon.take_recording(recording, args.robot)
        except NotMcapError as error:
            print(f"cannot read the result from the recording: {error}", file=sys.stderr)
    if code == EXIT_OK and not mon.complete:
        code = EXIT_FAILED  # a goal's state is missing
    rerun_file = stem.with_suffix(".rrd") if "viewer" in children and stem.with_suffix(".rrd").exists() else None
    return _report(args, sc, mon, children, code, interrupted, time.monotonic() - t_launch, run_dir, recording, rerun_file)


def _drain(mon: RunMonitor, transport: ZenohTransport, seconds: float) -> None:
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        event = transport.receive(0.02)
        if event is not None:
            mon.handle(event)


def _follow(args, mon: RunMonitor, transport: ZenohTransport, children: dict[str, Child], t_launch: float) -> int:
    """Wait for liveliness, then follow the run until the plant is done; EXIT_OK or EXIT_FAILED."""
    needed = set(NODES)
    failed = mon.failed
    last_print = 0.0
    while True:
        event = transport.receive(0.05)
        if event is not None:
            mon.handle(event)
        now = time.monotonic()
        for name, child in children.items():
            rc = child.returncode()
            if rc is None or (name == "goal" and rc == 0) or name in failed:
                continue
            if name == "plant" and rc == 0:
                _drain(mon, transport, 0.3)
                return EXIT_OK if not failed else EXIT_FAILED  # and if the result is complete: checked at the end
            failed.append(name)
            print(f"\nnode {name} exited with code {rc}; its log ends:\n{child.tail()}", file=sys.stderr)
            if name in ("plant", "goal"):
                return EXIT_FAILED  # nothing can go on without them
            # Without the optimiser the firmware keeps the last schedule; without the firmware
            # the plant applies zero torque: the run goes on, and the result says what happened.
        if mon.started_wall is None:
            if now - t_launch > args.start_timeout_s:
                missing = sorted(needed - mon.alive)
                print(f"the stack did not start within {args.start_timeout_s:.0f} s (not alive: {missing or 'none'})", file=sys.stderr)
                return EXIT_FAILED
        elif now - mon.started_wall > args.run_timeout_s:
            print(f"the run did not end within {args.run_timeout_s:.0f} s (at tick {mon.last_tick})", file=sys.stderr)
            return EXIT_FAILED
        if not args.no_progress and now - last_print > 1.0 and mon.started_wall is not None and mon.last_tick > 0:
            last_print = now
            t = max(mon.last_tick, 0) * 1e-3
            elapsed = max(now - mon.started_wall, 1e-9)
            print(f"\r  t = {t:6.3f} s of {mon.end_tick * 1e-3:.3f} s   real-time factor {t / elapsed:5.2f}",
                  end="", file=sys.stderr, flush=True)


def _report(args, sc: Scenario, mon: RunMonitor, children: dict[str, Child], code: int, interrupted: bool,
            wall_s: float, run_dir: Path, recording: Path | None, rerun_file: Path | None) -> int:
    if not args.no_progress:
        print(file=sys.stderr)
    rows = goal_results(mon)
    print(format_results(rows))
    rtf = mon.rtf()
    print(f"peak |u| per axis: ({', '.join(f'{u:.1f}' for u in mon.peak_torque)}) N m"
          + (f"; real-time factor {rtf:.2f}" if rtf else ""))
    node_reports = {name: {"state": NodeState(s.state).name, "counters": dict(s.counters), "last_error": s.last_error}
             for name, s in sorted(mon.status.items())}
    for name, info in node_reports.items():
        # Per-topic detail (keys with a dot, e.g. the recorder's "state.bytes") stays in the JSON.
        counters = ", ".join(f"{k} {v}" for k, v in sorted(info["counters"].items()) if "." not in k)
        print(f"  {name:<9} {info['state']:<8} {counters}" + (f"  last error: {info['last_error']}" if info["last_error"] else ""))
    exit_codes = {name: child.returncode() for name, child in children.items()}
    if mon.lost:
        print(f"liveliness lost during the run: {mon.lost}")
    reached = [r for r in rows if "reached_position_m" in r]
    if args.json:
        worst = max(reached, key=lambda r: r["position_error_m"]) if reached else {}
        result = {
            **worst,
            "peak_torque_nm": mon.peak_torque.tolist(),
            "goals": rows,
            "mode": args.mode,
            "latency_ms": args.latency_ms,
            "real_time_factor": rtf,
            "wall_s": wall_s,
            "completed": mon.complete and children["plant"].returncode() == 0,
            "interrupted": interrupted,
            "nodes": node_reports,
            "exit_codes": exit_codes,
            "failed_nodes": mon.failed,
            "rejected_by_launch": mon.rejected,
            "recording": str(recording) if recording else None,
            "rerun_file": str(rerun_file) if rerun_file else None,
            "machine": {"platform": platform.platform(), "cpus": os.cpu_count()},
        }
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({"experiments": {sc.name: result}}, indent=2))
        print(f"result written to {args.json}")
    print(f"node logs: {run_dir}")
    if recording is not None:
        print(f"recording: {recording}  (replay: python -m nodes.replay {recording}; figures: python -m nodes.report {recording})")
    if rerun_file is not None:
        print(f"Rerun view: {rerun_file}  (open it with: rerun {rerun_file})")
    if mon.failed:
        print(f"failed nodes: {mon.failed}")
    if code == EXIT_OK:
        print(f"run complete: {len(reached)} of {len(rows)} goals reached in {wall_s:.1f} s")
    return code


if __name__ == "__main__":
    sys.exit(main())
