"""Child processes of a run: start each in its own session, tied to launch's life, stop each by PID."""

from __future__ import annotations

import itertools
import os
import random
import signal
import socket
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

__all__ = ["ROOT", "CONTROL_NODES", "OBSERVER_NICE", "Child", "stop_process", "claim_stem", "free_port",
           "lower_own_priority"]

ROOT = Path(__file__).resolve().parents[2]
"""The checkout: children run with it as their working directory."""


def _die_with_parent() -> None:
    """In the child, before exec: ask Linux for SIGTERM when the parent (launch) dies."""
    if sys.platform.startswith("linux"):
        import ctypes

        PR_SET_PDEATHSIG = 1
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGTERM)


CONTROL_NODES = ("plant", "firmware", "optimiser", "tracker")
OBSERVER_NICE = 10
"""Niceness added to the children outside the control loop (recorder, viewer, goal): they may lag a
few ms behind, the optimiser sharing their CPU in realtime may not. With equal niceness an update of
~5 ms CPU took 27 ms of wall time in realtime batting, time-sliced with the recorder. Each child
runs in a session of its own, and where Linux groups sessions (autogroup) it shares the CPU between
the groups first, so the observer's group gets the niceness too: with the process alone reniced,
lockstep batting's update ticks took 4.6-4.9 ms (median; 4.2-4.3 with the group), the recorder
beside the optimiser on CPU 0. (Not launch itself until every child has started: Linux niceness is
per thread and inherited, so a reniced launch would start the control nodes reniced too; and
launch's group is its caller's session.)"""


def _lower_own_autogroup(nice: int) -> None:
    """Linux's autogroup: give this process's session group the niceness ``nice`` (in the child, after setsid)."""
    try:
        with open("/proc/self/autogroup", "w") as f:
            f.write(str(nice))
    except OSError:  # no autogroups here (another OS, or a kernel without them): niceness alone decides
        pass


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


def claim_stem(directory: Path, name: str, *, logs: bool) -> Path:
    """The path stem of one run's files: ``directory/name``, or ``name-1``, ``-2``, … if taken.

    Taken: its ``.mcap`` or ``.rrd`` exists, or (``logs``) its log folder ``<stem>-logs`` does. With
    ``logs`` the folder is created here, exclusively: two launches in the same second with the same
    scenario get one folder each (the recorder suffixes its file the same way, nodes.recorder.create_file).
    """
    directory.mkdir(parents=True, exist_ok=True)
    for n in itertools.count():
        stem = directory / (name if n == 0 else f"{name}-{n}")
        if stem.with_suffix(".mcap").exists() or stem.with_suffix(".rrd").exists():
            continue
        if not logs:
            return stem
        try:
            Path(f"{stem}-logs").mkdir()
        except FileExistsError:
            continue
        return stem
    raise AssertionError("unreachable")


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
    fifo: int | None = None  # SCHED_FIFO priority (nodes.run.placement.tick_priority), None: the normal policy

    def _before_exec(self) -> None:
        _die_with_parent()
        if self.cpus:
            os.sched_setaffinity(0, self.cpus)  # before exec: every thread of the node inherits it
        if self.nice:
            os.nice(self.nice)
            _lower_own_autogroup(self.nice)
        if self.fifo is not None:  # permitted, as launch found out: every thread of the node inherits it
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(self.fifo))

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
