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
import secrets
import signal
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent
sys.path.insert(0, str(ROOT))

import nodes  # noqa: E402,F401  (first: one BLAS thread and one Zenoh runtime thread, before numpy and zenoh load)
from nodes.bus.transport import BusConfig, ZenohTransport, run_id_argument  # noqa: E402
from nodes.logs.mcap_file import NotMcapError  # noqa: E402
from nodes.run.monitor import (EXIT_FAILED, EXIT_INTERRUPTED, EXIT_OK, NODES, RunMonitor, drain,  # noqa: E402
                               follow, wait_alive)
from nodes.run.placement import cpu_placement, format_placement, idle_cpus_awake  # noqa: E402
from nodes.run.results import report  # noqa: E402
from nodes.run.scenarios import SCENARIOS, scenario  # noqa: E402
from nodes.run.supervise import CONTROL_NODES, OBSERVER_NICE, Child, free_port, lower_own_priority  # noqa: E402


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(
        prog="python launch.py",
        description=__doc__.split("\n\n")[0] + " Every node is its own process; they talk over Eclipse Zenoh.",
        epilog=("Nodes on other hosts: start them with python -m nodes.<name> --connect tcp/<this host>:<port>, "
                "or give --zenoh-config with a router's endpoint. Inject a disturbance into a running stack with "
                "python -m nodes.disturb --torque 10 0 2 --at 0.054 --connect <the endpoint launch prints> "
                "--run-id <the run id launch prints>."),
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
    parser.add_argument("--run-id", type=run_id_argument, metavar="ID",
                        help="the run's id, in every message; every node drops messages of other runs (a replay, another "
                             "stack, an old process) (default: drawn at random)")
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
    if args.run_id == 0:
        parser.error("--run-id: expected an id >= 1 (0 means no run), got 0")
    args.run_id = args.run_id or secrets.randbits(64) or 1
    return args


def node_commands(args: argparse.Namespace, bus: BusConfig, endpoint: str,
                  observer_endpoints: tuple[str, ...] = ()) -> dict[str, list[str]]:
    # Every node connects to the observers (recorder, viewer) directly: reached only through
    # gossip, an observer would miss what a node publishes in its first milliseconds.
    child_bus = BusConfig(robot=args.robot, listen=("tcp/127.0.0.1:0",),
                          connect=(endpoint, *observer_endpoints, *bus.connect), config_file=args.zenoh_config,
                          run_id=bus.run_id)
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
                         config_file=args.zenoh_config, run_id=bus.run_id).as_args()

    commands = {}
    if "recorder" in endpoints:
        commands["recorder"] = [sys.executable, "-m", "nodes.recorder", *common("recorder"), "--scenario", args.scenario,
                                "--file", str(stem.with_suffix(".mcap"))]
    if "viewer" in endpoints:
        commands["viewer"] = [sys.executable, "-m", "nodes.viewer", *common("viewer"), "--save", str(stem.with_suffix(".rrd"))]
    return commands


def _recording_path(recorder: Child) -> Path:
    # The recorder prints "recording to <path>" (a suffix may have been added) before it declares its token.
    lines = recorder.log_path.read_text(errors="replace").splitlines()
    return Path(next(line for line in lines if line.startswith("recording to ")).removeprefix("recording to "))


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    sc = scenario(args.scenario)
    port = args.port or free_port()
    listen = tuple(args.listen or (f"tcp/127.0.0.1:{port}",))
    bus = BusConfig(robot=args.robot, listen=listen, connect=tuple(args.connect or ()), config_file=args.zenoh_config,
                    run_id=args.run_id)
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

    mon = RunMonitor(sc, sc.goal_ticks(), sc.end_tick, nodes=frozenset(commands))
    # With a recording the result is read from it at the end; only without one does launch follow the 1 kHz topics.
    live = ("status",) if "recorder" in observers else ("state", "command", "status")
    transport = ZenohTransport(bus, "launch", subscribe=live, watch=True, gates={t: g for t, g in mon.gates().items() if t in live})
    print(f"tloc: scenario {sc.name} ({sc.description}), {args.mode}, robot {args.robot!r}; bus endpoint {endpoint}; "
          f"run id {args.run_id}")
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
                if not wait_alive(name, mon, transport, children[name], args.start_timeout_s):
                    break
                if name == "recorder":
                    recording = _recording_path(children["recorder"])
                    print(f"      recording to {recording}")
                else:
                    print(f"      Rerun view saved to {stem.with_suffix('.rrd')} at the end")
        else:
            lower_own_priority(OBSERVER_NICE)  # launch watches, like the recorder; every child has started
            code = follow(args, mon, transport, children, t_launch)
    except KeyboardInterrupt:
        interrupted = True
        print("\ninterrupted: stopping the nodes …", file=sys.stderr)
        code = EXIT_INTERRUPTED
    finally:
        for name in ("goal", "firmware", "optimiser", "plant"):  # the firmware first: it watches the optimiser
            children[name].stop()
        drain(mon, transport, 0.3)
        for name in ("viewer", "recorder"):  # last: they record everyone's final Status; finishing files takes a moment
            if name in children:
                children[name].stop(timeout=15.0)
        drain(mon, transport, 0.3)
        mon.bus_counters = dict(transport.counters)
        transport.close()
        awake.close()
        signal.signal(signal.SIGINT, previous_sigint)
    if recording is not None and recording.exists():
        try:
            mon.take_recording(recording, args.robot, args.run_id)
        except NotMcapError as error:
            print(f"cannot read the result from the recording: {error}", file=sys.stderr)
    if code == EXIT_OK and not mon.complete:
        code = EXIT_FAILED  # a goal's state is missing
    rerun_file = stem.with_suffix(".rrd") if "viewer" in children and stem.with_suffix(".rrd").exists() else None
    return report(args, sc, mon, children, code, interrupted, time.monotonic() - t_launch, run_dir, recording, rerun_file)



if __name__ == "__main__":
    sys.exit(main())
