"""Where the processes of a run execute: CPU affinity, and Linux's PM QoS request that keeps idle CPUs awake."""

from __future__ import annotations

import contextlib
import os
import struct
import tempfile
import threading
from collections.abc import Iterable, Iterator
from pathlib import Path

__all__ = ["TICK_PROCESSES", "TICK_PRIORITY", "TickCpusTaken", "claim_tick_cpus", "cpu_placement", "tick_cpus", "idle_cpus_awake",
           "tick_priority", "format_placement"]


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

TICK_PRIORITY = 50
"""SCHED_FIFO priority of the tick processes in realtime (as cyclictest's -p; above the kernel's
threaded interrupts' default, below its own watchdogs at 99)."""


def tick_priority(enabled: bool) -> tuple[int | None, str]:
    """Whether the tick processes may run under SCHED_FIFO at TICK_PRIORITY here: (the priority or None,
    what happened, for the log).

    In realtime a tick is late if its chain (State → firmware → Command → plant) is held up past
    the period. Under the normal policy a woken thread of the chain may wait for whatever runs on
    its CPU (a kernel worker, the other node's longer work) until the scheduler preempts it;
    under SCHED_FIFO it runs at once unless another of the chain's threads does. Realtime batting,
    six alternating pairs on the 2-core VM: p99 lateness 19-63 µs against 1-15 µs, missed ticks
    5-11 a run against 2-9 (later runs with it missed up to 14: docs/performance.md). Only in
    realtime: a lockstep chain keeps its CPU busy, and a SCHED_FIFO task that does so is
    throttled by the kernel (sched_rt_runtime_us) in 50 ms stalls.
    Needs root, CAP_SYS_NICE or an RLIMIT_RTPRIO of TICK_PRIORITY; tried on a short-lived thread
    of this process (the policy is per thread on Linux), so launch itself stays as it is.
    """
    if not enabled:
        return None, "off"
    if not hasattr(os, "SCHED_FIFO"):
        return None, "not available on this OS"
    outcome: list[str] = []

    def attempt() -> None:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(TICK_PRIORITY))
        except OSError as error:
            outcome.append(error.strerror or str(error))

    probe = threading.Thread(target=attempt)
    probe.start()
    probe.join()
    if outcome:
        return None, f"not permitted ({outcome[0]}); normal scheduling"
    return TICK_PRIORITY, f"SCHED_FIFO {TICK_PRIORITY}"


@contextlib.contextmanager
def background() -> Iterator[None]:
    """Run the block one SCHED_FIFO priority below the calling thread's if it runs under SCHED_FIFO (a tick
    process in realtime, ``tick_priority``), and return to it after; elsewhere a no-op.

    Threads of one SCHED_FIFO priority do not preempt each other: while the firmware's main thread
    took in a gain schedule or published its Status right after a Command, its own Zenoh thread
    (sending that Command) and the plant's threads (receiving it) waited until it blocked. Traced
    realtime batting: a Command took 316 µs from its put to the plant's callback on the ticks with a
    Status and 418 µs with a schedule taken in, against 87 µs on the others; with this block around
    that work, 130 µs on the Status ticks, and the schedules no longer held a Command up. One below,
    not the normal policy: there the work shared the CPU with any other process (the suite's other
    worker), holding the GIL its own tick threads need, and a realtime run lost its firmware for 0.5 s.
    """
    if not hasattr(os, "sched_getscheduler") or os.sched_getscheduler(0) != os.SCHED_FIFO:
        yield
        return
    priority = os.sched_getparam(0).sched_priority
    os.sched_setparam(0, os.sched_param(max(priority - 1, 1)))  # lowering one's own priority is always permitted
    try:
        yield
    finally:
        os.sched_setparam(0, os.sched_param(priority))  # permitted: this thread had it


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


def tick_cpus(placement: dict[str, set[int]], without: Iterable[str] = ()) -> set[int]:
    """The CPUs the tick processes started here (TICK_PROCESSES but ``without``) may run on under ``placement``."""
    everywhere = set(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else set(range(os.cpu_count() or 1))
    here = [name for name in TICK_PROCESSES if name not in set(without)]
    return set().union(*(placement.get(name, placement.get("rest", everywhere)) for name in here))


class TickCpusTaken(RuntimeError):
    """Another realtime run's tick processes hold a CPU this one's would run on."""


@contextlib.contextmanager
def claim_tick_cpus(cpus: Iterable[int], *, directory: Path | None = None) -> Iterator[None]:
    """Hold this host's claim on ``cpus`` for a realtime run's tick processes while the block runs; raise
    TickCpusTaken if another process holds one of them.

    Two realtime runs whose plant and firmware share a CPU starve each other: four SCHED_FIFO processes on
    it, each run's tick chain waiting for the other's (two at once in the test suite: a plant stalled for
    0.5 s, then lost its firmware). The claim is an exclusive ``flock`` per CPU on
    ``<directory>/tloc-realtime-cpu<N>.lock`` (default: the temporary directory), which the kernel releases
    when its holder ends however it ends; the file names the holder's PID for the message. Where flock
    does not exist (not POSIX), nothing is claimed.
    """
    try:
        import fcntl
    except ImportError:
        yield
        return
    directory = Path(tempfile.gettempdir()) if directory is None else directory
    held: list[int] = []
    try:
        for cpu in sorted(set(cpus)):
            path = directory / f"tloc-realtime-cpu{cpu}.lock"
            try:
                fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o666)
            except PermissionError:  # another user's claim file: flock works on a read-only descriptor too
                fd = os.open(path, os.O_RDONLY)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                holder = os.pread(fd, 32, 0).decode("ascii", errors="replace").strip() or "unknown"
                os.close(fd)
                raise TickCpusTaken(
                    f"CPU {cpu} runs the plant and firmware of another realtime run (launch PID {holder}; {path}): two "
                    "realtime runs on one CPU starve each other; wait for it to end, give this run other CPUs "
                    "(--cpus), or run it --mode lockstep") from None
            held.append(fd)
            with contextlib.suppress(OSError):  # read-only: the claim holds, the PID is not written
                os.ftruncate(fd, 0)
                os.pwrite(fd, f"{os.getpid()}\n".encode("ascii"), 0)
        yield
    finally:
        for fd in held:
            os.close(fd)
