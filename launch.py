#!/usr/bin/env python3
"""Start the whole distributed stack with one command, run a scenario to its end, report.

    python launch.py                          # scenario a, lockstep, embedded Zenoh peers on loopback
    python launch.py --scenario batting --json result.json
    python launch.py --scenario c --mode realtime
    python launch.py --scenario my.toml --params perturbed.toml

Every node (plant, firmware, optimiser, goal) runs as its own process and
talks over Eclipse Zenoh in peer mode: launch listens on one loopback
endpoint (for tools a user starts) and on a Unix-domain socket, every node
listens on a socket of its own and connects to launch's, and gossip completes
the mesh; no router is needed, multicast scouting is off. launch waits until
all nodes are alive (liveliness tokens), lets the goal node start the
scenario, follows the run, stops every child at the end or on Ctrl-C, and
prints desired versus reached bat position and velocity at each goal time T.

Several hosts: ``--listen tcp/0.0.0.0:7447 --without optimiser`` starts
every node but the optimiser, with every process listening on this host's
interfaces (not only loopback), serves the run configuration on
``tloc/<robot>/config`` and prints the command for the other host
(``python -m nodes.optimiser --connect tcp/<address>:7447``); the run starts
once every role is present. Zenoh's peers need no router for this. A second
node of a role (plant, firmware, optimiser, goal) on the bus fails the run.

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
import shutil
import signal
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent
sys.path.insert(0, str(ROOT))

import nodes  # noqa: E402,F401  (first: one BLAS thread and one Zenoh runtime thread, before numpy and zenoh load)
from nodes.bus.addresses import LOOPBACK_LISTEN, beyond_loopback, local_socket_dir, reachable_endpoints, unix_endpoint  # noqa: E402
from nodes.bus.node import UsageParser  # noqa: E402
from nodes.bus.transport import BusConfig, ZenohTransport, run_id_argument  # noqa: E402
from nodes.logs.mcap_file import NotMcapError  # noqa: E402
from nodes.run.arguments import check as check_arguments  # noqa: E402
from nodes.run.config import CONFIG_FILE, RunConfig, RunConfigError, resolve, serve_run_config  # noqa: E402
from nodes.run.monitor import EXIT_FAILED, EXIT_INTERRUPTED, EXIT_USAGE, NODES, RunMonitor, drain, follow, wait_alive  # noqa: E402
from nodes.run.placement import (  # noqa: E402
    TICK_PROCESSES,
    TickCpusTaken,
    claim_tick_cpus,
    cpu_placement,
    format_placement,
    idle_cpus_awake,
    tick_cpus,
    tick_priority,
)
from nodes.run.results import report  # noqa: E402
from nodes.run.scenarios import PARAMS_HELP, add_override_arguments, load_scenario, scenario_names, with_overrides  # noqa: E402
from nodes.run.supervise import CONTROL_NODES, OBSERVER_NICE, Child, claim_stem, free_port, lower_own_priority  # noqa: E402


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = UsageParser(
        prog="python launch.py",
        description=__doc__.split("\n\n")[0] + " Every node is its own process; they talk over Eclipse Zenoh.",
        epilog=("Several hosts, peer to peer (no router): python launch.py --listen tcp/0.0.0.0:7447 --without optimiser "
                "here, and on the other host the command launch prints, python -m nodes.optimiser --connect "
                "tcp/<this host's address>:7447; the node takes the run configuration from the bus. Inject a "
                "disturbance into a running stack with python -m nodes.disturb --torque 10 0 2 --at 0.054 "
                "--connect <the endpoint launch prints>."),
    )
    parser.add_argument("--scenario", default="a", metavar="NAME|FILE",
                        help=f"scenarios/NAME.toml ({', '.join(scenario_names())}) or a scenario file (default: %(default)s)")
    parser.add_argument("--params", type=Path, metavar="FILE", help=PARAMS_HELP)
    add_override_arguments(parser)
    parser.add_argument("--robot", default="doggy", help="robot name; all keys are tloc/<robot>/... (default: %(default)s)")
    parser.add_argument("--run-id", type=run_id_argument, metavar="ID",
                        help="the run's id, in every message; every node drops messages of other runs (a replay, another "
                             "stack, an old process) (default: drawn at random)")
    parser.add_argument("--port", type=int, default=0, help="loopback port launch listens on (default: a free one)")
    parser.add_argument("--listen", action="append", metavar="ENDPOINT",
                        help="endpoint(s) launch listens on instead of tcp/127.0.0.1:<port>: for other hosts "
                             "tcp/0.0.0.0:7447 (every interface) or tcp/<this host's address>:7447; the nodes then "
                             "listen on those interfaces too, so that peers on other hosts reach them")
    parser.add_argument("--connect", action="append", metavar="ENDPOINT", help="extra peer/router endpoint(s) every process connects to")
    parser.add_argument("--without", nargs="+", default=[], choices=NODES, metavar="NODE",
                        help=f"start every node but these ({', '.join(NODES)}): they join from another host with "
                             "python -m nodes.NODE --connect ENDPOINT (launch prints the command, waits for them to "
                             "join, and starts the run when every role is present)")
    parser.add_argument("--zenoh-config", type=Path, metavar="FILE", help="Zenoh JSON5 config every process starts from")
    parser.add_argument("--json", type=Path, metavar="FILE", help="write the result (experiments' keys plus per-node counters)")
    parser.add_argument("--record", action=argparse.BooleanOptionalAction, default=True,
                        help="record every message into recordings/<UTC time>-<scenario>.mcap with nodes.recorder (default: on)")
    parser.add_argument("--viewer", action="store_true",
                        help="also run the live Rerun viewer node, saving recordings/<UTC time>-<scenario>.rrd (open it with: rerun FILE)")
    parser.add_argument("--recordings", type=Path, default=ROOT / "recordings", metavar="DIR",
                        help="where the .mcap (and .rrd) go (default: recordings/ of this checkout)")
    parser.add_argument("--run-dir", type=Path,
                        help="where node logs go (default: <recordings>/<UTC time>-<scenario>-logs, with -1, -2, … if another "
                             "run took it)")
    parser.add_argument("--start-timeout-s", type=float, default=180.0,
                        help="give up if the nodes are not all alive by then (first run compiles; default: %(default)s)")
    parser.add_argument("--run-timeout-s", type=float, default=600.0,
                        help="give up if the run has not ended by then (default: %(default)s)")
    parser.add_argument("--no-progress", action="store_true", help="no progress line")
    parser.add_argument("--cpus", default="auto", metavar="auto|off|NAME=CPUS;...",
                        help="CPU affinity of the processes: auto (measured best on 2 cores), off (the OS decides), or "
                             "explicit, e.g. 'plant=1;firmware=0;rest=0' (rest: every process not named, launch included) "
                             "(default: %(default)s)")
    parser.add_argument("--hold-cpus-awake", action=argparse.BooleanOptionalAction, default=True,
                        help="during the run, ask Linux to keep idle CPUs polling rather than halting (PM QoS "
                             "/dev/cpu_dma_latency = 0, as cyclictest does; needs root, skipped otherwise): a message "
                             "then wakes its receiver ~100 µs sooner on a VM (default: on)")
    parser.add_argument("--tick-priority", action=argparse.BooleanOptionalAction, default=True,
                        help="realtime: run plant and firmware under SCHED_FIFO (as cyclictest -p does; needs root, "
                             "CAP_SYS_NICE or an rtprio limit, skipped otherwise), so that a tick's chain is not held "
                             "up by whatever else runs on their CPU (default: on)")
    args = parser.parse_args(argv)
    try:
        args.placement = cpu_placement(args.cpus)
    except ValueError as error:
        parser.error(str(error))
    if args.run_id == 0:
        parser.error("--run-id: expected an id >= 1 (0 means no run), got 0")
    args.run_id = args.run_id or secrets.randbits(64) or 1
    try:
        sc = with_overrides(load_scenario(args.scenario), args)
        args.config = resolve(sc, robot=args.robot, plant_params_path=args.params, run_id=args.run_id)
        check_arguments(args, args.config.scenario)
    except (ValueError, RunConfigError) as error:
        parser.exit(EXIT_USAGE, f"{parser.prog}: error: {error}\n")
    return args


def node_commands(args: argparse.Namespace, bus: BusConfig, endpoint: str, config_file: Path,
                  observer_endpoints: tuple[str, ...] = (), sockets: Path | None = None) -> dict[str, list[str]]:
    """The nodes launch starts (all but --without's), on the run configuration's file; each listens on a
    Unix socket of its own in ``sockets`` if given, else where other hosts reach it, else on loopback TCP."""
    def listen(name: str) -> tuple[str, ...]:
        return (unix_endpoint(sockets, name),) if sockets else beyond_loopback(bus.listen) or (LOOPBACK_LISTEN,)

    # Every node connects to the observers (recorder, viewer) directly: reached only through
    # gossip, an observer would miss what a node publishes in its first milliseconds.
    def common(name: str) -> list[str]:
        return BusConfig(robot=args.robot, listen=listen(name), connect=(endpoint, *observer_endpoints, *bus.connect),
                         config_file=args.zenoh_config, run_id=bus.run_id).as_args()

    # The goal node waits for the others as long as launch does (nodes joining from other hosts take a while).
    extra = {"goal": ["--timeout-s", str(args.start_timeout_s)]}
    return {name: [sys.executable, "-m", f"nodes.{name}", *common(name), "--config", str(config_file), *extra.get(name, [])]
            for name in run_nodes(args.config.scenario) if name not in args.without}


def run_nodes(sc) -> tuple[str, ...]:
    """The run's nodes: a ball game's add the tracker."""
    return (*NODES, "tracker") if sc.ball_game else NODES


def observer_commands(args: argparse.Namespace, bus: BusConfig, endpoint: str, endpoints: dict[str, str],
                      stem: Path, scenario_name: str) -> dict[str, list[str]]:
    """The recorder (MCAP) and the live viewer (Rerun .rrd), each listening on its own endpoint."""
    def common(name: str) -> list[str]:
        # Local nodes connect to the loopback endpoint; nodes on other hosts reach it through gossip.
        return BusConfig(robot=args.robot, listen=(endpoints[name], *beyond_loopback(bus.listen)),
                         connect=(endpoint, *bus.connect), config_file=args.zenoh_config, run_id=bus.run_id).as_args()

    commands = {}
    if "recorder" in endpoints:
        commands["recorder"] = [sys.executable, "-m", "nodes.recorder", *common("recorder"), "--scenario", scenario_name,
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
    listen = tuple(args.listen or (f"tcp/127.0.0.1:{args.port or free_port()}",))
    # A run on this host alone links its processes by Unix sockets (quicker than loopback TCP, and without
    # its occasional 40 ms stall: nodes/bus/addresses.py); one that spans hosts keeps TCP for every link.
    with contextlib.ExitStack() as claimed:
        if args.config.mode == "realtime":
            try:
                claimed.enter_context(claim_tick_cpus(tick_cpus(args.placement, args.without)))
            except TickCpusTaken as error:
                print(f"python launch.py: error: {error}", file=sys.stderr)
                return EXIT_USAGE
        sockets = None if beyond_loopback(listen) else local_socket_dir()
        try:
            return _run(args, listen, sockets)
        finally:
            if sockets:
                shutil.rmtree(sockets, ignore_errors=True)


def _run(args: argparse.Namespace, listen: tuple[str, ...], sockets: Path | None) -> int:
    config: RunConfig = args.config
    sc = config.scenario
    own_socket = unix_endpoint(sockets, "launch") if sockets else None
    bus = BusConfig(robot=args.robot, listen=(*listen, *((own_socket,) if own_socket else ())),
                    connect=tuple(args.connect or ()), config_file=args.zenoh_config, run_id=args.run_id)
    printed = listen[0].replace("0.0.0.0", "127.0.0.1")  # for tools a user starts on this host
    endpoint = own_socket or printed  # where launch's children connect
    stamp = _dt.datetime.now(_dt.UTC).strftime("%Y%m%dT%H%M%SZ")
    stem = claim_stem(args.recordings, f"{stamp}-{sc.name}", logs=args.run_dir is None)
    run_dir = args.run_dir or Path(f"{stem}-logs")
    run_dir.mkdir(parents=True, exist_ok=True)
    config_file = run_dir / CONFIG_FILE
    config_file.write_text(config.to_json())
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    observers = [name for name, on in (("recorder", args.record), ("viewer", args.viewer)) if on]
    observer_endpoints = {name: unix_endpoint(sockets, name) if sockets else f"tcp/127.0.0.1:{free_port()}"
                          for name in observers}
    commands = {**observer_commands(args, bus, endpoint, observer_endpoints, stem, sc.name),
                **node_commands(args, bus, endpoint, config_file, tuple(observer_endpoints.values()), sockets)}
    placement = args.placement
    fifo, fifo_said = tick_priority(args.tick_priority and config.mode == "realtime")
    children = {name: Child(name, argv_, run_dir / f"{name}.log", cpus=placement.get(name, placement.get("rest")),
                            nice=0 if name in CONTROL_NODES else OBSERVER_NICE, fifo=fifo if name in TICK_PROCESSES else None)
                for name, argv_ in commands.items()}
    if own_cpus := placement.get("launch", placement.get("rest")):
        os.sched_setaffinity(0, own_cpus)
    recording: Path | None = None

    mon = RunMonitor(sc, sc.goal_ticks(), sc.end_tick, nodes=frozenset((*commands, *args.without)))
    # With a recording the result is read from it at the end; only without one does launch follow the 1 kHz
    # topics. The states at the goal ticks (on the 50 ms update grid: also on the 20 Hz update_state) are
    # followed live either way, so that a failed recording does not take the result with it.
    on_grid = all(t % sc.params.timing.ticks_per_update == 0 for t in sc.goal_ticks())
    live = (("status", "update_state" if on_grid else "state") if "recorder" in observers
            else (*mon.topics, "status"))
    transport = ZenohTransport(bus, "launch", subscribe=live, watch=True, gates={t: g for t, g in mon.gates().items() if t in live})
    queryable = serve_run_config(transport.session, config)
    transport.announce()  # nodes that joined from elsewhere end when this token does
    remote = reachable_endpoints(listen) if beyond_loopback(listen) else [printed]
    print(f"tloc: scenario {sc.name} ({sc.description}), {config.mode}, latency {config.latency_ms} ms, robot "
          f"{config.robot!r}; bus endpoint {' '.join(remote)}; run id {config.run_id}")
    print(f"      node logs and the run configuration ({CONFIG_FILE}) in {run_dir}"
          + (f"; the nodes link by Unix sockets in {sockets}" if sockets else ""))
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
              f"{awake.enter_context(idle_cpus_awake(args.hold_cpus_awake))}"
              + (f"; plant and firmware: {fifo_said}" if config.mode == "realtime" else ""))
        # Observers first, alive before anything else starts, so that they miss nothing.
        for name in (*observers, *run_nodes(sc)):
            if name not in children:  # --without: it joins from elsewhere
                continue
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
            for name in args.without:
                print(f"      waiting for the {name} to join; on its host run:\n"
                      f"          python -m nodes.{name} --connect {remote[0]}"
                      + (f"\n      (or --connect any of {' '.join(remote[1:])})" if remote[1:] else ""), flush=True)
            code = follow(args, mon, transport, children, t_launch)
    except KeyboardInterrupt:
        interrupted = True
        print("\ninterrupted: stopping the nodes …", file=sys.stderr)
        code = EXIT_INTERRUPTED
    finally:
        mon.stopping = True
        for name in ("goal", "firmware", "optimiser", "tracker", "plant"):  # the firmware first: it watches the optimiser
            if name in children:
                children[name].stop()
        transport.withdraw()  # and those that joined from other hosts stop too, saying so on Status
        drain(mon, transport, 0.5 if args.without else 0.3)
        for name in ("viewer", "recorder"):  # last: they record everyone's final Status; finishing files takes a moment
            if name in children:
                children[name].stop(timeout=15.0)
        drain(mon, transport, 0.3)
        queryable.undeclare()
        mon.bus_counters = dict(transport.counters)
        transport.close()
        awake.close()
        signal.signal(signal.SIGINT, previous_sigint)
    if recording is not None and recording.exists():
        try:
            mon.take_recording(recording, args.robot, args.run_id)
        except NotMcapError as error:
            print(f"cannot read the result from the recording: {error}", file=sys.stderr)
    rerun_file = stem.with_suffix(".rrd") if "viewer" in children and stem.with_suffix(".rrd").exists() else None
    return report(args, sc, mon, children, code, interrupted, time.monotonic() - t_launch, run_dir, recording, rerun_file)



if __name__ == "__main__":
    sys.exit(main())
