"""tloc_core drops its numba caches when a source changed: numba alone would keep a kernel that calls into a
changed module (numba issue #1833). Shown on a two-module package in a temporary directory, compiled and
run in fresh processes as a user's runs would be."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from tloc_core._kernel_cache import STAMP_FILE, clear_stale_kernels, sources_stamp

ROOT = Path(__file__).resolve().parent.parent

CALLEE = "from numba import njit\n\n\n@njit(cache=True)\ndef f():\n    return {value}\n"
CALLER = "from numba import njit\n\nfrom .a import f\n\n\n@njit(cache=True)\ndef g():\n    return f() + 10.0\n"
HOOK = "from pathlib import Path\n\nfrom tloc_core._kernel_cache import clear_stale_kernels\n\nclear_stale_kernels(Path(__file__).parent)\n"


def _package(where: Path, *, hook: bool) -> Path:
    package = where / ("hooked" if hook else "bare")
    package.mkdir()
    (package / "__init__.py").write_text(HOOK if hook else "")
    (package / "a.py").write_text(CALLEE.format(value=1.0))
    (package / "b.py").write_text(CALLER)
    return package


def _g(package: Path) -> float:
    """g() = f() + 10 of ``package``, in a fresh process (numba loads or writes its caches there)."""
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(package.parent), str(ROOT)]), "OPENBLAS_NUM_THREADS": "1"}
    env.pop("NUMBA_CACHE_DIR", None)
    out = subprocess.run([sys.executable, "-c", f"from {package.name}.b import g; print(g())"], env=env,
                         capture_output=True, text=True, timeout=120, check=True)
    return float(out.stdout)


def _change_callee(package: Path, value: float) -> None:
    path = package / "a.py"
    path.write_text(CALLEE.format(value=value))
    stat = path.stat()
    os.utime(path, ns=(stat.st_atime_ns, stat.st_mtime_ns + 2_000_000_000))  # a stamp that surely differs


@pytest.mark.parametrize("hook", [False, True])
def test_a_kernel_runs_its_callees_new_code_only_with_the_hook(tmp_path: Path, hook: bool) -> None:
    package = _package(tmp_path, hook=hook)
    assert _g(package) == 11.0
    assert any(package.glob("__pycache__/b.g-*.nbi"))  # cached: the next run loads g from disk
    _change_callee(package, 2.0)
    # numba alone loads g's cache, which has the old f compiled in: the hook is what gives 12.
    assert _g(package) == (12.0 if hook else 11.0)


def test_the_stamp_follows_the_sources_and_clearing_keeps_other_files(tmp_path: Path) -> None:
    package = _package(tmp_path, hook=False)
    cache = package / "__pycache__"
    cache.mkdir()
    for name in ("b.g-8.py311.nbi", "b.g-8.py311.1.nbc", "b.cpython-311.pyc"):
        (cache / name).write_bytes(b"x")
    stamp = sources_stamp(package)
    assert clear_stale_kernels(package)  # no stamp yet: cleared
    assert sorted(p.name for p in cache.iterdir()) == ["b.cpython-311.pyc", STAMP_FILE]
    (cache / "b.g-8.py311.nbi").write_bytes(b"x")
    assert not clear_stale_kernels(package) and (cache / "b.g-8.py311.nbi").exists()  # same sources: kept
    _change_callee(package, 3.0)
    assert sources_stamp(package) != stamp
    assert clear_stale_kernels(package) and not (cache / "b.g-8.py311.nbi").exists()
