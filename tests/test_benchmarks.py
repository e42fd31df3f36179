"""Every benchmark script answers --help and completes a tiny run with its JSON (speed is not asserted here)."""

import importlib.util
import json
import os
import subprocess
import sys

import pytest

from stack import REALTIME, ROOT, env

TINY = {
    "bench_optimiser.py": ["--sizes", "20", "30", "--repeat", "2"],
    "bench_dynamics.py": ["--repeat", "2"],
    "bench_lqr.py": ["--sizes", "20", "--repeat", "2"],
    "bench_protocol.py": ["--repeat", "1"],
    "bench_stack.py": ["--quick"],
    "bench_record.py": ["--quick"],
    "bench_world.py": ["--repeat", "2"],
    "bench_refinement.py": ["--seeds", "1", "--random-goals", "0"],
    "bench_tracker.py": ["--throws", "1", "--repeat", "1"],
    "bench_crocoddyl.py": ["--sizes", "20", "--rounds", "2", "--batch", "2"],
}
HAS_CROCODDYL = importlib.util.find_spec("crocoddyl") is not None  # optional: not a tloc dependency


@pytest.mark.parametrize("script", sorted(TINY))
def test_help(script):
    out = subprocess.run([sys.executable, str(ROOT / "benchmarks" / script), "--help"], cwd=ROOT, env=env(),
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 0 and "--json" in out.stdout


BAD_COUNTS = {
    "bench_optimiser.py": ["--sizes", "300", "1"], "bench_dynamics.py": ["--repeat", "0"], "bench_lqr.py": ["--repeat", "0"],
    "bench_protocol.py": ["--rounds", "0"], "bench_stack.py": ["--repeat", "0"], "bench_record.py": ["--repeat", "-2"],
    "bench_world.py": ["--repeat", "x"], "bench_refinement.py": ["--random-goals", "-1"], "bench_tracker.py": ["--throws", "0"],
    "bench_crocoddyl.py": ["--batch", "0"],
}


@pytest.mark.parametrize("script", sorted(BAD_COUNTS))
def test_a_bad_count_is_one_line_and_exit_code_2(script):
    assert set(BAD_COUNTS) == set(TINY)  # every benchmark
    out = subprocess.run([sys.executable, str(ROOT / "benchmarks" / script), *BAD_COUNTS[script]], cwd=ROOT, env=env(),
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 2 and out.stderr.count("\n") == 1 and "expected an integer >=" in out.stderr, out.stderr


@pytest.mark.timeout(600)
@pytest.mark.parametrize("script", ["bench_optimiser.py", "bench_dynamics.py", "bench_lqr.py", "bench_protocol.py",
                                    pytest.param("bench_stack.py", marks=REALTIME),  # its quick run has a realtime one
                                    "bench_world.py", "bench_refinement.py",
                                    "bench_tracker.py"])
def test_tiny_run_writes_json(script, tmp_path):
    path = tmp_path / "out.json"
    out = subprocess.run([sys.executable, str(ROOT / "benchmarks" / script), *TINY[script], "--json", str(path)],
                         cwd=ROOT, env=env(), capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stdout + out.stderr
    data = json.loads(path.read_text())
    assert data and "machine" in data
    if script == "bench_optimiser.py":
        assert set(data["iteration_ms"]) == {"20", "30"} and data["plant_step_ms"] > 0
        assert data["per_step_us"]["30"] == pytest.approx(data["iteration_ms"]["30"] / 30 * 1e3)
        fastest = data["fastest_ms"]["30"]
        assert 0 < fastest["total"] <= data["iteration_ms"]["30"]
        assert all(0 < fastest[part] <= data["parts_ms"]["30"][part] for part in ("forecast", "linearise", "discretise", "dp"))
    if script == "bench_dynamics.py":
        assert set(data["us"]) == {"f_dyn independent", "rollout", "f_dyn in the rollout", "jacobian"}
        assert all(0 < t["fastest"] <= t["median"] for t in data["us"].values())
    if script == "bench_world.py":
        assert {"plant_step", "world_step no ball", "world_step contact"} <= set(data["median_us"])
    if script == "bench_refinement.py":
        assert len(data["runs"]) == 3 and set(data["summary"]) == {"warm", "restart"}
    if script == "bench_tracker.py":
        assert set(data["ms"]) == {"wall", "cpu"} and data["frames"] > 10
        assert set(data["ms"]["cpu"]) == {"filter", "rebound_cold", "frame"}
        assert all(v["p50"] > 0 for clock in data["ms"].values() for v in clock.values())
    if script == "bench_stack.py":
        assert {"lockstep_rtf", "tick_over_roundtrip", "realtime_lateness_us", "missed_ticks", "steal_ms"} <= set(data)
        assert data["tick_over_roundtrip"] > 0 and data["roundtrip_divided_by"] in ("one_cpu", "os")
        assert data["roundtrip_transport"] == "unixsock-stream"  # what launch links its nodes by on one host
        assert "one_cpu" not in data["zenoh_round_trip_us"] or data["zenoh_round_trip_us"]["one_cpu_tcp"] > 0
        assert all(v > 0 for v in data["cpu_per_tick_us"]["a"].values())  # plant and firmware report cpu_us
        assert set(data["realtime_lateness_us"]) == {"p50", "p99", "max"}
        assert len(data["steal_ms"]["lockstep"]) == len(data["steal_ms"]["realtime"]) == 1
        assert all(v > 0 for v in data["python_loop_ms"]["start"].values())
        gaps = data["host_gaps"]
        assert gaps["seconds"] == pytest.approx(data["realtime_ticks"] * 1e-3) and gaps["over_1ms"] <= gaps["over_500us"]
        assert len(gaps["largest_us"]) == min(10, gaps["over_500us"]) and all(g > 500 for g in gaps["largest_us"])


def test_host_gaps_sees_the_time_its_cpu_spent_elsewhere():
    """A thread that holds the interpreter for ~20 ms three times takes the probe's CPU away as the host
    would: the probe counts each such stretch as a gap over 1 ms (and at most a few others)."""
    import threading
    import time

    sys.path.insert(0, str(ROOT / "benchmarks"))
    from _machine import host_gaps

    def hold() -> None:
        for _ in range(3):
            time.sleep(0.1)
            end = time.perf_counter() + 0.02
            while time.perf_counter() < end:  # pure Python: the probe gets the interpreter back only at a switch
                pass

    holder = threading.Thread(target=hold)
    holder.start()
    gaps = host_gaps(min(os.sched_getaffinity(0)), 0.5)
    holder.join()
    assert gaps["over_1ms"] >= 3 and gaps["largest_us"][0] > 1000


def test_silent_gaps_are_the_stretches_without_an_event_while_a_task_ran_on_that_cpu():
    """Synthetic ftrace lines: on CPU 1 a task runs (pid 846), then idles (a switch to pid 0), then runs again;
    another CPU's events and what lies outside the window do not count."""
    sys.path.insert(0, str(ROOT / "benchmarks"))
    from _machine import silent_gaps_us

    def switch(t: float, cpu: int, prev: int, nxt: int) -> str:
        return (f"          python-{prev}     [{cpu:03d}] d..2.  {t:.6f}: sched_switch: prev_comm=python prev_pid={prev} "
                f"prev_prio=49 prev_state=S ==> next_comm=python next_pid={nxt} next_prio=49")

    def softirq(t: float, cpu: int, pid: int) -> str:
        return f"          python-{pid}     [{cpu:03d}] ..s1.  {t:.6f}: softirq_entry: vec=1 [action=TIMER]"

    lines = [switch(10.0000, 1, 0, 846), softirq(10.0030, 1, 846),  # 3 ms running, no event: a gap
             switch(10.0032, 1, 846, 0), switch(10.0200, 1, 0, 846),  # 16.8 ms idle: none
             softirq(10.0205, 0, 7), softirq(10.0212, 1, 846),  # 1.2 ms: CPU 0's event does not break it
             switch(10.0213, 1, 846, 0), "# a comment line", switch(10.5, 1, 0, 846), softirq(10.6, 1, 846)]
    assert [round(g) for g in silent_gaps_us(lines, 1, 9.0, 10.1)] == [3000, 1200]
    assert [round(g) for g in silent_gaps_us(lines, 1, 10.001, 10.1)] == [1200]  # starts before the window
    assert [round(g) for g in silent_gaps_us(lines, 1, 9.0, 11.0)] == [100_000, 3000, 1200]
    assert silent_gaps_us(lines, 1, 9.0, 10.1, over_us=5000) == [] and silent_gaps_us(lines, 0, 9.0, 11.0) == []


@pytest.mark.timeout(600)
@pytest.mark.skipif(HAS_CROCODDYL, reason="crocoddyl is installed")
def test_crocoddyl_benchmark_without_crocoddyl_says_how_to_install_it(tmp_path):
    out = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "bench_crocoddyl.py"), *TINY["bench_crocoddyl.py"]],
                         cwd=ROOT, env=env(), capture_output=True, text=True, timeout=120)
    assert out.returncode == 2 and "pip install crocoddyl" in out.stderr and out.stderr.count("\n") == 1


@pytest.mark.skipif(not HAS_CROCODDYL, reason="crocoddyl is not installed (optional)")
@pytest.mark.timeout(600)
@pytest.mark.parametrize("form", ["affine", "homogeneous"])
def test_crocoddyl_benchmark_solves_tlocs_problem_and_writes_ratios(tmp_path, form):
    path = tmp_path / "out.json"
    out = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "bench_crocoddyl.py"), *TINY["bench_crocoddyl.py"],
                          "--form", form, "--json", str(path)],
                         cwd=ROOT, env=env(), capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stdout + out.stderr
    data = json.loads(path.read_text())
    assert data["form"] == form and "machine" in data
    assert data["gain_mismatch"]["20"] < 1e-6  # Crocoddyl's DDP step and tloc's DP give the same gains
    assert data["crocoddyl_cpu_per_wall"]["20"] < 1.5  # one thread
    for name in ("crocoddyl_iteration", "crocoddyl_backward", "tloc_iteration", "tloc_dp"):
        assert 0 < data[f"{name}_ms"]["20"]["fastest"] <= data[f"{name}_ms"]["20"]["median"]
    fastest = {name: data[f"{name}_ms"]["20"]["fastest"] for name in ("crocoddyl_iteration", "tloc_iteration")}
    assert data["ratio_iteration"]["20"]["fastest"] == pytest.approx(fastest["tloc_iteration"] / fastest["crocoddyl_iteration"])


@pytest.mark.timeout(600)
def test_alternating_comparison_against_a_checkout(tmp_path):
    path = tmp_path / "out.json"
    out = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "bench_optimiser.py"), "--against", str(ROOT),
                          "--sizes", "20", "--rounds", "2", "--json", str(path)],
                         cwd=ROOT, env=env(), capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stdout + out.stderr
    r = json.loads(path.read_text())["alternating_ms"]["20"]
    assert 0 < r["this_min"] <= r["this_median"] and 0 < r["other_min"] <= r["other_median"]
    assert r["ratio_min"] == pytest.approx(r["this_min"] / r["other_min"])


def test_against_a_directory_without_tloc_core_is_a_usage_error(tmp_path):
    out = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "bench_optimiser.py"), "--against", str(tmp_path)],
                         cwd=ROOT, env=env(), capture_output=True, text=True, timeout=60)
    assert out.returncode == 2 and "--against: expected a checkout" in out.stderr

