"""nodes.logs.recording and nodes.report on MCAP files of a real in-process run, written by the real recorder
(the run and its writer are in tests/recordings.py, shared with tests/test_viewer.py)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from matplotlib import image as mpimg
from mcap.writer import Writer

from nodes.logs.recording import RecordingError, goal_outcomes, load
from nodes.run.catch import TOPICS as CATCH_TOPICS
from nodes.run.catch import CatchLog, throw_results
from nodes.run.scenarios import catch_scenario, scenario
from protocol import messages as msg
from tloc_core.ball import default_ball_world

from acceptance import experiment_bounds
from recordings import (
    CATCH,
    ROBOT,
    catch_metadata,
    decoded,
    recorder_metadata,
    run_catch,
    run_scenario,
    write_foreign_mcap,
    write_recording,
)
from stack import ROOT


@pytest.fixture(scope="module")
def mcap_file(tmp_path_factory) -> Path:
    return write_recording(tmp_path_factory.mktemp("rec") / "run.mcap")


def run_cli(*args: str, timeout: float = 60) -> subprocess.CompletedProcess:
    """python -m nodes.report ..., from the project root, killed after ``timeout`` seconds."""
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    return subprocess.run([sys.executable, "-m", "nodes.report", *args], cwd=ROOT, env=env, capture_output=True,
                          text=True, timeout=timeout)


# ----------------------------------------------------------------- recording


def test_load_gives_every_state_command_and_schedule(mcap_file):
    rec = load(mcap_file)
    states, commands = decoded("state"), decoded("command")
    assert rec.tick.tolist() == [s.tick for s in states] == list(range(301))
    np.testing.assert_array_equal(rec.x, [s.x for s in states])
    np.testing.assert_array_equal(rec.sim_time_ns, [s.sim_time_ns for s in states])
    np.testing.assert_array_equal(rec.bat_position_m, [s.bat_position for s in states])
    np.testing.assert_array_equal(rec.u, [c.torque for c in commands])
    assert rec.update_ticks.tolist() == [0, 50, 100, 150, 200, 250]  # policies; the ack at T = 300 is no update
    assert [f.shape for f in rec.forecasts] == [(301 - k, 12) for k in rec.update_ticks]
    assert rec.run == recorder_metadata() and not rec.truncated and not rec.warnings
    # The robot is parsed from the parameter TOML in the metadata.
    np.testing.assert_array_equal(rec.robot.bat_offset_m, scenario("c").params.robot.bat_offset_m)
    [disturbance] = rec.disturbances
    assert disturbance.start_ns == 54_000_000
    assert rec.disturbance_at(np.array([53_000_000, 54_000_000])).tolist() == [[0, 0, 0], [10, 0, 2]]
    expected = {r.key for r in run_scenario()}
    assert set(rec.counts) == expected
    assert sum(c.messages for c in rec.counts.values()) == len(run_scenario())


def test_goal_outcome_is_the_state_at_T(mcap_file):
    [outcome] = goal_outcomes(load(mcap_file))
    [state] = [s for s in decoded("state") if s.sim_time_ns == 300_000_000]
    assert outcome.tick == 300
    np.testing.assert_array_equal(outcome.reached_position_m, state.bat_position)
    assert outcome.position_error_m == pytest.approx(np.linalg.norm(state.bat_position - [0.0, 0.0, 1.9]))
    p_bound, v_bound, _ = experiment_bounds("c")  # the run is experiment c: 3x its measured errors
    assert outcome.position_error_m < p_bound and outcome.velocity_error_mps < v_bound


def test_rejected_channels_are_counted_not_decoded(tmp_path):
    rec = load(write_recording(tmp_path / "garbage.mcap", garbage=3))
    rejected = rec.counts[f"tloc/{ROBOT}/state/rejected"]
    assert rejected.rejected_channel and rejected.messages == 3 and rejected.invalid == 0
    assert rec.tick.size == 301 and not rec.warnings


def test_undecodable_payload_on_a_channel_is_counted_and_dropped(tmp_path):
    """A file written by something other than our recorder may hold bad payloads on an ordinary channel."""
    good = [r for r in run_scenario() if r.key.endswith("/command")][:2]
    path = tmp_path / "bad.mcap"
    with path.open("wb") as stream:
        writer = Writer(stream)
        writer.start()
        schema = writer.register_schema(msg.Command.protobuf_type(), msg.SCHEMA_ENCODING,
                                        msg.Command.file_descriptor_set())
        channel = writer.register_channel(good[0].key, msg.MESSAGE_ENCODING, schema)
        for i, payload in enumerate((good[0].payload, b"\x0a\x03abc", good[1].payload)):
            writer.add_message(channel, log_time=i, data=payload, publish_time=i)
        writer.finish()
    with pytest.warns(UserWarning, match="1 message.* failed to decode"):
        rec = load(path)
    assert rec.counts[good[0].key].messages == 3 and rec.counts[good[0].key].invalid == 1
    assert rec.command_tick.tolist() == [0, 1]


def test_truncated_file_loads_what_is_there(tmp_path):
    whole = write_recording(tmp_path / "whole.mcap", chunk_bytes=4096).read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(whole[: len(whole) * 2 // 3])
    with pytest.warns(UserWarning, match="cut short"):
        rec = load(cut)
    assert rec.truncated
    assert 0 < rec.tick.size < 301
    assert rec.tick.tolist() == list(range(rec.tick.size))  # a prefix of the run, in order


def test_not_mcap_and_missing_files_are_clear_errors(tmp_path):
    text = tmp_path / "notes.mcap"
    text.write_text("hello, not an MCAP file\n")
    with pytest.raises(RecordingError, match="not an MCAP file"):
        load(text)
    with pytest.raises(RecordingError, match="no such file"):
        load(tmp_path / "absent.mcap")
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    with pytest.raises(RecordingError, match="expected an MCAP file"):
        load(empty)


# -------------------------------------------------------------------- report


def _row(markdown: str, first_cell: str) -> str:
    """The table row of ``markdown`` whose first cell is ``first_cell``."""
    [row] = [line for line in markdown.splitlines() if line.startswith(f"| {first_cell} |")]
    return row


def test_report_cli_help():
    result = run_cli("--help")
    assert result.returncode == 0 and "--out" in result.stdout


def test_report_figures_and_summary(mcap_file, tmp_path):
    out = tmp_path / "report"
    result = run_cli(str(mcap_file), "--out", str(out))
    assert result.returncode == 0, result.stderr
    for name in ("states_and_torque.png", "joints_and_torque.png"):
        image = mpimg.imread(out / name)
        assert image.shape[0] > 400 and image.shape[1] > 600
        colours = np.unique((image[..., :3] * 255).astype(np.uint8).reshape(-1, 3), axis=0)
        assert len(colours) > 50  # lines in three colours, antialiased: not a blank canvas
    summary = (out / "summary.md").read_text(encoding="utf-8")
    assert "scenario: c" in summary and "[robot]" not in summary  # the metadata, but not its parameter TOML

    # Expected numbers computed here from the decoded messages, not from nodes.logs.recording.
    [state_T] = [s for s in decoded("state") if s.sim_time_ns == 300_000_000]
    dp_mm = np.linalg.norm(state_T.bat_position - [0.0, 0.0, 1.9]) * 1e3
    dv = np.linalg.norm(state_T.bat_velocity - [5.0, 0.0, 0.0])
    goal_row = _row(summary, "1")
    assert f"| {dp_mm:.3f} |" in goal_row and f"| {dv:.5f} |" in goal_row
    assert "(" + ", ".join(f"{p * 1e3:.2f}" for p in state_T.bat_position) + ")" in goal_row

    peak = np.max(np.abs([c.torque for c in decoded("command")]), axis=0)
    assert "| " + " | ".join(f"{p:.2f}" for p in peak) + " |" in summary

    timing = np.array([[s.timing.total_ms, s.timing.dp_ms] for s in decoded("gains") if s.horizon > 0])
    assert _row(summary, "total") == f"| total | {np.median(timing[:, 0]):.3f} | {timing[:, 0].max():.3f} |"
    assert _row(summary, "dp") == f"| dp | {np.median(timing[:, 1]):.3f} | {timing[:, 1].max():.3f} |"
    assert "6 updates with a policy" in summary

    optimiser_status = [s for s in decoded("status") if s.node == "optimiser"]
    assert f"optimiser {optimiser_status[-1].counters.get('overruns', 0)}" in summary

    for key in {r.key for r in run_scenario()}:
        n = sum(r.key == key for r in run_scenario())
        assert f"| `{key}` | {n} | 0 |" in summary


def test_report_figures_mark_updates_and_goal_times_and_show_errors_at_T(mcap_file):
    """Update times are short ticks at each panel's top (no fence of full-height lines), each goal's T a line
    through every panel, labelled; the errors at T, computed here from the State at T, in a table below."""
    import matplotlib.pyplot as plt
    from matplotlib.collections import LineCollection

    from nodes.report import UPDATE_TICK, figure

    rec = load(mcap_file)
    fig = figure(rec, ("q", "qd", "u"))
    updates_s = [g.first_tick * 1e-3 for g in decoded("gains") if g.horizon > 0]
    [goal] = {g.id: g for g in decoded("goal")}.values()
    for ax in fig.axes[:3]:
        [ticks] = [c for c in ax.collections if isinstance(c, LineCollection)]
        segments = ticks.get_segments()
        assert [s[0, 0] for s in segments] == pytest.approx(updates_s)
        assert all(s[1, 1] - s[0, 1] == pytest.approx(UPDATE_TICK) for s in segments)  # axes fractions: short
        verticals = [line for line in ax.lines if len(set(line.get_xdata())) == 1]
        assert [line.get_xdata()[0] for line in verticals] == [pytest.approx(goal.hit_time_ns * 1e-9)]
    assert [t.get_text() for t in fig.axes[0].texts] == ["1"]
    [state_T] = [s for s in decoded("state") if s.sim_time_ns == goal.hit_time_ns]
    dp_mm = np.linalg.norm(state_T.bat_position - goal.position) * 1e3
    dv_mm_s = np.linalg.norm(state_T.bat_velocity - goal.velocity) * 1e3
    [table] = fig.axes[-1].tables
    column = {row: cell.get_text().get_text() for (row, col), cell in table.get_celld().items() if col == 0}
    assert column == {0: "goal 1", 1: "0.300", 2: f"{dp_mm:.2f}", 3: f"{dv_mm_s:.2f}"}
    plt.close(fig)


def test_report_cli_bad_input_exits_2(tmp_path):
    text = tmp_path / "notes.txt"
    text.write_text("not a recording")
    result = run_cli(str(text), "--out", str(tmp_path / "out"))
    assert result.returncode == 2 and "not an MCAP file" in result.stderr
    result = run_cli(str(tmp_path / "absent.mcap"))
    assert result.returncode == 2 and "no such file" in result.stderr
    result = run_cli(str(tmp_path))
    assert result.returncode == 2 and result.stderr == f"error: {tmp_path}: a directory; expected an MCAP file " \
        "(recordings/<UTC time>-<scenario>.mcap)\n"
    foreign = write_foreign_mcap(tmp_path / "camera.mcap")  # used to give an empty report and exit 0
    result = run_cli(str(foreign), "--out", str(tmp_path / "out"))
    assert result.returncode == 2 and result.stderr.count("\n") == 1, result.stderr
    assert "expected a tloc recording (channels tloc/<robot>/...), got an MCAP file without a tloc message " \
           "(its channels: /camera/pose)" in result.stderr
    assert not (tmp_path / "out").exists()


# ----------------------------------------------------------------- ball game


@pytest.fixture(scope="module")
def catch_file(tmp_path_factory) -> Path:
    return write_recording(tmp_path_factory.mktemp("catch") / "catch.mcap", run_catch(), metadata=catch_metadata())


def _launch_results():
    """Launch's per-throw results (nodes.run.catch, tested equal to the in-process game) from the decoded run."""
    log = CatchLog(dt_ns=1_000_000)
    for topic in ("state", "command", *CATCH_TOPICS):
        for m in decoded(topic, run_catch()):
            log.take(topic, m)
    return throw_results(catch_scenario(*CATCH), log)


def test_rest_error_of_a_run_that_did_not_hear_the_rest_ticks_state_is_the_nearest_states():
    """A realtime run read live may miss the State of the rest goal's very tick (dropped on a congested link):
    the nearest heard within REST_SLACK_TICKS stands in (the bat is at rest there), beyond that NaN."""
    from nodes.run.catch import REST_SLACK_TICKS

    log = CatchLog(dt_ns=1_000_000)
    for topic in ("state", "command", *CATCH_TOPICS):
        for m in decoded(topic, run_catch()):
            log.take(topic, m)
    heard = throw_results(catch_scenario(*CATCH), log)
    for r in heard:
        for k in range(r.end_tick - REST_SLACK_TICKS + 1, r.end_tick + 1):
            del log.bat_positions[k]
    nearest = throw_results(catch_scenario(*CATCH), log)
    for a, b in zip(heard, nearest, strict=True):
        assert b.rest_error_m == pytest.approx(a.rest_error_m, rel=0, abs=1e-4)  # measured ≲ 1 µm apart
        assert b.rest_error_m != a.rest_error_m  # another State's
    for r in heard:
        del log.bat_positions[r.end_tick - REST_SLACK_TICKS]
        for k in range(r.end_tick + 1, r.end_tick + REST_SLACK_TICKS + 1):
            log.bat_positions.pop(k, None)
    assert all(np.isnan(r.rest_error_m) for r in throw_results(catch_scenario(*CATCH), log))


def test_report_catch_table_is_launchs_result_per_throw(catch_file, tmp_path):
    out = tmp_path / "report"
    result = run_cli(str(catch_file), "--out", str(out))
    assert result.returncode == 0, result.stderr
    for name in ("goal_refinements.png", "ball_path.png"):
        assert mpimg.imread(out / name).shape[0] > 400, name
    summary = (out / "summary.md").read_text(encoding="utf-8")
    catch = summary.split("## Catch: per throw")[1].split("\n## ")[0]  # the goals table has rows "| 1 |" too
    results = _launch_results()
    assert len(results) == 2 and all(r.hit for r in results)
    for r in results:
        d = r.as_dict()
        row = _row(catch, str(r.throw.ball_id))
        cells = [c.strip() for c in row.strip("|").split("|")]
        assert cells[1:6] == ["yes", f"{d['contact_time_s']:.4f}", f"{d['planned_T_s']:.4f}", str(d["goal_revisions"]),
                              f"{d['landing_error_m'] * 1e3:.1f}"], row
        assert cells[7] == "(" + ", ".join(f"{v:.2f}" for v in d["peak_torque_nm"]) + ")", row


def test_report_ball_figures_show_the_revisions_and_the_landing_point(catch_file):
    """The refinements figure has one point per revision sent, at the frame's time, with the goal's p, v and
    T (against the last T); the ball figure's landing crosses lie on the ground, at the end of the flight after
    the hit whose closest approach to the target is launch's landing error."""
    import matplotlib.pyplot as plt

    from nodes.logs.recording import catch_rows
    from nodes.report import ball_path_figure, refinements_figure

    rec = load(catch_file)
    rows = catch_rows(rec)
    fig = refinements_figure(rows)
    estimates = [e for e in decoded("ball", run_catch()) if e.goal_id]
    for ball_id, (p_line, v_line, T_line) in zip((1, 2), zip(fig.axes[0].lines[0::3], fig.axes[1].lines[0::3],
                                                             fig.axes[2].lines, strict=True), strict=True):
        mine = [e for e in estimates if e.ball_id == ball_id]
        np.testing.assert_allclose(p_line.get_xdata(), [e.tick * 1e-3 for e in mine])
        np.testing.assert_allclose(p_line.get_ydata(), [e.hit_position[0] for e in mine])
        np.testing.assert_allclose(v_line.get_ydata(), [e.hit_velocity[0] for e in mine])
        np.testing.assert_allclose(T_line.get_ydata(), [(e.hit_time_ns - mine[-1].hit_time_ns) * 1e-6 for e in mine])
    plt.close(fig)
    fig = ball_path_figure(rec, rows)
    side = fig.axes[0]
    crosses = [line for line in side.lines if line.get_marker() == "x"]
    ground = default_ball_world().ball.landing_height_m
    assert [line.get_ydata()[0] for line in crosses] == [pytest.approx(ground, abs=1e-12)] * 2
    for line, row, launched_result in zip(crosses, rows, _launch_results(), strict=True):
        assert (line.get_xdata()[0], line.get_ydata()[0]) == (row.landing_point_m[0], row.landing_point_m[2])
        # The flight ending there comes as close to the target as launch's (the game's) landing error says.
        assert row.landing_error_m == pytest.approx(launched_result.landing_error_m, rel=0, abs=1e-9)
    plt.close(fig)


def test_catch_table_of_a_missed_ball_has_no_contact_and_no_landing(catch_file):
    import dataclasses

    from nodes.logs.recording import catch_rows
    from nodes.report import catch_table

    row = catch_rows(load(catch_file))[0]
    missed = dataclasses.replace(row, impact=None, path_after_m=np.zeros((0, 3)))
    assert missed.landing_error_m is None and missed.landing_point_m is None and missed.contact_time_s is None
    [line] = catch_table([missed])[2:]
    cells = [c.strip() for c in line.strip("|").split("|")]
    assert cells[:7] == ["1", "no", "–", f"{row.planned_T_s:.4f}", str(len(row.revisions)), "–", "–"], line
