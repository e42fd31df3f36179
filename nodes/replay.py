"""Replay a recording on the bus, or check a live firmware against it.

    python -m nodes.replay FILE [--rate X | --fast] [--topics state,gains,...] [--start S] [--end S] [--loop]
    python -m nodes.replay FILE --verify --run-id ID --connect tcp/127.0.0.1:<firmware's port>

Replay publishes the recorded messages under its own identity: on the
recorded keys (re-rooted to --robot if given), each header re-stamped with
that robot, publisher "replay", its own sequence per key and its own run id
(--run-id, else drawn at random and logged), the rest of every payload
unchanged. So it drives only what was started to follow it (with that
--run-id): a stack of another run drops every replayed message, as it drops
any other run's. It publishes in the recorded timing: log-time differences divided by --rate, or
as fast as possible with --fast. --topics keeps the keys whose part after
the robot is one of the names or starts with one and "/" ("status" keeps
every status/<node>); --start/--end keep the sim time window [S, E) in
seconds (messages without a sim time of their own take the latest one
before them). Replay is the clock: it publishes Clock(tick, sim_time_ns) on
tloc/<robot>/clock whenever the recording reaches a new tick, instead of the
recorded clock messages. Rejected payloads ("<key>/rejected") are not
replayed. A file cut short (recorder killed) replays up to where it ends,
with a warning.

--verify stands in for plant and optimiser against a live firmware
(python -m nodes.firmware --config <the recorded run's run-config.json>, which
launch wrote into the run's log folder; give the replay that file's run id
with --run-id): for each recorded tick k it publishes the GainSchedules the
recorded firmware had by then, then State(k), waits for the live
Command(k) and compares it with the recorded one: torque exactly
(float64) and gain_schedule_id. It declares the optimiser's liveliness
token, so a lockstep firmware (the default) waits for each update's
schedule as it did when recorded; a realtime firmware does not wait,
and as its subscribers run on separate Zenoh threads it may take State(k)
before a schedule published just before it (then verify reports a
mismatch that is a race, not a bug).

Exit codes: 0 done (--verify: every tick equal); 1 --verify found a
difference or the firmware did not answer; 2 bad command line, or FILE is
not a readable MCAP file.
"""

from __future__ import annotations

import argparse
import logging
import secrets
import sys
import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from typing import Final

import numpy as np
import zenoh

from nodes.bus import stop
from nodes.bus.node import POSITIVE, StopRequested, install_stop_handler, node_parser, setup_logging
from nodes.bus.transport import PeerLost, Received, Transport, alive_key, instance_name
from nodes.logs.mcap_file import RUN_METADATA, NotMcapError, RecordedMessage, RecordingFile, reroot, sim_time_ns, topic_suffix
from protocol import keys
from protocol.messages import Clock, Command, GainSchedule, Message, ProtocolError, State

log = logging.getLogger("tloc.replay")

NODE: Final = "replay"
EXIT_OK, EXIT_MISMATCH, EXIT_USAGE = 0, 1, 2


# ------------------------------------------------------------------ selection

@dataclass(frozen=True)
class Selection:
    """Which recorded messages to replay.

    Attributes:
        topics: key suffixes to keep ("state", "status", "status/plant"); empty = all.
        start_ns: first sim time kept [ns].
        end_ns: sim time from which nothing is kept [ns]; None = to the end.
    """

    topics: tuple[str, ...] = ()
    start_ns: int = 0
    end_ns: int | None = None

    def wants(self, suffix: str) -> bool:
        return not self.topics or any(suffix == t or suffix.startswith(t + "/") for t in self.topics)

    def covers(self, t_ns: int) -> bool:
        return self.start_ns <= t_ns and (self.end_ns is None or t_ns < self.end_ns)


@dataclass(frozen=True)
class Payload:
    """Recorded bytes to publish on ``key``."""

    key: str
    data: bytes


@dataclass(frozen=True)
class ClockTick:
    """A Clock to publish: the recording reached ``tick`` at ``sim_time_ns`` [ns]."""

    tick: int
    sim_time_ns: int


Item = Payload | ClockTick


def decode(recorded: RecordedMessage) -> Message | None:
    """The recorded payload as a message, or None if its key or bytes are not one of ours."""
    try:
        return keys.parse_key(recorded.key).message_class.decode(recorded.data)
    except ProtocolError:
        return None


def replay_items(messages: Iterable[RecordedMessage], selection: Selection, robot: str) -> Iterator[tuple[int, Item]]:
    """(log time [ns], item) to publish, in file order: the selected payloads re-rooted to ``robot``, and clock ticks."""
    latest_ns, last_tick = 0, -1
    for recorded in messages:
        message = None if recorded.rejected else decode(recorded)
        if message is None:
            continue  # rejected on recording (or not ours): replaying it would only make every node count a rejection
        own_ns = sim_time_ns(message)
        if own_ns is not None:
            latest_ns = max(latest_ns, own_ns)
        if not selection.covers(latest_ns if own_ns is None else own_ns):
            continue
        tick = message.tick if isinstance(message, (State, Command, Clock)) else None
        if tick is not None and tick > last_tick:
            last_tick = tick
            yield recorded.log_time, ClockTick(tick, own_ns if own_ns is not None else latest_ns)
        suffix = topic_suffix(recorded.key)
        if suffix != "clock" and selection.wants(suffix):  # replay is the clock, so recorded clocks are not replayed
            yield recorded.log_time, Payload(reroot(recorded.key, robot), recorded.data)


def paced(items: Iterable[tuple[int, Item]], rate: float | None, *, clock: Callable[[], float] = time.monotonic,
          sleep: Callable[[float], None] = time.sleep) -> Iterator[Item]:
    """The items, each released when its log time [ns] is due: log-time differences / ``rate``; None: at once."""
    start: tuple[float, int] | None = None  # (clock(), log time) of the first item
    for log_time, item in items:
        if rate is not None:
            if start is None:
                start = (clock(), log_time)
            delay = start[0] + (log_time - start[1]) * 1e-9 / rate - clock()
            if delay > 0:
                sleep(delay)  # against the first item's time, so that sleep overshoots do not add up
        yield item


# ------------------------------------------------------------------ publishing

class Publishers:
    """Publishers per key (QoS of the key's topic) of recorded payloads re-stamped as replay's, and the Clock."""

    def __init__(self, session: zenoh.Session, transport: Transport) -> None:
        self._session = session
        self._transport = transport
        self._publishers: dict[str, zenoh.Publisher] = {}
        self._sequence: dict[str, int] = {}

    def restamped(self, key: str, data: bytes) -> bytes:
        """A recorded payload with replay's header: the key's robot, publisher "replay", replay's run id, and
        the next sequence number of the key; every other field as recorded (protobuf's canonical bytes)."""
        topic = keys.parse_key(key)
        message = topic.message_class._PB.FromString(data)
        n = self._sequence.get(key, 0)
        self._sequence[key] = n + 1
        header = message.header
        header.robot, header.publisher, header.sequence, header.run_id = topic.robot, self._transport.node, n, self._transport.run_id
        return message.SerializeToString(deterministic=True)

    def publish(self, item: Item) -> None:
        if isinstance(item, ClockTick):
            self._transport.publish("clock", Clock(header=self._transport.header("clock"), tick=item.tick,
                                                   sim_time_ns=item.sim_time_ns))
            return
        publisher = self._publishers.get(item.key)
        if publisher is None:
            options = keys.publisher_options(keys.parse_key(item.key).topic)
            publisher = self._publishers[item.key] = self._session.declare_publisher(item.key, **options)
        publisher.put(self.restamped(item.key, item.data))

    def close(self) -> None:
        for publisher in self._publishers.values():
            publisher.undeclare()


def replay(recording: RecordingFile, selection: Selection, robot: str, rate: float | None, loop: bool,
           publishers: Publishers) -> int:
    """Publish the selection (again and again with ``loop``); the number of payloads published."""
    total = 0
    while True:
        published = 0
        for item in paced(replay_items(recording.messages(), selection, robot), rate, sleep=stop.sleep):
            stop.check()  # replay waits nowhere else: a stop point per item, also at --fast
            publishers.publish(item)
            published += isinstance(item, Payload)
        if recording.problem and total == 0:
            log.warning("%s: %s", recording.path, recording.problem)
        total += published
        if not loop or published == 0:
            if published == 0:
                log.warning("nothing to replay: no recorded message matches the selection %s", selection)
            return total


# ------------------------------------------------------------------ --verify

@dataclass
class TickPlan:
    """What to publish for one tick and what the firmware answered in the recording."""

    tick: int
    gains: list[bytes]  # recorded GainSchedules to publish first, in recorded order
    state: bytes  # recorded State(tick)
    command: Command  # recorded Command(tick)


def verify_plan(messages: Iterable[RecordedMessage]) -> list[TickPlan]:
    """Every tick with a recorded State and Command, each with the GainSchedules due before it.

    A schedule is due before the tick of the first Command recorded after it
    (the firmware had it by then), or before the first tick whose recorded
    Command used it if that is earlier: the recorder receives the optimiser's
    and the firmware's messages on different connections, so a schedule can
    be logged just after the command it produced.
    """
    states: dict[int, bytes] = {}
    commands: dict[int, Command] = {}
    first_use: dict[int, int] = {}  # schedule id -> first tick a recorded command used it
    pending: list[tuple[GainSchedule, bytes]] = []  # schedules not yet followed by a command
    logged: list[tuple[int, GainSchedule, bytes]] = []  # (tick of the next command logged, schedule, bytes)
    for recorded in messages:
        if recorded.rejected or topic_suffix(recorded.key) not in ("state", "command", "gains"):
            continue
        message = decode(recorded)
        if isinstance(message, State):
            states.setdefault(message.tick, recorded.data)
        elif isinstance(message, GainSchedule):
            pending.append((message, recorded.data))
        elif isinstance(message, Command):
            commands.setdefault(message.tick, message)
            if message.gain_schedule_id:
                first_use.setdefault(message.gain_schedule_id, message.tick)
            logged += [(message.tick, schedule, data) for schedule, data in pending]
            pending.clear()
    ticks = sorted(states.keys() & commands.keys())
    # sorted() is stable: schedules due at the same tick keep their recorded order
    due = sorted(((min(tick, first_use.get(schedule.id, tick)), data) for tick, schedule, data in logged),
                 key=lambda d: d[0])
    plans, i = [], 0
    for tick in ticks:
        gains = []
        while i < len(due) and due[i][0] <= tick:
            gains.append(due[i][1])
            i += 1
        plans.append(TickPlan(tick, gains, states[tick], commands[tick]))
    return plans


def same_command(recorded: Command, live: Command) -> bool:
    """Bit-for-bit equal torque (float64) and the same gain schedule id."""
    return np.array_equal(recorded.torque, live.torque) and recorded.gain_schedule_id == live.gain_schedule_id


def mismatch_text(recorded: Command, live: Command) -> str:
    return (f"tick {recorded.tick}: expected torque {recorded.torque.tolist()} N m from gain schedule "
            f"{recorded.gain_schedule_id} (recorded), got {live.torque.tolist()} N m from schedule "
            f"{live.gain_schedule_id} (live); difference {(live.torque - recorded.torque).tolist()}")


def wait_for_firmware(transport: Transport, timeout_s: float) -> bool:
    """Wait until the live firmware says on Status that it sees the stand-in optimiser (it then waits for its schedules)."""
    end = time.monotonic() + timeout_s
    while (remaining := end - time.monotonic()) > 0:
        event = transport.receive(min(remaining, 0.05))
        if (isinstance(event, Received) and event.topic == "status" and event.message.node == "firmware"
                and event.message.counters.get("optimiser_alive", 0)):
            return True
    return False


def live_command(transport: Transport, tick: int, timeout_s: float) -> Command | None:
    """The live firmware's Command(tick), or None if none came within ``timeout_s`` [s]."""
    end = time.monotonic() + timeout_s
    while (remaining := end - time.monotonic()) > 0:
        event = transport.receive(remaining)
        if isinstance(event, Received) and event.topic == "command" and event.message.tick == tick:
            return event.message
        if isinstance(event, PeerLost) and event.node == "firmware":
            return None
    return None


@dataclass
class Verdict:
    """Outcome of --verify: ticks compared, how many differed, the first difference, the tick left unanswered."""

    ticks: int = 0
    mismatches: int = 0
    first: str = ""
    missing_tick: int | None = None


def verify(plans: list[TickPlan], robot: str, transport: Transport, publishers: Publishers, timeout_s: float) -> Verdict:
    """Run the plan against the live firmware tick by tick, comparing every Command."""
    verdict = Verdict()
    for plan in plans:
        for data in plan.gains:
            publishers.publish(Payload(keys.gains(robot), data))
        publishers.publish(ClockTick(plan.tick, State.decode(plan.state).sim_time_ns))
        publishers.publish(Payload(keys.state(robot), plan.state))
        live = live_command(transport, plan.tick, timeout_s)
        if live is None:
            verdict.missing_tick = plan.tick
            return verdict
        verdict.ticks += 1
        if not same_command(plan.command, live):
            verdict.mismatches += 1
            verdict.first = verdict.first or mismatch_text(plan.command, live)
    return verdict


def report(verdict: Verdict, planned: int, timeout_s: float) -> int:
    if verdict.missing_tick is not None:
        print(f"verify: no Command({verdict.missing_tick}) from the live firmware within {timeout_s:.0f} s "
              f"({verdict.ticks} of {planned} ticks compared)", file=sys.stderr)
        return EXIT_MISMATCH
    if verdict.mismatches:
        print(f"verify: {verdict.mismatches} of {verdict.ticks} ticks differ; first: {verdict.first}")
        return EXIT_MISMATCH
    print(f"verify: all {verdict.ticks} ticks equal (torque bit for bit, gain_schedule_id)")
    return EXIT_OK


def run_verify(recording: RecordingFile, args: argparse.Namespace, transport: Transport, publishers: Publishers) -> int:
    plans = verify_plan(recording.messages())
    if recording.problem:
        log.warning("%s: %s", recording.path, recording.problem)
    if not plans:
        print(f"verify: {recording.path} has no tick with both a State and a Command", file=sys.stderr)
        return EXIT_MISMATCH
    # Zenoh hands each subscriber's samples to the firmware on its own thread, so a schedule published
    # before State(k) may still reach the firmware's inbox after it. A lockstep firmware that sees an
    # optimiser waits for the schedule of each update tick, whatever the order: so replay is that optimiser.
    token = transport.session.liveliness().declare_token(alive_key(args.robot, "optimiser", args.run_id, instance_name()))
    try:
        if not wait_for_firmware(transport, args.timeout_s):
            print(f"verify: no firmware of robot {args.robot!r} reported seeing the stand-in optimiser within "
                  f"{args.timeout_s:.0f} s (is it running, and is --connect right?)", file=sys.stderr)
            return EXIT_MISMATCH
        log.info("verifying %d ticks (%d to %d) against the live firmware", len(plans), plans[0].tick, plans[-1].tick)
        return report(verify(plans, args.robot, transport, publishers, args.timeout_s), len(plans), args.timeout_s)
    finally:
        token.undeclare()


# ------------------------------------------------------------------ command line

def parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = node_parser("python -m nodes.replay", __doc__.split("\n\n")[0])
    for action in parser._actions:  # the bus group's --robot: here it defaults to the recording's robot
        if action.dest == "robot":
            action.default = None
            action.help = "replay as this robot: keys become tloc/<robot>/... (default: the recording's robot)"
    parser.add_argument("file", metavar="FILE", help="an MCAP recording of nodes.recorder")
    pace = parser.add_mutually_exclusive_group()
    pace.add_argument("--rate", type=float, default=1.0, help="speed: 2 = twice as fast as recorded (default: 1)")
    pace.add_argument("--fast", action="store_true", help="as fast as possible")
    parser.add_argument("--topics", help="comma-separated key suffixes to replay, e.g. state,gains,status (default: all)")
    parser.add_argument("--start", type=float, default=0.0, metavar="S", help="first sim time replayed [s] (default: 0)")
    parser.add_argument("--end", type=float, metavar="S", help="sim time from which nothing is replayed [s] (default: the end)")
    parser.add_argument("--loop", action="store_true", help="start again at the end, until stopped")
    parser.add_argument("--verify", action="store_true",
                        help="stand in for plant and optimiser against a live firmware; compare its commands with the recorded ones")
    parser.add_argument("--timeout-s", type=POSITIVE, default=30.0,
                        help="--verify: longest wait for the firmware's liveliness and for each of its commands (default: %(default)s)")
    args = parser.parse_args(argv)
    args.topics = tuple(t for t in (args.topics or "").split(",") if t)
    unknown = [t for t in args.topics if t.split("/")[0] not in keys.TOPIC_MESSAGES]
    if unknown:
        parser.error(f"--topics: expected names from {sorted(keys.TOPIC_MESSAGES)} (or status/<node>), got {unknown}")
    if not args.rate > 0:
        parser.error(f"--rate: expected a speed > 0, got {args.rate}")
    if args.start < 0 or (args.end is not None and args.end <= args.start):
        parser.error(f"--start/--end: expected 0 <= start < end [s], got {args.start} and {args.end}")
    if args.verify and not args.run_id:
        parser.error("--verify: expected --run-id, the run id the live firmware was started with")
    if args.verify and (args.topics or args.loop or args.start or args.end is not None or args.fast or args.rate != 1.0):
        parser.error("--verify replays every tick as fast as the firmware answers: "
                     "it does not combine with --topics, --start, --end, --loop, --rate or --fast")
    return args


def recorded_robot(recording: RecordingFile) -> str:
    """The robot of the recording: its run metadata, else the first channel's key, else "doggy"."""
    messages = recording.messages()
    first = next(messages, None)
    messages.close()
    robot = recording.metadata.get(RUN_METADATA, {}).get("robot")
    return robot or (first.key.split("/")[1] if first else "doggy")


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    setup_logging(NODE, args.log_level)
    from nodes.bus.transport import ZenohTransport, bus_config_from_args

    try:
        recording = RecordingFile(args.file)
    except NotMcapError as error:
        print(f"replay: {error}", file=sys.stderr)
        return EXIT_USAGE
    args.robot = args.robot or recorded_robot(recording)
    args.run_id = args.run_id or secrets.randbits(64) or 1
    log.info("replaying as robot %r, run id %d", args.robot, args.run_id)
    install_stop_handler()
    transport = ZenohTransport(bus_config_from_args(args), NODE, subscribe=("command", "status") if args.verify else (),
                               watch=args.verify)
    publishers = Publishers(transport.session, transport)
    try:
        transport.announce()
        if args.verify:
            return run_verify(recording, args, transport, publishers)
        selection = Selection(args.topics, round(args.start * 1e9), None if args.end is None else round(args.end * 1e9))
        t0 = time.monotonic()
        count = replay(recording, selection, args.robot, None if args.fast else args.rate, args.loop, publishers)
        log.info("replayed %d messages of %s on tloc/%s/ in %.2f s", count, recording.path, args.robot, time.monotonic() - t0)
        time.sleep(0.2)  # let the last messages leave before the session closes
        return EXIT_OK
    except StopRequested as stop:
        log.info("stopped (%s)", stop)
        return EXIT_MISMATCH if args.verify else EXIT_OK
    finally:
        publishers.close()
        transport.close()


if __name__ == "__main__":
    raise SystemExit(main())
