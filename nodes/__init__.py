"""The processes of the tloc stack, and what they share.

Importing this package sets, before numpy or zenoh load in a node process:

* one BLAS thread: several processes share two cores, and oversubscribed
  BLAS threads have been seen to slow such runs about tenfold;
* one Zenoh runtime thread (``ZENOH_RUNTIME``, all of Zenoh's runtimes
  handed over to the application runtime with one worker). By default a
  session runs about ten threads (tx, rx, accept, net, app; two each), and a
  message wakes several of them in turn; on this 2-core VM every such wake
  costs tens of µs. One thread per session shortened a lockstep plant ↔
  firmware tick by 15 % (benchmarks/bench_stack.py). Set ZENOH_RUNTIME to
  override.
"""

import os

for _name in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_name, "1")

ZENOH_RUNTIME = "(rx: (handover: app), tx: (handover: app), acc: (handover: app), net: (handover: app), app: (worker_threads: 1))"
os.environ.setdefault("ZENOH_RUNTIME", ZENOH_RUNTIME)
