"""What machine a benchmark ran on (printed beside every median)."""

from __future__ import annotations

import argparse
import contextlib
import os
import platform
import re
import subprocess
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path


def argument_parser(description: str) -> argparse.ArgumentParser:
    """A benchmark's command line: a user's mistake is one line on stderr and exit code 2, as in the nodes."""
    from nodes.bus.node import UsageParser

    return UsageParser(description=description)


def count(low: int = 1) -> Callable[[str], int]:
    """argparse ``type`` of a count (runs, rounds, horizons): an integer >= ``low``."""
    from nodes.bus.transport import argument_type

    def check(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise ValueError(f"expected an integer >= {low}, got {text!r}") from None
        if value < low:
            raise ValueError(f"expected an integer >= {low}, got {value}")
        return value

    return argument_type(check, f"integer >= {low}")


def machine() -> dict[str, object]:
    info: dict[str, object] = {
        "platform": platform.platform(),
        "processor": platform.processor() or platform.machine(),
        "cpus": os.cpu_count(),
        "python": platform.python_version(),
    }
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    info["cpu_model"] = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    import numba
    import numpy
    import scipy

    info.update(numpy=numpy.__version__, scipy=scipy.__version__, numba=numba.__version__)
    return info


def steal_ms() -> dict[str, float]:
    """Per CPU, the time [ms] the hypervisor has so far run something else while this VM's CPU
    wanted to run (/proc/stat "steal", in USER_HZ ticks of 10 ms); {} where there is no such file.

    A difference over a run says how long the machine itself was taken away: a realtime tick
    cannot be on time through that, whatever the code does.
    """
    try:
        with open("/proc/stat") as f:
            lines = [line.split() for line in f if line.startswith("cpu") and line[3].isdigit()]
    except OSError:
        return {}
    hz = os.sysconf("SC_CLK_TCK")
    return {fields[0]: int(fields[8]) * 1e3 / hz for fields in lines if len(fields) > 8}


def python_speed_ms(cpu: int, adds: int = 300_000) -> float:
    """Median of five timings [ms] of a pure-Python loop of ``adds`` additions pinned to ``cpu``: the
    same work, so on a shared host a higher figure means a busier neighbour, not slower code."""
    import time

    before = os.sched_getaffinity(0)
    os.sched_setaffinity(0, {cpu})
    try:
        timings = []
        for _ in range(6):
            start, x = time.perf_counter(), 0
            for i in range(adds):
                x += i
            timings.append((time.perf_counter() - start) * 1e3)
        return sorted(timings[1:])[2]
    finally:
        os.sched_setaffinity(0, before)


def host_gaps(cpu: int, seconds: float, *, over_us: float = 500.0) -> dict[str, object]:
    """The gaps over ``over_us`` [µs] a loop reading the clock, pinned alone to ``cpu``, saw in ``seconds``.

    The loop only reads the clock, so a gap between two reads is time the CPU spent elsewhere: the
    hypervisor's steal at a resolution /proc/stat's 10 ms cannot show, or the kernel's own work. A
    realtime tick's command has ~0.6 ms of slack, so a gap that long in its chain misses the tick
    whatever the code does: run where the tick processes run, for as long as they ticked, the count
    is the host's share to hold the missed ticks against. Returns the count over ``over_us``, the
    count over 1 ms, and the ten largest gaps [µs].
    """
    import time

    before = os.sched_getaffinity(0)
    os.sched_setaffinity(0, {cpu})
    try:
        gaps = []
        threshold, now = int(over_us * 1e3), time.perf_counter_ns()
        end = now + int(seconds * 1e9)
        while now < end:
            read = time.perf_counter_ns()
            if read - now > threshold:
                gaps.append((read - now) // 1000)
            now = read
    finally:
        os.sched_setaffinity(0, before)
    return {"cpu": cpu, "seconds": seconds, f"over_{over_us:.0f}us": len(gaps), "over_1ms": sum(g > 1000 for g in gaps),
            "largest_us": sorted(gaps)[-10:][::-1]}


TRACEFS = Path("/sys/kernel/tracing")
SCHEDULER_EVENTS = ("sched:sched_switch", "sched:sched_wakeup", "irq:irq_handler_entry", "irq:softirq_entry")
_EVENT_LINE = re.compile(r"^\s*(?P<comm>.+?)-(?P<pid>\d+)\s+\[(?P<cpu>\d+)\]\s+\S+\s+(?P<t>[\d.]+): (?P<event>\w+): (?P<rest>.*)$")
_NEXT_PID = re.compile(r"next_pid=(\d+)")


def tracefs_ready() -> str | None:
    """None if Linux's ftrace can be used here (root; tracefs mounted, or mounted now), else why not."""
    if not (TRACEFS / "trace").exists():
        done = subprocess.run(["mount", "-t", "tracefs", "nodev", str(TRACEFS)], capture_output=True, text=True)
        if done.returncode != 0:
            return f"tracefs not mounted and mount failed: {done.stderr.strip() or done.returncode}"
    return None if os.access(TRACEFS / "trace", os.W_OK) else "no write access to tracefs (needs root)"


@contextlib.contextmanager
def scheduler_events(cpu: int) -> Iterator[list[str]]:
    """Record the scheduler's and the interrupts' events on ``cpu`` (ftrace, CLOCK_MONOTONIC) while the block
    runs; the yielded list holds the trace's lines once it ends. Call tracefs_ready() first."""
    def write(name: str, text: str) -> None:
        (TRACEFS / name).write_text(text)

    lines: list[str] = []
    write("tracing_on", "0")
    write("trace_clock", "mono")
    write("tracing_cpumask", f"{1 << cpu:x}")
    write("buffer_size_kb", "32768")
    write("set_event", "\n".join(SCHEDULER_EVENTS))
    write("trace", "")
    write("tracing_on", "1")
    try:
        yield lines
    finally:
        write("tracing_on", "0")
        lines += (TRACEFS / "trace").read_text(errors="replace").splitlines()
        write("set_event", "")
        write("trace", "")


def silent_gaps_us(lines: Iterable[str], cpu: int, start_s: float, end_s: float, *, over_us: float = 1000.0) -> list[float]:
    """The stretches [µs] over ``over_us`` between two consecutive events on ``cpu`` in [start_s, end_s]
    (CLOCK_MONOTONIC) during which a task, not the idle one, was running there, longest first.

    A tick process computes 0.02-0.3 ms at a time (a schedule's intake, the longest, up to ~0.6 ms cold), and
    any wake-up, switch or interrupt on its CPU is an event; a stretch of over a millisecond with none while
    it runs is time the virtual CPU did not run: the hypervisor's, which /proc/stat's steal (10 ms steps)
    cannot resolve. (At HZ = 250 a task computing for 4 ms sees no event either: meaningful only on a CPU
    whose tasks never compute that long, the tick CPU's while it ticks.)
    """
    gaps, last, running = [], None, None
    for line in lines:
        m = _EVENT_LINE.match(line)
        if m is None or int(m["cpu"]) != cpu:
            continue
        t = float(m["t"])
        if last is not None and running and start_s <= last and t <= end_s and (t - last) * 1e6 > over_us:
            gaps.append((t - last) * 1e6)
        if m["event"] == "sched_switch" and (next_pid := _NEXT_PID.search(m["rest"])):
            running = int(next_pid[1]) != 0
        elif running is None:
            running = int(m["pid"]) != 0  # the task the first event came from
        last = t
    return sorted(gaps, reverse=True)
