"""Zenoh key expressions, per-topic message types and QoS of the tloc protocol.

Every key is namespaced by robot, ``tloc/<robot>/<topic>``, so several
robots can share one Zenoh network and ``all_topics(robot)`` selects exactly
one robot's traffic. Only strings and constants live here, no sessions.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from types import MappingProxyType
from typing import Any, Final, NamedTuple

import zenoh

from .messages import (
    BallEstimate,
    BallObservation,
    Clock,
    Command,
    Disturbance,
    GainSchedule,
    Goal,
    Impact,
    Message,
    ProtocolError,
    State,
    Status,
    Throw,
    validate_name,
)

PREFIX: Final = "tloc"

TOPIC_MESSAGES: Final[Mapping[str, type[Message]]] = MappingProxyType(
    {
        "state": State,
        "update_state": State,  # the State of every update tick again, for the optimiser
        "command": Command,
        "gains": GainSchedule,
        "goal": Goal,
        "disturbance": Disturbance,
        "clock": Clock,
        "status": Status,  # one key per node: tloc/<robot>/status/<node>
        "throw": Throw,
        "camera": BallObservation,
        "ball": BallEstimate,
        "impact": Impact,
    }
)
"""Topic suffix -> message class, so a recorder can decode any tloc key."""

PROTOBUF_TYPES: Final[Mapping[str, str]] = MappingProxyType(
    {topic: cls.protobuf_type() for topic, cls in TOPIC_MESSAGES.items()}
)
"""Topic suffix -> full protobuf type name (the MCAP schema name), e.g. "state" -> "tloc.v1.State"."""


def _key(robot: str, topic: str) -> str:
    return f"{PREFIX}/{validate_name(robot)}/{topic}"


def state(robot: str) -> str:
    """``tloc/<robot>/state``: :class:`State` from the plant, every tick."""
    return _key(robot, "state")


def update_state(robot: str) -> str:
    """``tloc/<robot>/update_state``: the plant's :class:`State` of each optimiser update tick
    (tick a multiple of 50), published right after it on ``state``.

    The optimiser plans from these states only. Subscribed to ``state`` it cost the plant one
    more loopback send per tick, 14 % of a lockstep tick here (benchmarks/bench_stack.py), for
    the 2 % of states it uses.
    """
    return _key(robot, "update_state")


def command(robot: str) -> str:
    """``tloc/<robot>/command``: :class:`Command` from the firmware, every tick."""
    return _key(robot, "command")


def gains(robot: str) -> str:
    """``tloc/<robot>/gains``: :class:`GainSchedule` from the optimiser, every 50 ms."""
    return _key(robot, "gains")


def goal(robot: str) -> str:
    """``tloc/<robot>/goal``: :class:`Goal` from the goal node, on change."""
    return _key(robot, "goal")


def disturbance(robot: str) -> str:
    """``tloc/<robot>/disturbance``: :class:`Disturbance`, on injection."""
    return _key(robot, "disturbance")


def clock(robot: str) -> str:
    """``tloc/<robot>/clock``: :class:`Clock`, every tick."""
    return _key(robot, "clock")


def status(robot: str, node: str) -> str:
    """``tloc/<robot>/status/<node>``: :class:`Status` of one node."""
    return _key(robot, f"status/{validate_name(node, 'node name')}")


def throw(robot: str) -> str:
    """``tloc/<robot>/throw``: :class:`Throw` from the thrower (the goal node), per throw, before tick 0."""
    return _key(robot, "throw")


def camera(robot: str) -> str:
    """``tloc/<robot>/camera``: :class:`BallObservation` from the plant, at every update tick of a ball game."""
    return _key(robot, "camera")


def ball(robot: str) -> str:
    """``tloc/<robot>/ball``: :class:`BallEstimate` from the tracker, one per camera frame."""
    return _key(robot, "ball")


def impact(robot: str) -> str:
    """``tloc/<robot>/impact``: :class:`Impact` from the plant, per hit."""
    return _key(robot, "impact")


def all_topics(robot: str) -> str:
    """``tloc/<robot>/**``: every key of one robot (e.g. for the recorder)."""
    return _key(robot, "**")


class Topic(NamedTuple):
    """A parsed tloc key: robot, topic suffix and, for status keys, the node."""

    robot: str
    topic: str
    node: str | None = None

    @property
    def message_class(self) -> type[Message]:
        """The message class carried on this key."""
        return TOPIC_MESSAGES[self.topic]


def parse_key(key: str | zenoh.KeyExpr) -> Topic:
    """Split a concrete key such as ``tloc/doggy/status/plant``; raise ProtocolError if it is not a tloc key."""
    chunks = str(key).split("/")
    if len(chunks) < 3 or chunks[0] != PREFIX:
        raise ProtocolError(f"key {str(key)!r}: expected '{PREFIX}/<robot>/<topic>'")
    robot, topic, rest = chunks[1], chunks[2], chunks[3:]
    validate_name(robot)
    if topic not in TOPIC_MESSAGES:
        raise ProtocolError(f"key {str(key)!r}: expected a topic in {sorted(TOPIC_MESSAGES)}, got {topic!r}")
    if topic == "status":
        if len(rest) != 1:
            raise ProtocolError(f"key {str(key)!r}: expected '{PREFIX}/<robot>/status/<node>'")
        return Topic(robot, topic, validate_name(rest[0], "node name"))
    if rest:
        raise ProtocolError(f"key {str(key)!r}: expected nothing after '{topic}'")
    return Topic(robot, topic)


# ----------------------------------------------------------------------- QoS


@dataclass(frozen=True)
class QoS:
    """Zenoh publisher settings for one topic."""

    priority: zenoh.Priority
    congestion_control: zenoh.CongestionControl
    express: bool  # send at once instead of batching: lower latency, more packets


# Control topics (the 1 kHz loop, the gains it runs on, goals, disturbances)
# must never be held up behind other traffic, and a co-simulation must not
# silently lose a message: real-time priority, express (no batching delay)
# and BLOCK (back-pressure; Zenoh's default DROP loses messages under load).
_CONTROL = QoS(zenoh.Priority.REAL_TIME, zenoh.CongestionControl.BLOCK, express=True)
# Status is for people and the recorder: lower priority, batched, but still
# not dropped, so that a recording counts every message without gaps.
_HEALTH = QoS(zenoh.Priority.DATA_LOW, zenoh.CongestionControl.BLOCK, express=False)

QOS: Final[Mapping[str, QoS]] = MappingProxyType(
    {
        "state": _CONTROL,
        "update_state": _CONTROL,
        "command": _CONTROL,
        "clock": _CONTROL,
        "gains": _CONTROL,
        "goal": _CONTROL,
        "disturbance": _CONTROL,
        # The ball game's topics are on the control lane too: in lockstep the optimiser waits for the
        # tracker's BallEstimate, and the goal revisions sent just before it must not overtake it.
        "throw": _CONTROL,
        "camera": _CONTROL,
        "ball": _CONTROL,
        "impact": _CONTROL,
        "status": _HEALTH,
    }
)
"""Topic suffix -> publisher QoS."""


REALTIME_DROPPED: Final[frozenset[str]] = frozenset({"state", "update_state", "command"})
"""In realtime the 1 kHz samples are DROPped rather than BLOCKed when a link is congested: a sample
that cannot go out now is worthless a tick later, and a stopped or hung peer (its socket full) must
not hold up the plant's clock. In lockstep every sample is awaited, so there they BLOCK."""


def publisher_options(topic: str, *, realtime: bool = False) -> dict[str, Any]:
    """Keyword arguments for ``zenoh.Session.declare_publisher`` on ``topic`` (a suffix of TOPIC_MESSAGES).

    The encoding ``application/protobuf;tloc.v1.<Type>`` tells Zenoh tools
    what the payload is. ``realtime``: see :data:`REALTIME_DROPPED`.
    """
    qos = QOS[topic]
    congestion = zenoh.CongestionControl.DROP if realtime and topic in REALTIME_DROPPED else qos.congestion_control
    return {
        "encoding": zenoh.Encoding.APPLICATION_PROTOBUF.with_schema(PROTOBUF_TYPES[topic]),
        "priority": qos.priority,
        "congestion_control": congestion,
        "express": qos.express,
    }
