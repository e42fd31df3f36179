"""How much the recorder keeps up with, and what it costs the lockstep stack.

1. Throughput: a publisher process blasts State-sized (~180 B) or
   GainSchedule-sized (N = 500, ~204 kB) messages at a recorder on loopback,
   at increasing rates, each level for ``--seconds``. A level passes if the
   file has every message (sequence numbers 0..n-1, no gap) and the
   recorder kept up: no message waited in its inbox longer than the 0.5 s
   chunk time bound (its ``lag_ms_max`` counter). The ladder stops at the
   first level that fails; the publisher's achieved rate is reported (with
   congestion control BLOCK a slow recorder slows the publisher down rather
   than losing messages, so "achieved < asked" also means "behind").
2. Real-time factor of ``launch.py --scenario batting`` (lockstep) with and
   without a recorder attached, medians of ``--repeat`` alternating runs.

Usage::

    OPENBLAS_NUM_THREADS=1 .venv/bin/python benchmarks/bench_record.py [--json FILE] [--quick]

``--quick``: two short levels per message and one run of scenario a each way (CI size, ~30 s).
"""

from __future__ import annotations

import json
import multiprocessing
import os
import statistics
import subprocess
import sys
import tempfile
import time
import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))  # run from a checkout without installing
sys.path.insert(0, str(ROOT / "benchmarks"))

import numpy as np  # noqa: E402

from nodes.bus.transport import BusConfig, PeerAlive, Received, ZenohTransport  # noqa: E402
from nodes.logs.mcap_file import RecordingFile  # noqa: E402
from nodes.recorder import FLUSH_INTERVAL_S  # noqa: E402
from nodes.run.supervise import free_port, stop_process  # noqa: E402
from protocol import keys  # noqa: E402
from protocol import tloc_pb2 as pb  # noqa: E402
from protocol.messages import GainSchedule, Header, OptimiserTiming, State, Status  # noqa: E402

from _machine import argument_parser, count, machine  # noqa: E402

LADDERS = {"state": (1_000, 2_000, 5_000, 10_000, 20_000, 30_000, 50_000),
           "gains": (10, 20, 50, 100, 200, 500, 1_000, 2_000)}
QUICK_LADDERS = {"state": (1_000, 5_000), "gains": (20, 100)}
LAG_LIMIT_MS = FLUSH_INTERVAL_S * 1e3


RUN_ID = 1  # the recorder's run, and the blaster's messages


def _env() -> dict[str, str]:
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]).rstrip(os.pathsep))
    for name in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        env.setdefault(name, "1")
    return env


@contextmanager
def recorder(robot: str, path: Path) -> Iterator[tuple[subprocess.Popen, str, ZenohTransport]]:
    """A recorder on its own port, alive; its process, endpoint and a session watching its Status."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    argv = [sys.executable, "-m", "nodes.recorder", "--robot", robot, "--listen", endpoint, "--file", str(path),
            "--run-id", str(RUN_ID)]
    log = path.with_suffix(".log").open("w")
    process = subprocess.Popen(argv, cwd=ROOT, env=_env(), stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
    bus = ZenohTransport(BusConfig(robot=robot, connect=(endpoint,), run_id=RUN_ID), "bench", subscribe=("status",), watch=True)
    try:
        deadline = time.monotonic() + 120
        while not isinstance(event := bus.receive(0.1), PeerAlive) or event.node != "recorder":
            if time.monotonic() > deadline or process.poll() is not None:
                raise RuntimeError(f"the recorder did not come up; see {log.name}")
        yield process, endpoint, bus
    finally:
        bus.close()
        stop_process(process, 30.0)
        log.close()


# ------------------------------------------------------------------ the publisher process

def _template(kind: str, robot: str) -> Any:
    """A protobuf message of the right size whose header.sequence the publisher sets per message."""
    header = Header(robot=robot, publisher="blaster", sequence=0, run_id=RUN_ID)
    rng = np.random.default_rng(0)
    if kind == "state":
        message = State(header=header, tick=0, sim_time_ns=0, x=rng.standard_normal(12), bat_position=rng.standard_normal(3),
                        bat_velocity=rng.standard_normal(3))
        return pb.State.FromString(message.encode())
    message = GainSchedule(header=header, id=1, first_tick=0, gains=rng.standard_normal((500, 3, 13)),
                           forecast=rng.standard_normal((501, 12)), goal_id=1,
                           timing=OptimiserTiming(forecast_ms=1, linearise_ms=1, discretise_ms=1, dp_ms=1, total_ms=4))
    return pb.GainSchedule.FromString(message.encode())


def blast(kind: str, rate: float, seconds: float, endpoint: str, robot: str, reply: Any) -> None:
    """Publish round(rate * seconds) messages on tloc/<robot>/<kind> at ``rate`` [1/s]; reply (count, seconds, bytes)."""
    import zenoh

    session = zenoh.open(BusConfig(robot=robot, connect=(endpoint,)).zenoh_config())
    publisher = session.declare_publisher(f"tloc/{robot}/{kind}", **keys.publisher_options(kind))
    message = _template(kind, robot)
    count = round(rate * seconds)
    size = 0
    start = time.perf_counter()
    for i in range(count):
        message.header.sequence = i
        payload = message.SerializeToString()
        publisher.put(payload)
        size += len(payload)
        ahead = start + (i + 1) / rate - time.perf_counter()
        if ahead > 0.001:  # sleep only when well ahead: a sleep per message would cap the rate
            time.sleep(ahead)
    elapsed = time.perf_counter() - start
    time.sleep(0.3)  # let the last messages leave before the session closes
    session.close()
    reply.send((count, elapsed, size))


@dataclass
class Level:
    kind: str
    asked_per_s: float
    sent: int
    recorded: int
    gaps: int
    achieved_per_s: float
    achieved_mb_per_s: float
    lag_ms_max: int
    backlog_max: int

    @property
    def ok(self) -> bool:
        return self.recorded == self.sent and self.gaps == 0 and self.lag_ms_max <= LAG_LIMIT_MS


def measure_level(kind: str, rate: float, seconds: float, work: Path) -> Level:
    robot = f"b{uuid.uuid4().hex[:8]}"
    path = work / f"{kind}-{rate:g}.mcap"
    with recorder(robot, path) as (process, endpoint, bus):
        ours, theirs = multiprocessing.get_context("spawn").Pipe()
        publisher = multiprocessing.get_context("spawn").Process(target=blast, args=(kind, rate, seconds, endpoint, robot, theirs))
        publisher.start()
        try:
            count, elapsed, size = ours.recv()
        finally:
            publisher.join(30)
            if publisher.is_alive():
                publisher.kill()
        _wait_recorded(bus, f"{kind}.messages", count, timeout_s=30 + seconds)
    return _level(kind, rate, path, robot, count, elapsed, size)


def _wait_recorded(bus: ZenohTransport, counter: str, count: int, timeout_s: float) -> None:
    """Until the recorder's Status counts ``count`` messages (or the time is up: then it lost some)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        event = bus.receive(0.1)
        if isinstance(event, Received) and event.message.node == "recorder" and event.message.counters.get(counter, 0) >= count:
            return


def _level(kind: str, rate: float, path: Path, robot: str, count: int, elapsed: float, size: int) -> Level:
    """Read the finished file: sequences on the blasted key, and the recorder's last Status."""
    sequences, last_status = [], None
    for m in RecordingFile(path).messages():
        if m.key == f"tloc/{robot}/{kind}":
            sequences.append(m.sequence)
        elif m.key == keys.status(robot, "recorder"):
            last_status = Status.decode(m.data)
    counters = last_status.counters if last_status else {}
    gaps = count - len(set(sequences))
    return Level(kind, rate, count, len(sequences), gaps, count / elapsed, size / elapsed / 1e6,
                 counters.get("lag_ms_max", -1), counters.get("backlog_max", -1))


def throughput(ladders: dict[str, tuple[int, ...]], seconds: float, work: Path) -> dict[str, list[Level]]:
    results: dict[str, list[Level]] = {}
    for kind, rates in ladders.items():
        results[kind] = []
        for rate in rates:
            level = measure_level(kind, rate, seconds, work)
            results[kind].append(level)
            print(f"  {kind:<6} asked {rate:>7g}/s  achieved {level.achieved_per_s:>8.0f}/s {level.achieved_mb_per_s:>7.1f} MB/s  "
                  f"recorded {level.recorded}/{level.sent}  lag max {level.lag_ms_max} ms  backlog max {level.backlog_max}  "
                  f"{'ok' if level.ok else 'FAILED'}", flush=True)
            if not level.ok:
                break
    return results


# ------------------------------------------------------------------ real-time factor

VARIANTS = {"bare": ["--no-record"], "recorder": [], "recorder+viewer": ["--viewer"]}


def launch_rtf(scenario: str, work: Path, variant: str) -> float:
    """real_time_factor of one lockstep launch.py run: bare, with its recorder, or with recorder and live viewer."""
    robot = f"b{uuid.uuid4().hex[:8]}"
    out = work / f"{robot}.json"
    argv = [sys.executable, str(ROOT / "launch.py"), "--scenario", scenario, "--robot", robot, "--port", str(free_port()),
            "--json", str(out), "--run-dir", str(work / f"{robot}-logs"), "--recordings", str(work), "--no-progress",
            *VARIANTS[variant]]
    process = subprocess.Popen(argv, cwd=ROOT, env=_env(), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                               start_new_session=True)
    try:
        if process.wait(600) != 0:
            raise RuntimeError(f"launch.py {' '.join(argv[2:])} exited with {process.returncode}")
    finally:
        stop_process(process, 30.0)
    result = json.loads(out.read_text())["experiments"][scenario]
    for key in ("recording", "rerun_file"):  # the benchmark's files are not the user's recordings
        if result.get(key):
            Path(result[key]).unlink(missing_ok=True)
    return result["real_time_factor"]


def real_time_factors(scenario: str, repeat: int, work: Path) -> dict[str, list[float]]:
    runs: dict[str, list[float]] = {name: [] for name in VARIANTS}
    for i in range(repeat):
        for name in VARIANTS:  # interleaved, so that machine noise hits every variant alike
            runs[name].append(launch_rtf(scenario, work, name))
            print(f"  {scenario} run {i + 1}/{repeat} {name:<16}: real-time factor {runs[name][-1]:.3f}", flush=True)
    return runs


# ------------------------------------------------------------------ report

def best(levels: list[Level]) -> dict[str, float] | None:
    passed = [level for level in levels if level.ok]
    if not passed:
        return None
    top = passed[-1]
    return {"messages_per_s": top.achieved_per_s, "mb_per_s": top.achieved_mb_per_s, "asked_per_s": top.asked_per_s}


def main(argv: list[str] | None = None) -> int:
    parser = argument_parser("Recorder throughput and its cost to the lockstep stack's real-time factor.")
    parser.add_argument("--json", type=Path, metavar="FILE", help="also write the results as JSON")
    parser.add_argument("--quick", action="store_true", help="tiny CI-size run")
    parser.add_argument("--seconds", type=float, help="length of each throughput level [s] (default 3; quick 1)")
    parser.add_argument("--repeat", type=count(),
                        help="runs of the stack per variant: bare, recorder, recorder+viewer (default 3; quick 1)")
    args = parser.parse_args(argv)
    seconds = args.seconds or (1.0 if args.quick else 3.0)
    repeat = args.repeat or (1 if args.quick else 3)
    scenario = "a" if args.quick else "batting"
    info = machine()
    for key, value in info.items():
        print(f"{key:>9}: {value}")
    with tempfile.TemporaryDirectory(prefix="bench_record-") as tmp:
        work = Path(tmp)
        print(f"\nrecorder throughput (zstd, levels of {seconds:g} s, kept up = lag <= {LAG_LIMIT_MS:.0f} ms, nothing lost):")
        levels = throughput(QUICK_LADDERS if args.quick else LADDERS, seconds, work)
        print(f"\nlockstep real-time factor of scenario {scenario}, {repeat} run(s) each:")
        rtf = real_time_factors(scenario, repeat, work)
    summary = {kind: best(ls) for kind, ls in levels.items()}
    medians = {name: statistics.median(values) for name, values in rtf.items()}
    print("\nsummary (highest level that kept up; medians of the real-time factors):")
    for kind, top in summary.items():
        print(f"  {kind:<6} " + (f"{top['messages_per_s']:.0f} messages/s, {top['mb_per_s']:.1f} MB/s" if top else "no level kept up"))
    bare = medians["bare"]
    print(f"  {scenario}: real-time factor " + ", ".join(
        f"{name} {value:.3f} ({(1 - value / bare) * 100:+.0f} % slower)" if name != "bare" else f"bare {value:.3f}"
        for name, value in medians.items()))
    if args.json:
        report = {"machine": info, "level_seconds": seconds, "lag_limit_ms": LAG_LIMIT_MS,
                  "throughput": {kind: {"levels": [asdict(level) | {"ok": level.ok} for level in ls], "best": summary[kind]}
                                 for kind, ls in levels.items()},
                  "real_time_factor": {"scenario": scenario, "runs": rtf, "median": medians}}
        args.json.write_text(json.dumps(report, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
