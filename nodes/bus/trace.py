"""Per-message timing of a running stack: where a lockstep tick's time goes, hop by hop.

    TLOC_TRACE_DIR=DIR python launch.py ...      # every node writes DIR/<node>-<pid>.trace.json
    python -m nodes.bus.trace DIR                # median / p99 per hop of the plant → firmware → plant chain

Off unless ``TLOC_TRACE_DIR`` is set when a transport is made: the transport
then records one row per message it publishes or takes in (:meth:`Trace.add`
with its clock reads: ~1 µs) and writes them when it closes. Times are
CLOCK_MONOTONIC [ns], one clock for every process on the host, so rows of
different nodes compare.

Rows (JSON lists):

* ``["put", topic, tick, t_encode, t_put, t_sent]``: the transport began to
  encode the message, handed the bytes to Zenoh's ``put``, and ``put`` returned;
* ``["recv", topic, tick, t_callback, t_taken, t_decoded]``: Zenoh's
  subscriber callback had the payload, the node's loop took it from the
  inbox, and it was decoded;
* ``["gc", generation, t_start, t_end, 0, 0]``: a garbage collection in the process.

``tick`` is the message's ``tick`` (``first_tick`` for a gain schedule), -1
for messages without one. A lockstep tick k is State(k) put by the plant →
taken by the firmware → Command(k) put → taken by the plant → State(k+1) put;
:func:`tick_hops` splits it into the hops below.
"""

from __future__ import annotations

import argparse
import gc
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

__all__ = ["TRACE_ENV", "Trace", "trace_from_env", "load", "HOPS", "tick_hops", "gc_pauses", "summary", "late_commands",
           "format_summary"]

TRACE_ENV = "TLOC_TRACE_DIR"


ROW = 6
"""Fields per row."""


class Trace:
    """The rows of one node's transport, written to ``path`` on :meth:`write`.

    Kept in one flat list of ints and interned strings: a list of row tuples would add an object
    for the garbage collector per row, and the collections it triggers would be the trace's own."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self._flat: list = []
        self.add = self._flat.extend
        """``add((kind, topic, tick, t0, t1, t2))``: record one row."""
        self._gc_start = 0
        gc.callbacks.append(self._on_gc)

    @property
    def rows(self) -> list[list]:
        flat = self._flat
        return [flat[i:i + ROW] for i in range(0, len(flat), ROW)]

    def _on_gc(self, phase: str, info: dict) -> None:
        if phase == "start":
            self._gc_start = time.monotonic_ns()
        else:
            self.add(("gc", info["generation"], self._gc_start, time.monotonic_ns(), 0, 0))

    def write(self) -> None:
        if self._on_gc in gc.callbacks:
            gc.callbacks.remove(self._on_gc)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.path.write_text(json.dumps(self.rows))


def trace_from_env(node: str) -> Trace | None:
    """A Trace for this node if ``TLOC_TRACE_DIR`` is set, else None (and no cost)."""
    directory = os.environ.get(TRACE_ENV)
    return Trace(Path(directory) / f"{node}-{os.getpid()}.trace.json") if directory else None


def load(directory: Path) -> dict[str, list[list]]:
    """The rows of every node traced in ``directory``, by node name (the file name before its pid)."""
    rows: dict[str, list[list]] = {}
    for path in sorted(Path(directory).glob("*.trace.json")):
        rows.setdefault(path.name.rsplit("-", 1)[0], []).extend(json.loads(path.read_text()))
    return rows


HOPS = (
    "plant encodes State",
    "plant put State",  # Zenoh's put, until it returns
    "State put → firmware callback",  # from the put's start to the firmware's subscriber callback
    "firmware callback → loop",  # the firmware's inbox
    "firmware decodes State",
    "firmware step",  # u = K̄·(x, 1) and the Command
    "firmware encodes Command",
    "Command put → plant callback",
    "plant callback → loop",
    "plant decodes Command",
    "plant step",  # integrate [t_k, t_k+1), bat motion, State(k+1)
    "tick",  # State(k)'s encode to State(k+1)'s
)


def _by_tick(rows: list[list], kind: str, topic: str) -> dict[int, list]:
    return {row[2]: row for row in rows if row[0] == kind and row[1] == topic}


def tick_hops(rows: dict[str, list[list]]) -> tuple[np.ndarray, np.ndarray]:
    """Each complete lockstep tick's hops [µs], (ticks, len(HOPS)), and whether the firmware took in a gain
    schedule inside it (an update tick: it waited for the optimiser), (ticks,)."""
    plant, firmware = rows.get("plant", []), rows.get("firmware", [])
    state_put, command_in = _by_tick(plant, "put", "state"), _by_tick(plant, "recv", "command")
    state_in, command_put = _by_tick(firmware, "recv", "state"), _by_tick(firmware, "put", "command")
    gains_in = sorted(row[4] for row in firmware if row[0] == "recv" and row[1] == "gains")
    hops, updates = [], []
    for k in sorted(state_put):
        if not all(k in table for table in (state_in, command_put, command_in)) or k + 1 not in state_put:
            continue
        sp, si, cp, ci, nxt = state_put[k], state_in[k], command_put[k], command_in[k], state_put[k + 1]
        hops.append([sp[4] - sp[3], sp[5] - sp[4], si[3] - sp[4], si[4] - si[3], si[5] - si[4], cp[3] - si[5],
                     cp[4] - cp[3], ci[3] - cp[4], ci[4] - ci[3], ci[5] - ci[4], nxt[3] - ci[5], nxt[3] - sp[3]])
        updates.append(bool(np.searchsorted(gains_in, cp[3]) - np.searchsorted(gains_in, si[4])))
    return np.array(hops, dtype=float).reshape(-1, len(HOPS)) * 1e-3, np.array(updates, dtype=bool)


def gc_pauses(rows: dict[str, list[list]]) -> dict[str, dict]:
    """Per node, the garbage collections while the plant ticked: how many and the longest [µs]."""
    puts = [row[3] for row in rows.get("plant", []) if row[0] == "put" and row[1] == "state"]
    if not puts:
        return {}
    first, last = min(puts), max(puts)
    pauses = {node: [(row[3] - row[2]) * 1e-3 for row in node_rows if row[0] == "gc" and first <= row[2] <= last]
              for node, node_rows in rows.items()}
    return {node: {"count": len(p), "max_us": round(max(p), 1) if p else 0.0} for node, p in pauses.items()}


def summary(rows: dict[str, list[list]]) -> dict:
    """Median and p99 per hop [µs] over the ticks without an update, the ticks counted, and the
    garbage collections meanwhile."""
    hops, updates = tick_hops(rows)
    plain = hops[~updates]
    if not len(plain):
        return {"ticks": 0, "update_ticks": int(updates.sum()), "hops_us": {}, "gc": gc_pauses(rows)}
    return {"ticks": len(plain), "update_ticks": int(updates.sum()), "gc": gc_pauses(rows),
            "hops_us": {name: {"p50": round(float(np.median(plain[:, i])), 1),
                               "p99": round(float(np.percentile(plain[:, i], 99)), 1)}
                        for i, name in enumerate(HOPS)}}


def late_commands(rows: dict[str, list[list]], period_ns: int = 1_000_000) -> dict[str, int]:
    """Realtime: the ticks whose Command reached the plant more than a period after State(k) went out
    (about the plant's missed ticks), by what else the plant's and the firmware's processes did meanwhile:
    took in a gain schedule, a Status, collected garbage, or none of these (the chain itself, or the host)."""
    plant, firmware = rows.get("plant", []), rows.get("firmware", [])
    state_put, command_in = _by_tick(plant, "put", "state"), _by_tick(plant, "recv", "command")
    busy = {"gain schedule": [(r[4], r[5]) for r in firmware if r[0] == "recv" and r[1] == "gains"],
            "status": [(r[4], r[5]) for r in plant + firmware if r[0] == "recv" and r[1] == "status"],
            "garbage collection": [(r[2], r[3]) for r in plant + firmware if r[0] == "gc"]}
    late = dict.fromkeys((*busy, "none of these"), 0)
    for k, put in state_put.items():
        if k not in command_in or command_in[k][3] - put[4] <= period_ns:
            continue
        start, end = put[4], command_in[k][3]
        cause = next((name for name, spans in busy.items() if any(a < end and b > start for a, b in spans)), "none of these")
        late[cause] += 1
    return late


def format_summary(s: dict) -> str:
    lines = [f"lockstep tick, hop by hop, over {s['ticks']} ticks without an update "
             f"({s['update_ticks']} update ticks left out) [µs]:", f"  {'hop':<32} {'p50':>8} {'p99':>8}"]
    lines += [f"  {name:<32} {v['p50']:>8.1f} {v['p99']:>8.1f}" for name, v in s["hops_us"].items()]
    lines.append("garbage collections while the plant ticked: " + ", ".join(
        f"{node} {g['count']} (longest {g['max_us']:.0f} µs)" for node, g in s["gc"].items()))
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m nodes.bus.trace", description=__doc__.split("\n\n")[0])
    parser.add_argument("directory", type=Path, help=f"the {TRACE_ENV} of a traced run")
    parser.add_argument("--json", action="store_true", help="print the summary as JSON")
    parser.add_argument("--realtime", action="store_true", help="also count the late commands by what else happened meanwhile")
    args = parser.parse_args(argv)
    rows = load(args.directory)
    s = summary(rows) | ({"late_commands": late_commands(rows)} if args.realtime else {})
    print(json.dumps(s, indent=2) if args.json else format_summary(s)
          + (f"\nlate commands (over 1 ms after their State), by what else happened meanwhile: {s['late_commands']}"
             if args.realtime else ""))
    return 0 if s["ticks"] else 1


if __name__ == "__main__":
    sys.exit(main())
