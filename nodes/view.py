"""Show a tloc MCAP recording in Rerun: the robot in 3D and the paper's time series.

    python -m nodes.view recordings/run.mcap                 # no display: writes recordings/run.rrd
    python -m nodes.view run.mcap --save /tmp/run.rrd
    python -m nodes.view run.mcap --spawn                     # a native viewer (needs a display)
    python -m nodes.view run.mcap --serve                     # gRPC + web viewer; Ctrl-C ends

Everything is sent as columns, one send per entity. Exit codes: 0 done;
2 bad command line, missing file or not an MCAP recording.
"""

from __future__ import annotations

import argparse
import signal
import sys
from pathlib import Path

import rerun as rr

import nodes.views.rerun_log as rl
from nodes.logs.recording import Recording, RecordingError, goal_outcomes, load_printing_warnings
from tloc_core.ball import default_ball_world

EXIT_OK, EXIT_USAGE = 0, 2


def log_recording(rec: rr.RecordingStream, recording: Recording) -> None:
    """Log every entity of :mod:`nodes.views.rerun_log` from a loaded recording."""
    robot = recording.robot
    rl.log_static_scene(rec, robot)
    rl.log_states(rec, robot, recording.tick, recording.sim_time_ns, recording.x)
    rl.log_bat_speed(rec, recording.tick, recording.sim_time_ns, recording.bat_velocity_mps)
    rl.log_bat_path(rec, *rl.path_segments(recording.tick, recording.sim_time_ns, recording.bat_position_m))
    rl.log_commands(rec, recording.command_tick, recording.u)
    if recording.disturbances:
        rl.log_disturbance(rec, recording.command_tick, recording.disturbance_at(recording.command_sim_time_ns))
    rl.log_policies(rec, robot, recording.schedules)
    rl.log_goals(rec, recording.goals)
    rl.log_outcomes(rec, goal_outcomes(recording))
    rl.log_statuses(rec, [s for statuses in recording.statuses.values() for s in statuses], latest={})
    log_ball_game(rec, recording)


def log_ball_game(rec: rr.RecordingStream, recording: Recording) -> None:
    """The ball game's entities: targets, camera frames, the tracker's answers and goal revisions, the hits."""
    ball = default_ball_world().ball
    rl.log_throws(rec, recording.throws)
    rl.log_observations(rec, ball, recording.observations)
    rl.log_estimates(rec, ball, recording.estimates)
    revisions = {(g.id, g.revision): g for g in recording.goal_revisions}
    rl.log_goal_revisions(rec, [(e.tick, revisions[(e.goal_id, e.revision)]) for e in recording.estimates
                                if (e.goal_id, e.revision) in revisions])
    rl.log_impacts(rec, ball, recording.impacts, {t.ball_id: t.target for t in recording.throws})


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="python -m nodes.view", description=__doc__.split("\n\n")[0],
                                     epilog="Without --save/--spawn/--serve: --spawn where a display exists, "
                                            "else --save FILE.rrd next to the recording.")
    parser.add_argument("recording", type=Path, metavar="FILE.mcap", help="a tloc MCAP recording")
    rl.add_sink_arguments(parser)
    args = parser.parse_args(argv)
    rl.check_sink_arguments(parser, args)
    return args


def _wait_for_interrupt() -> None:
    """Keep the process (and so the gRPC and web servers) alive until Ctrl-C or SIGTERM."""
    signal.signal(signal.SIGTERM, signal.default_int_handler)
    try:
        while True:
            signal.pause()
    except KeyboardInterrupt:
        pass


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    try:
        recording = load_printing_warnings(args.recording)
    except RecordingError as error:
        print(f"error: {error}", file=sys.stderr)
        return EXIT_USAGE
    rec = rr.RecordingStream(rl.APPLICATION_ID, recording_id=args.recording.stem)
    for note in rl.open_sinks(rec, args, args.recording.with_suffix(".rrd"), ball_game=bool(recording.throws)):
        print(note)
    log_recording(rec, recording)
    rec.flush()
    print(f"logged {recording.tick.size} states, {recording.command_tick.size} commands, "
          f"{len(recording.policies)} policies, {len(recording.goals)} goals")
    if args.serve:
        print("serving until Ctrl-C")
        _wait_for_interrupt()
    rec.disconnect()
    return EXIT_OK


if __name__ == "__main__":
    raise SystemExit(main())
