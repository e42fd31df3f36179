"""Drop the package's numba caches when any of its sources changed.

numba caches each compiled kernel beside its module and checks only that
module's own source stamp on loading it (numba issue #1833, a documented limitation). A kernel compiles
in the njit functions it calls from other modules, so after one of those
changed — the plant's RK4 or the linearisation after dynamics.py — its cache
would go on running the old callee, silently. The package keeps one stamp of
all its sources beside the caches; when it differs, every cached kernel of the
package is deleted and compiled afresh on first use.

Cache hygiene, not numerics: the package's ``__init__`` calls it once at import.
"""

from __future__ import annotations

import hashlib
from pathlib import Path

STAMP_FILE = "numba-sources.stamp"


def sources_stamp(package: Path) -> str:
    """A digest of the name, size and modification time of every ``*.py`` in ``package`` (what numba stamps)."""
    entries = [f"{path.name}:{stat.st_size}:{stat.st_mtime_ns}"
               for path in sorted(package.glob("*.py")) for stat in (path.stat(),)]
    return hashlib.sha256("\n".join(entries).encode()).hexdigest()


def clear_stale_kernels(package: Path) -> bool:
    """Delete ``package/__pycache__``'s numba caches (``*.nbi``, ``*.nbc``) unless they were written for the
    sources as they are now; return whether it did.

    A read-only install is left alone: numba then caches elsewhere, and an install rewrites every file,
    whose own stamps numba does check.
    """
    cache, stamp = package / "__pycache__", sources_stamp(package)
    try:
        if (cache / STAMP_FILE).read_text() == stamp:
            return False
    except OSError:
        pass
    try:
        cache.mkdir(exist_ok=True)
        for path in [*cache.glob("*.nbi"), *cache.glob("*.nbc")]:
            path.unlink(missing_ok=True)
        (cache / STAMP_FILE).write_text(stamp)
    except OSError:
        return False
    return True
