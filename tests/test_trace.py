"""The per-message trace: a lockstep tick split into hops, late commands by cause, the CPU a node reports."""

from __future__ import annotations

import time

import pytest

from nodes.bus import trace
from nodes.bus.node import NodeHealth, status_message
from protocol import messages as msg


def _chain(ticks: int, gains_at: int | None = None) -> dict[str, list[list]]:
    """Rows of a made-up lockstep chain: tick k starts at k ms, and every hop takes a known time [µs]:
    plant encode 10, put 20; callback 100 after the put began; loop 5 after; decode 30; firmware step 40,
    encode 8; command callback 90 after its put began; loop 6, decode 25; plant step to the next encode."""
    plant, firmware = [], []
    for k in range(ticks):
        t = k * 1_000_000
        plant.append(["put", "state", k, t, t + 10_000, t + 30_000])
        cb = t + 10_000 + 100_000
        firmware.append(["recv", "state", k, cb, cb + 5_000, cb + 35_000])
        put = cb + 35_000 + 40_000
        firmware.append(["put", "command", k, put, put + 8_000, put + 20_000])
        ccb = put + 8_000 + 90_000
        plant.append(["recv", "command", k, ccb, ccb + 6_000, ccb + 31_000])
    if gains_at is not None:
        t = gains_at * 1_000_000 + 150_000
        firmware.append(["recv", "gains", gains_at, t - 1000, t, t + 1000])
    return {"plant": plant, "firmware": firmware}


def test_tick_hops_are_the_differences_of_the_traced_times():
    hops, updates = trace.tick_hops(_chain(5, gains_at=2))
    assert hops.shape == (4, len(trace.HOPS))  # the last tick has no State after it
    expected = [10, 20, 100, 5, 30, 40, 8, 90, 6, 25, 1000 - 10 - 100 - 5 - 30 - 40 - 8 - 90 - 6 - 25, 1000]
    assert hops[0].tolist() == pytest.approx(expected)
    assert sum(hops[0, :-1]) - hops[0, 1] == pytest.approx(hops[0, -1])  # the hops (put aside) make up the tick
    assert updates.tolist() == [False, False, True, False]  # the schedule came between State(2) and Command(2)
    s = trace.summary(_chain(5, gains_at=2))
    assert s["ticks"] == 3 and s["update_ticks"] == 1 and s["hops_us"]["tick"]["p50"] == 1000


def test_late_commands_are_put_down_to_what_happened_meanwhile():
    rows = _chain(6)
    for row in rows["plant"]:
        if row[:3] in (["recv", "command", 1], ["recv", "command", 3], ["recv", "command", 4]):
            row[3:] = [v + 900_000 for v in row[3:]]  # 303 µs + 900 µs after State(k): late
    rows["firmware"].append(["recv", "gains", 0, 1_100_000, 1_200_000, 1_400_000])  # during tick 1
    rows["plant"].append(["gc", 0, 3_500_000, 3_600_000, 0, 0])  # during tick 3
    assert trace.late_commands(rows) == {"gain schedule": 1, "status": 0, "garbage collection": 1, "none of these": 1}


def test_a_trace_keeps_its_rows_flat_and_writes_them(tmp_path):
    t = trace.Trace(tmp_path / "plant-1.trace.json")
    t.add(("put", "state", 3, 1, 2, 3))
    t.add(("recv", "command", 3, 4, 5, 6))
    t.write()
    assert trace.load(tmp_path) == {"plant": [["put", "state", 3, 1, 2, 3], ["recv", "command", 3, 4, 5, 6]]}


def test_status_carries_the_cpu_spent_since_the_node_started_its_run():
    health = NodeHealth("plant")
    header = msg.Header(robot="doggy", publisher="plant", sequence=0)
    assert "cpu_us" not in status_message(health, header, 0).counters
    health.start_cpu_clock()
    start = time.process_time()
    while time.process_time() - start < 0.02:
        pass
    cpu_us = status_message(health, header, 0).counters["cpu_us"]
    assert 20_000 <= cpu_us < 60_000
