"""tloc's numerics: pure functions and numba kernels over arrays (no I/O, bus, clock or CLI).

The one exception runs here, once: numba's caches of the package's kernels are
dropped when any of its sources changed (``_kernel_cache``: numba would keep a
kernel that calls into a changed module).
"""

from pathlib import Path

from ._kernel_cache import clear_stale_kernels

clear_stale_kernels(Path(__file__).resolve().parent)
