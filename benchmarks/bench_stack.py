"""The full stack's speed: lockstep real-time factor, realtime tick lateness.

    python benchmarks/bench_stack.py [--repeat 3] [--json FILE] [--quick] [--trace] [--ftrace]

Lockstep: launch.py runs plant, firmware, optimiser and goal on experiment a
(and batting, a longer run) and reports simulated seconds per wall second;
the wall time per tick (1 ms / real-time factor: the optimiser's updates
included) as a multiple of the bare round trip measured in the same run
(``tick_over_roundtrip``), and beside it the CPU the plant's and the
firmware's processes spent per tick (their Status ``cpu_us``, every thread).
The round trip divided by is the one between two processes on one CPU over a
Unix socket: launch puts plant and firmware on one CPU (nodes/run/placement.py)
and links a run's nodes on one host by Unix sockets, so that is the floor
under their chain (loopback TCP's is printed beside it). ``--trace`` adds one traced lockstep run of
experiment a and prints its ticks hop by hop (nodes/bus/trace.py), and its
median tick without an update as a multiple of the round trip: the chain
alone, without the waits for the optimiser.
Realtime: batting three times (about 10 s of 1 kHz ticks) paced by the wall
clock; the plant reports its tick lateness (publication time minus the
tick's deadline) and the ticks whose command came after the deadline
(missed). It also measures the bare Zenoh round trip between two Python
processes on one CPU and across two, the floor under any lockstep tick, and
(unless --quick) batting with launch's CPU placement and PM QoS request off,
in the same run, for the ratio.

On a shared host the figures move with the neighbours: it prints, per run,
the time the hypervisor took each CPU away ("steal" in /proc/stat, 10 ms
steps), and a fixed pure-Python loop per CPU at the start and the end. After
the realtime runs a loop that only reads the clock runs alone on the tick CPU
for as long as they ticked and counts the gaps over 0.5 ms it saw: time the
host took that steal cannot resolve, and a tick whose chain meets such a gap
is missed whatever the code does — the host's share beside the missed ticks.
That loop runs after the realtime runs, not during them; ``--ftrace`` (root)
measures the host's share in the same runs: Linux's scheduler and interrupt
events on the tick CPU, and the stretches of over 1 ms without one while a
task ran there (the virtual CPU was not running; no tick's work takes that
long).
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import datetime as dt
import json
import re
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(Path(__file__).resolve().parent))
from nodes import ZENOH_RUNTIME  # noqa: E402
from nodes.bus import trace  # noqa: E402
from nodes.bus.addresses import local_socket_dir, unix_endpoint  # noqa: E402
from nodes.run.supervise import free_port  # noqa: E402

from _machine import (  # noqa: E402
    argument_parser,
    count,
    host_gaps,
    machine,
    python_speed_ms,
    scheduler_events,
    silent_gaps_us,
    steal_ms,
    tracefs_ready,
)


def launch(scenario: str, mode: str, tmp: Path, extra: list[str] = (), env: dict[str, str] | None = None) -> dict:
    """One launch.py run: its JSON result, plus "steal_ms", what the hypervisor took from each CPU meanwhile."""
    robot = f"bench{os.getpid()}{int(time.time() * 1e3) % 100000}"
    out = tmp / f"{robot}.json"
    argv = [sys.executable, str(ROOT / "launch.py"), "--scenario", scenario, "--mode", mode, "--robot", robot,
            "--port", str(free_port()), "--json", str(out), "--run-dir", str(tmp / robot), "--recordings", str(tmp),
            "--no-progress", *extra]
    stolen_before = steal_ms()
    done = subprocess.run(argv, cwd=ROOT, capture_output=True, text=True, timeout=900, env=env)
    stolen = {cpu: ms - stolen_before[cpu] for cpu, ms in steal_ms().items()}
    if done.returncode != 0:
        raise RuntimeError(f"launch failed ({done.returncode}):\n{done.stdout[-2000:]}\n{done.stderr[-2000:]}")
    return json.loads(out.read_text())["experiments"][scenario] | {"steal_ms": stolen, "run_dir": str(tmp / robot)}


def ticking_window(plant_log: Path, ticks: int) -> tuple[float, float]:
    """When a realtime plant ticked, as CLOCK_MONOTONIC [s]: from its log's "clock started" (wall-clock time to
    the millisecond, shifted by the clocks' offset now) for ``ticks`` ms, its ticks being paced at 1 kHz (what it
    computes and logs after its last tick is not ticking)."""
    offset = time.time() - time.monotonic()
    line = next(line for line in plant_log.read_text(errors="replace").splitlines() if "clock started" in line)
    start = dt.datetime.strptime(line[:23], "%Y-%m-%d %H:%M:%S,%f").timestamp() - offset
    # The first 10 ms left out: the log's millisecond, the start's work before State(0) (0.5-0.7 ms traced) and
    # Command(0)'s way back, with which the clock starts (0.6-0.9 ms).
    return start + 0.01, start + ticks * 1e-3


def missed_ticks_logged(plant_log: Path) -> list[str]:
    """The missed ticks a realtime plant logged (its first 50), as "tick (how late)"."""
    found = re.findall(r"missed tick (\d+): .*?(\d+) µs after its deadline", plant_log.read_text(errors="replace"))
    return [f"{tick} ({int(late) / 1e3:.1f} ms)" for tick, late in found]


def silent_summary(gaps: list[float]) -> str:
    return f"{len(gaps)}" + (f" (largest {', '.join(f'{g / 1e3:.1f}' for g in gaps[:3])} ms)" if gaps else "")


def speeds(cpus: list[int]) -> dict[str, float]:
    return {f"cpu{cpu}": round(python_speed_ms(cpu), 1) for cpu in cpus}


def zenoh_round_trip_us(count: int, cpus: tuple[int, int] | None = None, *, sockets: Path | None = None) -> float:
    """Median round trip of a 200-byte message between two Python processes, over a Unix socket in ``sockets``
    (as launch links its nodes on one host) or else loopback TCP, optionally pinned to the given CPUs (pong, ping)."""
    code = r'''
import json, queue, sys, time, zenoh
role, endpoint, n = sys.argv[1], sys.argv[2], int(sys.argv[3])
c = zenoh.Config()
c.insert_json5("mode", '"peer"'); c.insert_json5("scouting/multicast/enabled", "false")
c.insert_json5("listen/endpoints" if role == "pong" else "connect/endpoints", json.dumps([endpoint]))
s = zenoh.open(c); q = queue.SimpleQueue()
me, other = ("ping", "pong") if role == "ping" else ("pong", "ping")
pub = s.declare_publisher(f"bench/{me}", congestion_control=zenoh.CongestionControl.BLOCK,
                          priority=zenoh.Priority.REAL_TIME, express=True)
sub = s.declare_subscriber(f"bench/{other}", lambda x: q.put(x.payload.to_bytes()))
if role == "pong":
    while (d := q.get(timeout=60)) != b"end":
        pub.put(d)
else:
    time.sleep(1.5); ts = []
    for _ in range(n):
        t = time.perf_counter(); pub.put(b"x" * 200); q.get(timeout=10); ts.append(time.perf_counter() - t)
    pub.put(b"end"); print(sorted(ts)[n // 2] * 1e6)
s.close()
'''
    port = free_port()
    endpoint = unix_endpoint(sockets, f"rtt{port}") if sockets else f"tcp/127.0.0.1:{port}"

    def pin(which: int):
        return (lambda: os.sched_setaffinity(0, {cpus[which]})) if cpus else None

    env = dict(os.environ, ZENOH_RUNTIME=ZENOH_RUNTIME)  # as in every node
    pong = subprocess.Popen([sys.executable, "-c", code, "pong", endpoint, "0"], env=env, preexec_fn=pin(0))
    try:
        time.sleep(0.5)
        ping = subprocess.run([sys.executable, "-c", code, "ping", endpoint, str(count)], capture_output=True, text=True,
                              timeout=120, env=env, preexec_fn=pin(1))
        return float(ping.stdout.strip())
    finally:
        pong.kill()
        pong.wait()


def _median(values: list[float | None]) -> float | None:
    known = [v for v in values if v is not None]
    return float(np.median(known)) if known else None


def _us(value: float | None) -> str:
    return "n/a" if value is None else f"{value:.0f} µs"


def _listed(values, form: str = "{:.2f}") -> str:
    return ", ".join(form.format(v) for v in values)


def _per_cpu(figures: dict[str, float]) -> str:
    return ", ".join(f"{cpu} {value}" for cpu, value in figures.items())


def _stolen(runs: list[dict]) -> str:
    """Steal per run, CPU by CPU: "20/0 ms, 0/10 ms"."""
    return _listed(("/".join(f"{ms:.0f}" for ms in r["steal_ms"].values()) + " ms" if r["steal_ms"] else "n/a" for r in runs), "{}")


def cpu_per_tick_us(run: dict) -> dict[str, float | None]:
    """The CPU [µs] the plant's and the firmware's processes spent per tick of a run (Status ``cpu_us`` over
    the plant's ticks, the firmware's commands); None for a node that did not report it."""
    def per_tick(node: str, count: str) -> float | None:
        c = run["nodes"].get(node, {}).get("counters", {})
        return round(c["cpu_us"] / c[count], 1) if c.get("cpu_us") and c.get(count) else None

    return {"plant": per_tick("plant", "ticks"), "firmware": per_tick("firmware", "commands")}


def main(argv: list[str] | None = None) -> int:
    parser = argument_parser(__doc__.split("\n\n")[0])
    parser.add_argument("--repeat", type=count(), default=3, help="lockstep runs per scenario (default: %(default)s)")
    parser.add_argument("--quick", action="store_true", help="one short run of each kind (CI size)")
    parser.add_argument("--json", type=Path, metavar="FILE", help="write the figures as JSON")
    parser.add_argument("--trace", action="store_true", help="also one traced lockstep run of experiment a: its ticks hop by hop")
    parser.add_argument("--ftrace", action="store_true",
                        help="during the realtime runs, record the scheduler's events on the tick CPU (Linux ftrace; root, "
                             "mounts tracefs if needed) and count the stretches over 1 ms with no event while a task "
                             "ran: the host's share in the same run")
    args = parser.parse_args(argv)
    repeat = 1 if args.quick else args.repeat
    info = machine()
    print(f"machine: {info.get('cpu_model', info['processor'])}, {info['cpus']} cpus, {info['platform']}")
    with tempfile.TemporaryDirectory() as tmp_name:
        tmp = Path(tmp_name)
        cpus = sorted(os.sched_getaffinity(0))
        n = 300 if args.quick else 3000
        speed_before = speeds(cpus)
        print(f"pure-Python loop of 300 000 additions per CPU (ms; higher = a busier host): {_per_cpu(speed_before)}")
        # Over what launch links its nodes by on one host (a Unix socket where there is one), and loopback TCP
        # beside it on one CPU (what a run that spans hosts uses between its processes on this one).
        sockets = local_socket_dir()
        unix = sockets is not None
        try:
            rtt = {"os": zenoh_round_trip_us(n, sockets=sockets)}
            if len(cpus) >= 2:
                rtt |= {"one_cpu": zenoh_round_trip_us(n, (cpus[-1], cpus[-1]), sockets=sockets),
                        "two_cpus": zenoh_round_trip_us(n, (cpus[0], cpus[-1]), sockets=sockets)}
                if unix:
                    rtt["one_cpu_tcp"] = zenoh_round_trip_us(n, (cpus[-1], cpus[-1]))
        finally:
            if sockets:
                shutil.rmtree(sockets, ignore_errors=True)
        print(f"bare Zenoh round trip between two Python processes (median; {'Unix socket' if unix else 'loopback TCP'}): "
              + ", ".join(f"{where.replace('_tcp', ' (loopback TCP)').replace('_', ' ')} {us:.0f} µs" for where, us in rtt.items()))
        floor = rtt.get("one_cpu", rtt["os"])  # where launch puts plant and firmware
        rtf, lockstep_steal, tick_cpu = {}, [], {}
        for scenario in (("a",) if args.quick else ("a", "batting")):
            scenario_runs = [launch(scenario, "lockstep", tmp) for _ in range(repeat)]
            values = [r["real_time_factor"] for r in scenario_runs]
            lockstep_steal += [r["steal_ms"] for r in scenario_runs]
            rtf[scenario] = float(np.median(values))
            cpu = [cpu_per_tick_us(r) for r in scenario_runs]
            tick_cpu[scenario] = {node: _median([c[node] for c in cpu]) for node in ("plant", "firmware")}
            print(f"lockstep {scenario}: real-time factor median {rtf[scenario]:.2f} over {repeat} runs ({_listed(values)}); "
                  f"a tick {1e3 / rtf[scenario]:.0f} µs of wall time = {1e3 / rtf[scenario] / floor:.1f}x the one-CPU round trip; "
                  f"CPU per tick: plant {_us(tick_cpu[scenario]['plant'])}, firmware {_us(tick_cpu[scenario]['firmware'])} "
                  f"(per run: {_listed((c['plant'] for c in cpu), '{}')} / {_listed((c['firmware'] for c in cpu), '{}')}); "
                  f"stolen by the host per run: {_stolen(scenario_runs)}")
        hops = None
        if args.trace:
            trace_dir = tmp / "trace"
            traced = launch("a", "lockstep", tmp, env=dict(os.environ, **{trace.TRACE_ENV: str(trace_dir)}))
            hops = trace.summary(trace.load(trace_dir))
            if hops["ticks"]:
                hops["tick_over_roundtrip"] = hops["hops_us"]["tick"]["p50"] / floor
            print(f"traced lockstep a (real-time factor {traced['real_time_factor']:.2f}); "
                  + trace.format_summary(hops).replace("\n", "\n  ")
                  + (f"\n  its median tick without an update: {hops['tick_over_roundtrip']:.1f}x the one-CPU round trip"
                     if hops["ticks"] else ""))
        if not args.quick:  # the same with launch's placement and PM QoS request off: the OS decides, as before
            values = [launch("batting", "lockstep", tmp, ["--cpus", "off", "--no-hold-cpus-awake"])["real_time_factor"]
                      for _ in range(repeat)]
            rtf["batting_os_placement"] = float(np.median(values))
            print(f"lockstep batting, --cpus off --no-hold-cpus-awake: real-time factor median {rtf['batting_os_placement']:.2f} "
                  f"({', '.join(f'{v:.2f}' for v in values)}); with launch's defaults {rtf['batting'] / rtf['batting_os_placement']:.2f}x")
        # Realtime: batting three times (3 x 3.6 s, about 10 s of 1 kHz ticks); the worst run's percentiles count.
        realtime_scenario, runs = ("a", 1) if args.quick else ("batting", 3)
        why_not = tracefs_ready() if args.ftrace else "off (--ftrace)"
        results, silent = [], []
        for _ in range(runs):
            if why_not is not None:
                results.append(launch(realtime_scenario, "realtime", tmp))
                continue
            with scheduler_events(cpus[-1]) as events:
                results.append(launch(realtime_scenario, "realtime", tmp))
            run = results[-1]
            silent.append(silent_gaps_us(events, cpus[-1], *ticking_window(Path(run["run_dir"]) / "plant.log",
                                                                            run["nodes"]["plant"]["counters"]["ticks"])))
        counters = [r["nodes"]["plant"]["counters"] for r in results]
        lateness = {k: max(c[f"lateness_{k}_us"] for c in counters) for k in ("p50", "p99", "max")}
        missed = sum(c["missed_ticks"] for c in counters)
        ticks = sum(c["ticks"] for c in counters)
        worst = max(r["position_error_m"] for r in results)
        print(f"realtime {realtime_scenario} x{runs} ({ticks} ticks): lateness p50 {lateness['p50']} µs, p99 {lateness['p99']} µs, "
              f"max {lateness['max']} µs (worst run); missed ticks {missed} of {ticks} "
              f"({_listed([c['missed_ticks'] for c in counters], '{}')}); worst position error {worst * 1e3:.2f} mm; "
              f"stolen by the host per run: {_stolen(results)}")
        logged = [missed_ticks_logged(Path(r["run_dir"]) / "plant.log") for r in results]
        if any(logged):
            print("  the missed ticks, per run: " + "; ".join(", ".join(run[:10]) or "none" for run in logged))
        if why_not is None:
            print(f"  the host's share in those runs (ftrace on cpu{cpus[-1]}: stretches over 1 ms with no event while a "
                  f"task ran, per run): {', '.join(silent_summary(g) for g in silent)}")
        else:
            print(f"  silent stretches of the tick CPU: not recorded, {why_not}")
        gaps = host_gaps(cpus[-1], ticks * 1e-3)  # where launch runs plant and firmware, as long as they ticked
        largest = f"; largest {_listed(gaps['largest_us'][:5], '{}')} µs" if gaps["largest_us"] else ""
        print(f"  the host's share: a loop reading the clock alone on cpu{gaps['cpu']} for as long ({gaps['seconds']:.1f} s) "
              f"saw {gaps['over_500us']} gaps over 0.5 ms ({gaps['over_1ms']} over 1 ms{largest})")
        speed_after = speeds(cpus)
        print(f"pure-Python loop again at the end (ms): {_per_cpu(speed_after)}")
    if args.json:
        args.json.write_text(json.dumps({
            "lockstep_rtf": rtf.get("a"), "lockstep_rtf_by_scenario": rtf,
            "tick_over_roundtrip": 1e3 / rtf["a"] / floor, "roundtrip_divided_by": "one_cpu" if "one_cpu" in rtt else "os",
            "roundtrip_transport": "unixsock-stream" if unix else "tcp",
            "cpu_per_tick_us": tick_cpu, "trace": hops,
            "realtime_lateness_us": lateness, "missed_ticks": missed, "realtime_ticks": ticks,
            "zenoh_round_trip_us": rtt, "machine": info,
            "realtime_missed_per_run": [c["missed_ticks"] for c in counters], "host_gaps": gaps,
            "silent_gaps_us": [[round(g) for g in run] for run in silent] if why_not is None else None,
            "missed_ticks_logged": logged,
            "steal_ms": {"lockstep": lockstep_steal, "realtime": [r["steal_ms"] for r in results]},
            "python_loop_ms": {"start": speed_before, "end": speed_after},
        }, indent=2))
        print(f"written {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
