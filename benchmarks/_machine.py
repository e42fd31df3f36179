"""What machine a benchmark ran on (printed beside every median)."""

from __future__ import annotations

import argparse
import os
import platform
from collections.abc import Callable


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
