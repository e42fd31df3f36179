"""Where the processes of a run execute: CPU affinity, and Linux's PM QoS request that keeps idle CPUs awake."""

from __future__ import annotations

import contextlib
import os
import struct
from collections.abc import Iterator

__all__ = ["TICK_PROCESSES", "cpu_placement", "idle_cpus_awake", "format_placement"]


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
    benchmarks/bench_stack.py: see docs/performance.md.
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
