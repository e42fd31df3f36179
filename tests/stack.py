"""Run the real stack (launch.py and its node processes) from tests, and always stop it.

Every run gets its own robot name and loopback port, so parallel test workers
never hear each other. Processes are stopped by PID — launch's Popen, and the
children listed in its run directory's pids.json — even when a test fails.
"""

from __future__ import annotations

import json
import os
import re
import secrets
import signal
import subprocess
import sys
import threading
import time
import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from nodes.run.supervise import free_port  # noqa: E402

REALTIME = pytest.mark.xdist_group("realtime")
"""For a test that starts a realtime stack: launch runs its plant and firmware under SCHED_FIFO on the
last CPU, and two such stacks at once there starve each other (a realtime run lost its firmware for
0.5 s beside another); with ``--dist loadgroup`` (dev.py) these tests run one after the other."""


def unique_robot() -> str:
    return f"t{uuid.uuid4().hex[:10]}"


def env() -> dict[str, str]:
    e = dict(os.environ)
    e["PYTHONPATH"] = os.pathsep.join([str(ROOT), str(ROOT / "tests"), e.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    for name in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        e.setdefault(name, "1")
    return e


def run_config_file(tmp: Path, robot: str, scenario: str = "a", *, run_id: int = 1, **overrides) -> Path:
    """A run configuration, as launch writes it, for nodes started without launch (``overrides``: Scenario fields)."""
    import dataclasses

    from nodes.run.config import resolve
    from nodes.run.scenarios import scenario as named

    path = tmp / f"{robot}-run-config.json"
    path.write_text(resolve(dataclasses.replace(named(scenario), **overrides), robot=robot, run_id=run_id).to_json())
    return path


def kill_pid(pid: int) -> None:
    try:
        os.kill(pid, signal.SIGKILL)
    except (ProcessLookupError, PermissionError):
        pass


class Run:
    """A launch.py process and what it leaves behind."""

    def __init__(self, tmp: Path, *args: str, robot: str | None = None, port: int | None = None,
                 prefix: tuple[str, ...] = ()) -> None:
        """``prefix``: what launch runs under, e.g. ("ip", "netns", "exec", NAME) (it execs, keeping the PID)."""
        self.robot = robot or unique_robot()
        self.port = port or free_port()
        # The run id launch gives every node, known to the test (to talk to the run), unless the test gives one.
        self.run_id = int(args[args.index("--run-id") + 1]) if "--run-id" in args else secrets.randbits(63) + 1
        run_args = () if "--run-id" in args else ("--run-id", str(self.run_id))
        self.run_dir = tmp / f"run-{self.robot}"
        self.json_path = tmp / f"{self.robot}.json"
        self.argv = [*prefix, sys.executable, str(ROOT / "launch.py"), "--robot", self.robot, "--port", str(self.port),
                     "--run-dir", str(self.run_dir), "--recordings", str(tmp), "--json", str(self.json_path),
                     "--no-progress", *run_args, *args]
        self.process = subprocess.Popen(self.argv, cwd=ROOT, env=env(), stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                        text=True, start_new_session=True)
        self._lines: list[str] = []
        self._reader = threading.Thread(target=lambda: self._lines.extend(self.process.stdout), daemon=True)
        self._reader.start()

    @property
    def output(self) -> str:
        """What launch has printed so far (stdout and stderr)."""
        return "".join(self._lines)

    def wait_for_line(self, pattern: str, timeout: float = 120.0) -> re.Match:
        """The first line of launch's output that matches ``pattern`` (a regular expression), waiting for it."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            for line in list(self._lines):
                if match := re.search(pattern, line):
                    return match
            if self.process.poll() is not None and not self._reader.is_alive():
                break
            time.sleep(0.05)
        raise TimeoutError(f"launch printed no line matching {pattern!r} within {timeout} s:\n{self.output}")

    @property
    def endpoint(self) -> str:
        return f"tcp/127.0.0.1:{self.port}"

    def pids(self, timeout: float = 120.0, nodes=("plant", "firmware", "optimiser", "goal")) -> dict[str, int]:
        """The node PIDs launch wrote (it adds each as it starts it), waiting until all of ``nodes`` are in."""
        path = self.run_dir / "pids.json"
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if path.exists():
                try:
                    pids = json.loads(path.read_text())
                    if set(nodes) <= set(pids):
                        return pids
                except json.JSONDecodeError:
                    pass  # being written
            time.sleep(0.05)
        raise TimeoutError(f"{path} did not list {list(nodes)} within {timeout} s")

    def wait(self, timeout: float = 300.0) -> int:
        try:
            self.process.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            self.stop()
            self.process.wait()
            raise
        finally:
            self._reader.join(timeout=10)
        return self.process.returncode

    def result(self) -> dict:
        return json.loads(self.json_path.read_text())["experiments"]

    def log(self, node: str) -> str:
        return (self.run_dir / f"{node}.log").read_text(errors="replace")

    def stop(self) -> None:
        """Kill launch and every child it started, by PID."""
        if self.process.poll() is None:
            kill_pid(self.process.pid)
        path = self.run_dir / "pids.json"
        if path.exists():
            for pid in json.loads(path.read_text()).values():
                kill_pid(pid)


@contextmanager
def launched(tmp: Path, *args: str, **kwargs) -> Iterator[Run]:
    run = Run(tmp, *args, **kwargs)
    try:
        yield run
    finally:
        run.stop()
        if run.process.stdout and not run.process.stdout.closed:
            run.process.stdout.close()


@contextmanager
def processes(*argvs: list[str], prefix: tuple[str, ...] = ()) -> Iterator[list[subprocess.Popen]]:
    """Start node processes directly (each argv after ``prefix``, e.g. ``ip netns exec NS``); kill them by PID
    on the way out."""
    started: list[subprocess.Popen] = []
    try:
        for argv in argvs:
            started.append(subprocess.Popen([*prefix, *argv], cwd=ROOT, env=env(), stdout=subprocess.PIPE,
                                            stderr=subprocess.STDOUT, text=True, start_new_session=True))
        yield started
    finally:
        for p in started:
            if p.poll() is None:
                kill_pid(p.pid)
            try:
                p.communicate(timeout=10)
            except subprocess.TimeoutExpired:
                pass
