#!/usr/bin/env python3
"""Set up the project and run its main job or its tests, on a machine with only Python 3.11+.

    python3 dev.py run [ARGS...]          set up, then run the main job: the distributed stack (launch.py ARGS)
    python3 dev.py experiments [ARGS...]  set up, then run the paper's experiments in one process (default: --all)
    python3 dev.py test [ARGS...]         set up, then run the whole test suite (ARGS go to pytest)
    python3 dev.py setup                  only set up

Set-up creates ./.venv and installs the project with its test extras into it
(editable), skipping the install when pyproject.toml has not changed since.
"""

from __future__ import annotations

import hashlib
import os
import subprocess
import sys
import venv
from pathlib import Path

ROOT = Path(__file__).resolve().parent
VENV = ROOT / ".venv"
PYTHON = VENV / ("Scripts/python.exe" if os.name == "nt" else "bin/python")
STAMP = VENV / ".tloc-installed"


def _fingerprint() -> str:
    return hashlib.sha256((ROOT / "pyproject.toml").read_bytes()).hexdigest()


def setup() -> None:
    if sys.version_info < (3, 11):  # noqa: UP036  (dev.py runs under whatever python3 is there)
        sys.exit(f"tloc needs Python 3.11 or newer, this is {sys.version.split()[0]}")
    if not PYTHON.exists():
        print(f"creating {VENV} …", flush=True)
        venv.EnvBuilder(with_pip=True).create(VENV)
    if STAMP.exists() and STAMP.read_text() == _fingerprint():
        return
    print("installing tloc and its dependencies into .venv (first time: a few minutes) …", flush=True)
    pip = [str(PYTHON), "-m", "pip", "--disable-pip-version-check", "-q"]
    subprocess.run([*pip, "install", "--upgrade", "pip"], check=True)
    subprocess.run([*pip, "install", "-e", f"{ROOT}[test]"], check=True)
    STAMP.write_text(_fingerprint())


def _env() -> dict[str, str]:
    env = dict(os.environ)
    # Several processes share the cores: one BLAS thread each.
    for name in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        env.setdefault(name, "1")
    return env


def run(args: list[str]) -> int:
    return subprocess.run([str(PYTHON), str(ROOT / "launch.py"), *args], cwd=ROOT, env=_env()).returncode


def experiments(args: list[str]) -> int:
    command = [str(PYTHON), "-m", "nodes.experiments", *(args or ["--all"])]
    return subprocess.run(command, cwd=ROOT, env=_env()).returncode


def test(args: list[str]) -> int:
    # Two pytest workers for two cores; each test that starts processes cleans up after itself. loadgroup:
    # the tests marked xdist_group("realtime") run on one worker, one after the other (tests/stack.py).
    command = [str(PYTHON), "-m", "pytest", "-n", "2", "--dist", "loadgroup", *args]
    return subprocess.run(command, cwd=ROOT, env=_env()).returncode


def main(argv: list[str]) -> int:
    jobs = {"run": run, "experiments": experiments, "test": test, "setup": lambda _: 0}
    if not argv or argv[0] not in jobs:
        print(__doc__)
        return 0 if argv and argv[0] in ("-h", "--help") else 2
    setup()
    return jobs[argv[0]](argv[1:])


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
