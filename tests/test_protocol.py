"""Tests of the protocol package: round trips, rejection of bad payloads, keys, schemas, MCAP."""

from __future__ import annotations

import dataclasses
import functools
import inspect
import math
import re
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import zenoh
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

import protocol
from protocol import (
    BallEstimate,
    BallObservation,
    Clock,
    Command,
    Disturbance,
    GainSchedule,
    Goal,
    Header,
    Impact,
    NodeState,
    OptimiserTiming,
    ProtocolError,
    State,
    Status,
    Throw,
    keys,
)
from protocol import tloc_pb2 as pb
from protocol.messages import MAX_RUN_NS, MAX_TICK, UINT32_MAX, UINT64_MAX, Message, header_tail

ROBOT = "doggy"


# ------------------------------------------------------------------- samples


def _header(sequence: int = 7, run_id: int = 0) -> Header:
    return Header(robot=ROBOT, publisher="plant", sequence=sequence, run_id=run_id)


def _awkward(rng: np.random.Generator, shape: tuple[int, ...]) -> np.ndarray:
    """Random doubles plus the values a lossy encoding would get wrong: -0.0, subnormal, extremes."""
    values = rng.standard_normal(shape)
    flat = values.reshape(-1)
    specials = [-0.0, 5e-324, np.finfo(np.float64).max, -np.finfo(np.float64).max, 1 / 3]
    flat[: len(specials)] = specials[: flat.size]
    return values


UNIT_AWKWARD = np.array([-0.0, 5e-324, 1.0])
"""A unit vector (Impact.normal) holding the values a lossy encoding would get wrong that a unit vector can hold."""


def _samples(extreme: bool, horizon: int = 500) -> list[Message]:
    """One message of each type; ``extreme`` puts every integer at its maximum, else at 0."""
    rng = np.random.default_rng(1 if extreme else 2)
    big, tick, time = (UINT64_MAX, MAX_TICK, MAX_RUN_NS) if extreme else (0, 0, 0)
    header = _header(big, run_id=big)
    timing = OptimiserTiming(forecast_ms=1.5, linearise_ms=2.25, discretise_ms=0.0, dp_ms=30.125, total_ms=34.0)
    return [
        State(
            header=header,
            tick=tick,
            sim_time_ns=time,
            x=_awkward(rng, (12,)),
            bat_position=_awkward(rng, (3,)),
            bat_velocity=_awkward(rng, (3,)),
            impacts=big,
        ),
        Command(header=header, tick=tick, torque=_awkward(rng, (3,)), gain_schedule_id=big),
        GainSchedule(
            header=header,
            id=big or 1,
            first_tick=tick - horizon if extreme else 0,
            gains=_awkward(rng, (horizon, 3, 13)),
            forecast=_awkward(rng, (horizon + 1, 12)),
            goal_id=big,
            timing=timing,
            ends_at_impact=extreme,
        ),
        Goal(
            header=header,
            id=big or 1,
            position=_awkward(rng, (3,)),
            velocity=_awkward(rng, (3,)),
            hit_time_ns=time,
            q_p=1e6,
            q_v=0.0,
            q_vib=np.finfo(np.float64).max,
            r_tau=5e-324,
            revision=UINT32_MAX if extreme else 0,
            ends_at_impact=extreme,
        ),
        Disturbance(
            header=header,
            torque=_awkward(rng, (3,)),
            start_ns=time - 1 if extreme else 0,
            end_ns=time if extreme else None,
        ),
        Clock(header=header, tick=tick, sim_time_ns=time),
        Status(
            header=header,
            node="firmware",
            state=NodeState.FAILED if extreme else NodeState.STARTING,
            sim_time_ns=time,
            counters={"deadline_misses": big, "messages_sent": 3, "ünïcode": 1} if extreme else {},
            last_error="solver diverged: ‖x‖ = ∞" if extreme else "",
        ),
        Throw(header=header, ball_id=big or 1, release_time_ns=time, release_position=_awkward(rng, (3,)),
              release_velocity=_awkward(rng, (3,)), target=_awkward(rng, (3,))),
        BallObservation(header=header, tick=tick, sim_time_ns=time, ball_id=big,
                        position=_awkward(rng, (3,)) if extreme else None, impacts=big),
        BallEstimate(header=header, tick=tick, ball_id=big,
                     state=_awkward(rng, (6,)) if extreme else None,
                     covariance=_awkward(rng, (6, 6)) if extreme else None, playable=extreme, hit_time_ns=time,
                     hit_position=_awkward(rng, (3,)) if extreme else None,
                     hit_velocity=_awkward(rng, (3,)) if extreme else None,
                     effective_mass=np.finfo(np.float64).max if extreme else 0.0,
                     reason="" if extreme else "unplayable: n radial ‖·‖", goal_id=big,
                     revision=UINT32_MAX if extreme else 0, rest_goal_id=big, impacts=big),
        Impact(header=header, ball_id=big or 1, contact_time_ns=time, impulse=1.0 / 3 if extreme else 0.0,
               inverse_effective_mass=0.0 if extreme else 5e-324, normal=UNIT_AWKWARD,
               **{name: _awkward(rng, (3,)) for name in ("ball_position", "ball_velocity_before",
                                                          "ball_velocity_after", "bat_position",
                                                          "bat_velocity_before", "bat_velocity_after")}),
    ]


SAMPLES = _samples(True) + _samples(False)
SMALL = _samples(True, horizon=2)  # for per-byte loops over whole payloads
KINDS = len(protocol.MESSAGE_TYPES)
IDS = [f"{type(m).__name__}-{'max' if i < KINDS else 'zero'}" for i, m in enumerate(SAMPLES)]


def _mutated(message: Message, change: Callable[[Any], None]) -> bytes:
    """``message`` encoded, changed at the protobuf level by ``change`` and re-encoded."""
    raw = type(message)._PB.FromString(message.encode())
    change(raw)
    return raw.SerializeToString()


# ---------------------------------------------------------------- round trip


@pytest.mark.parametrize("message", SAMPLES, ids=IDS)
def test_round_trip_is_exact(message: Message) -> None:
    decoded = type(message).decode(message.encode())
    assert decoded == message
    for field in dataclasses.fields(message):
        value = getattr(message, field.name)
        if isinstance(value, np.ndarray):
            got = getattr(decoded, field.name)
            assert got.dtype == np.float64 and got.shape == value.shape
            assert got.tobytes() == value.tobytes()  # bit-exact, e.g. -0.0 stays -0.0


@pytest.mark.parametrize("message", SAMPLES, ids=IDS)
def test_decode_accepts_bytearray_and_memoryview(message: Message) -> None:
    data = message.encode()
    assert type(message).decode(bytearray(data)) == message
    assert type(message).decode(memoryview(data)) == message


def test_encode_is_deterministic_for_maps() -> None:
    a = Status(header=_header(), node="n", state=NodeState.RUNNING, sim_time_ns=1, counters={"a": 1, "b": 2})
    b = Status(header=_header(), node="n", state=NodeState.RUNNING, sim_time_ns=1, counters={"b": 2, "a": 1})
    assert a.encode() == b.encode()


def test_messages_are_immutable_and_copy_their_arrays() -> None:
    x = np.zeros(12)
    state = State(header=_header(), tick=0, sim_time_ns=0, x=x, bat_position=[0, 0, 0], bat_velocity=(0, 0, 0))
    x[0] = 1.0
    assert state.x[0] == 0.0
    with pytest.raises(ValueError):
        state.x[0] = 2.0
    with pytest.raises(dataclasses.FrozenInstanceError):
        state.tick = 1  # type: ignore[misc]


@pytest.mark.parametrize("message", SAMPLES, ids=IDS)
def test_messages_work_with_dataclass_tools(message: Message) -> None:
    assert dataclasses.replace(message) == message
    assert set(dataclasses.asdict(message)) == {f.name for f in dataclasses.fields(message)}


def test_gain_schedule_horizon() -> None:
    assert SAMPLES[2].horizon == 500
    assert SMALL[2].horizon == 2


@pytest.mark.parametrize("horizon", [0, 1, 2, 300])
@pytest.mark.parametrize("extreme", [False, True])
def test_gain_schedule_encodes_the_bytes_protobuf_writes(horizon: int, extreme: bool) -> None:
    """GainSchedule.encode writes its arrays itself; protobuf's own serialiser must write the same bytes."""
    schedule = next(m for m in _samples(extreme, horizon) if isinstance(m, GainSchedule))
    header = schedule.header
    reference = pb.GainSchedule(
        id=schedule.id, first_tick=schedule.first_tick, horizon=schedule.horizon,
        gains=schedule.gains.ravel().tolist(), forecast=schedule.forecast.ravel().tolist(), goal_id=schedule.goal_id,
        timing=pb.OptimiserTiming(**dataclasses.asdict(schedule.timing)), ends_at_impact=schedule.ends_at_impact,
        header=pb.Header(schema_version=protocol.SCHEMA_VERSION, type=pb.MESSAGE_TYPE_GAIN_SCHEDULE,
                         sequence=header.sequence, robot=header.robot, publisher=header.publisher,
                             run_id=header.run_id),
    )
    assert schedule.encode() == reference.SerializeToString(deterministic=True)


def test_disturbance_interval_is_half_open() -> None:
    closed = Disturbance(header=_header(), torque=[1, 0, 0], start_ns=10, end_ns=20)
    assert [closed.is_active(t) for t in (9, 10, 19, 20)] == [False, True, True, False]
    open_ended = Disturbance(header=_header(), torque=[1, 0, 0], start_ns=10)
    assert open_ended.end_ns is None and open_ended.is_active(MAX_RUN_NS)
    assert not pb.Disturbance.FromString(open_ended.encode()).HasField("end_ns")


def test_python_enums_match_the_proto() -> None:
    proto_states = {v.name.removeprefix("NODE_STATE_"): v.number for v in pb.NodeState.DESCRIPTOR.values if v.number}
    assert {s.name: s.value for s in NodeState} == proto_states
    proto_types = {v.number for v in pb.MessageType.DESCRIPTOR.values if v.number}
    assert sorted(cls._TYPE for cls in protocol.MESSAGE_TYPES) == sorted(proto_types)


# ---------------------------------------------------------- decode rejection


@pytest.mark.parametrize("cls", protocol.MESSAGE_TYPES)
def test_decode_rejects_empty_payload(cls: type[Message]) -> None:
    with pytest.raises(ProtocolError, match=rf"^{cls.__name__}\.header: missing"):
        cls.decode(b"")


@pytest.mark.parametrize("message", SAMPLES[:KINDS], ids=IDS[:KINDS])
@pytest.mark.parametrize("version", [0, 2, 2**32 - 1])
def test_decode_rejects_other_schema_versions(message: Message, version: int) -> None:
    data = _mutated(message, lambda raw: setattr(raw.header, "schema_version", version))
    with pytest.raises(
        ProtocolError, match=rf"{type(message).__name__}\.header\.schema_version: expected 1, got {version}"
    ):
        type(message).decode(data)


@pytest.mark.parametrize("message", SMALL, ids=lambda m: type(m).__name__)
def test_decode_rejects_other_message_types(message: Message) -> None:
    """Caught by the header's type, unless the field layouts already clash in parsing."""
    data = message.encode()
    for cls in protocol.MESSAGE_TYPES:
        if cls is not type(message):
            with pytest.raises(
                ProtocolError,
                match=rf"^{cls.__name__}(\.header\.type: expected MESSAGE_TYPE_\w+, got MESSAGE_TYPE_|: cannot parse)",
            ):
                cls.decode(data)


@pytest.mark.parametrize("message", SMALL, ids=lambda m: type(m).__name__)
def test_decode_rejects_every_truncation(message: Message) -> None:
    """The header is the last field on the wire, so no proper prefix decodes."""
    data = message.encode()
    for length in range(len(data)):
        with pytest.raises(ProtocolError, match=rf"^{type(message).__name__}"):
            type(message).decode(data[:length])


def test_decode_rejects_truncated_large_gain_schedule() -> None:
    data = SAMPLES[2].encode()
    for length in (1, len(data) // 2, len(data) - 100, len(data) - 1):
        with pytest.raises(ProtocolError, match=r"^GainSchedule"):
            GainSchedule.decode(data[:length])


@pytest.mark.parametrize("cls", protocol.MESSAGE_TYPES)
def test_decode_rejects_random_garbage(cls: type[Message]) -> None:
    rng = np.random.default_rng(3)
    for length in list(range(1, 64)) + [200, 1000, 10_000]:
        with pytest.raises(ProtocolError, match=rf"^{cls.__name__}"):
            cls.decode(rng.bytes(length))


def test_decode_wraps_protobuf_errors() -> None:
    with pytest.raises(ProtocolError, match=r"State: cannot parse 3 bytes as tloc\.v1\.State") as info:
        State.decode(b"\xff\xff\xff")
    assert type(info.value.__cause__).__name__ == "DecodeError"


def _array_fields(message: Message) -> list[str]:
    return [f.name for f in dataclasses.fields(message) if isinstance(getattr(message, f.name), np.ndarray)]


ARRAY_CASES = [(m, name) for m in SMALL for name in _array_fields(m)]


@pytest.mark.parametrize(("message", "field"), ARRAY_CASES, ids=[f"{type(m).__name__}.{f}" for m, f in ARRAY_CASES])
@pytest.mark.parametrize("delta", [-1, +1])
def test_decode_rejects_wrong_array_sizes(message: Message, field: str, delta: int) -> None:
    def resize(raw: Any) -> None:
        values = getattr(raw, field)
        if delta < 0:
            del values[-1]
        else:
            values.append(0.0)

    n = getattr(message, field).size
    with pytest.raises(
        ProtocolError, match=rf"^{type(message).__name__}\.{field}: expected .*{n} values.*, got {n + delta}$"
    ):
        type(message).decode(_mutated(message, resize))


def test_gain_schedule_size_error_explains_the_count() -> None:
    data = _mutated(SAMPLES[2], lambda raw: raw.gains.__delitem__(-1))
    with pytest.raises(ProtocolError) as info:
        GainSchedule.decode(data)
    assert str(info.value) == "GainSchedule.gains: expected N*3*13 = 19500 values for N=500, got 19499"
    data = _mutated(SAMPLES[2], lambda raw: raw.forecast.append(1.0))
    with pytest.raises(
        ProtocolError, match=r"^GainSchedule\.forecast: expected \(N\+1\)\*12 = 6012 values for N=500, got 6013$"
    ):
        GainSchedule.decode(data)


def test_zero_horizon_is_an_acknowledgement() -> None:
    """N = 0: the update ran and there is no new policy; it round-trips, and stray arrays are rejected."""
    ack = dataclasses.replace(SMALL[2], gains=np.zeros((0, 3, 13)), forecast=np.zeros((1, 12)))
    back = GainSchedule.decode(ack.encode())
    assert back.horizon == 0 and back.forecast.shape == (1, 12) and back.first_tick == ack.first_tick
    data = _mutated(SMALL[2], lambda raw: setattr(raw, "horizon", 0))
    with pytest.raises(ProtocolError, match=r"GainSchedule\.gains: expected N\*3\*13 = 0 values for N=0"):
        GainSchedule.decode(data)


def _float_paths(descriptor: Any, prefix: tuple[str, ...] = ()) -> list[tuple[str, ...]]:
    """Every double field of a protobuf message type, nested ones included, except the header."""
    paths = []
    for field in descriptor.fields:
        if field.type == field.TYPE_DOUBLE:
            paths.append((*prefix, field.name))
        elif (
            field.message_type is not None and field.name != "header" and not field.message_type.GetOptions().map_entry
        ):
            paths.extend(_float_paths(field.message_type, (*prefix, field.name)))
    return paths


FLOAT_CASES = [(m, path) for m in SMALL for path in _float_paths(type(m)._PB.DESCRIPTOR)]


@pytest.mark.parametrize(
    ("message", "path"), FLOAT_CASES, ids=[f"{type(m).__name__}.{'.'.join(p)}" for m, p in FLOAT_CASES]
)
@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_decode_rejects_non_finite_floats(message: Message, path: tuple[str, ...], bad: float) -> None:
    def poison(raw: Any) -> None:
        *parents, name = path
        for parent in parents:
            raw = getattr(raw, parent)
        if isinstance(getattr(raw, name), float):
            setattr(raw, name, bad)
        else:
            getattr(raw, name)[-1] = bad

    owner = "OptimiserTiming" if len(path) > 1 else type(message).__name__
    with pytest.raises(ProtocolError, match=rf"^{owner}\.{path[-1]}: expected (a )?finite"):
        type(message).decode(_mutated(message, poison))


def test_decode_rejects_an_intercept_time_or_mass_without_an_intercept() -> None:
    """A non-playable estimate carries no T and no m_eff: a payload with either is rejected, as on construction."""
    unplayable = BallEstimate(header=Header(robot="doggy", publisher="tracker", sequence=1), tick=3, ball_id=1)
    for name, value in (("hit_time_ns", 5), ("effective_mass", 0.5)):
        message = pb.BallEstimate.FromString(unplayable.encode())
        setattr(message, name, value)
        with pytest.raises(ProtocolError, match=rf"BallEstimate\.{name}: expected 0 unless playable, got {value}"):
            BallEstimate.decode(message.SerializeToString())


def _with_normal(normal: list[float]) -> Callable[[Any], None]:
    def change(raw: Any) -> None:
        raw.ClearField("normal")
        raw.normal.extend(normal)
    return change


def test_decode_rejects_an_impact_normal_that_is_no_unit_vector() -> None:
    for normal in ([0.0, 0.0, 0.0], [0.6, 0.8, 1e-4]):
        with pytest.raises(ProtocolError, match=r"Impact\.normal: expected a unit vector"):
            Impact.decode(_mutated(SAMPLES[10], _with_normal(normal)))
    assert Impact.decode(_mutated(SAMPLES[10], _with_normal([0.6, 0.8, 0.0]))).normal.tolist() == [0.6, 0.8, 0.0]


@pytest.mark.parametrize("state", [0, 99])
def test_decode_rejects_unknown_node_states(state: int) -> None:
    data = _mutated(SAMPLES[6], lambda raw: setattr(raw, "state", state))
    with pytest.raises(ProtocolError, match=rf"Status\.state: expected one of STARTING, .*, got {state}"):
        Status.decode(data)


@pytest.mark.parametrize(("field", "value"), [("robot", ""), ("robot", "a/b"), ("publisher", "p*")])
def test_decode_rejects_bad_header_names(field: str, value: str) -> None:
    data = _mutated(SMALL[5], lambda raw: setattr(raw.header, field, value))
    with pytest.raises(ProtocolError, match=rf"Header\.{field}"):
        Clock.decode(data)


# ---------------------------------------------------- construction rejection


def _state(**changes: Any) -> State:
    fields = dict(
        header=_header(), tick=1, sim_time_ns=1, x=np.zeros(12), bat_position=np.zeros(3), bat_velocity=np.zeros(3)
    )
    return State(**(fields | changes))


def _schedule(**changes: Any) -> GainSchedule:
    fields = dataclasses.asdict(SMALL[2]) | {"header": _header(), "timing": SMALL[2].timing}
    return GainSchedule(**(fields | changes))


@pytest.mark.parametrize(
    ("build", "pattern"),
    [
        (lambda: _state(x=np.zeros(11)), r"State\.x: expected shape \(12,\), got \(11,\)"),
        (lambda: _state(x=np.zeros((12, 1))), r"State\.x: expected shape"),
        (lambda: _state(x=["a"] * 12), r"State\.x: expected an array of floats"),
        (
            lambda: _state(bat_velocity=[0, math.nan, 0]),
            r"State\.bat_velocity: expected finite values, got nan at index \[1\]",
        ),
        (lambda: _state(bat_position=[0, 0, -math.inf]), r"State\.bat_position: expected finite values, got -inf"),
        (lambda: _state(sim_time_ns=0.001), r"State\.sim_time_ns: expected an integer number of ns, got float"),
        (lambda: _state(sim_time_ns=-1), r"State\.sim_time_ns: expected 0 <= value"),
        (lambda: _state(sim_time_ns=MAX_RUN_NS + 1), r"State\.sim_time_ns: expected 0 <= value <= 3600000000000"),
        (lambda: _state(tick=True), r"State\.tick: expected an integer, got bool"),
        (lambda: _state(tick=MAX_TICK + 1), r"State\.tick: expected 0 <= value <= 3600000"),
        (lambda: _schedule(first_tick=MAX_TICK - 1), r"GainSchedule\.horizon: expected 0 <= value <= 1, got 2"),
        (lambda: Header(robot="doggy", publisher="plant", sequence=0, run_id=2**64), r"Header\.run_id: expected 0 <= value"),
        (lambda: _state(header=None), r"State\.header: expected a Header"),
        (
            lambda: _schedule(gains=np.zeros((3, 13)), forecast=np.zeros((1, 12))),
            r"GainSchedule\.gains: expected shape \(N, 3, 13\) with N >= 0",
        ),
        (lambda: _schedule(gains=np.zeros((2, 3, 12))), r"GainSchedule\.gains: expected shape \(2, 3, 13\)"),
        (
            lambda: _schedule(forecast=np.zeros((2, 12))),
            r"GainSchedule\.forecast: expected shape \(3, 12\), got \(2, 12\)",
        ),
        (lambda: _schedule(id=0), r"GainSchedule\.id: expected 1 <= value"),
        (lambda: _schedule(timing=None), r"GainSchedule\.timing: expected OptimiserTiming"),
        (
            lambda: OptimiserTiming(forecast_ms=-1, linearise_ms=0, discretise_ms=0, dp_ms=0, total_ms=0),
            r"OptimiserTiming\.forecast_ms: expected a float >= 0",
        ),
        (lambda: dataclasses.replace(SMALL[3], q_vib=-0.5), r"Goal\.q_vib: expected a float >= 0"),
        (lambda: dataclasses.replace(SMALL[3], r_tau="1"), r"Goal\.r_tau: expected a float, got str"),
        (
            lambda: dataclasses.replace(SMALL[3], hit_time_ns=1.0),
            r"Goal\.hit_time_ns: expected an integer number of ns",
        ),
        (lambda: dataclasses.replace(SMALL[3], revision=-1), r"Goal\.revision: expected 0 <= value"),
        (lambda: dataclasses.replace(SMALL[3], revision=UINT32_MAX + 1), r"Goal\.revision: expected 0 <= value <= 4294967295"),
        (lambda: dataclasses.replace(SMALL[3], revision=2.0), r"Goal\.revision: expected an integer, got float"),
        (lambda: dataclasses.replace(SMALL[3], revision=True), r"Goal\.revision: expected an integer, got bool"),
        (
            lambda: Disturbance(header=_header(), torque=[0, 0, 0], start_ns=5, end_ns=5),
            r"Disturbance\.end_ns: expected > start_ns = 5",
        ),
        (lambda: dataclasses.replace(SMALL[6], state=0), r"Status\.state: expected one of"),
        (lambda: dataclasses.replace(SMALL[6], state="RUNNING"), r"Status\.state: expected a NodeState, got str"),
        (lambda: dataclasses.replace(SMALL[6], counters={"": 1}), r"Status\.counters: expected non-empty str keys"),
        (lambda: dataclasses.replace(SMALL[6], counters={"n": -1}), r"Status\.counters\['n'\]: expected 0 <= value"),
        (lambda: dataclasses.replace(SMALL[6], node="a b"), r"Status\.node: 'a b' contains ' '"),
        (lambda: Header(robot="doggy", publisher="plant", sequence=-1), r"Header\.sequence: expected 0 <= value"),
        (lambda: dataclasses.replace(SMALL[7], ball_id=0), r"Throw\.ball_id: expected 1 <= value"),
        (lambda: dataclasses.replace(SMALL[7], release_velocity=[0, math.nan, 0]),
         r"Throw\.release_velocity: expected finite values, got nan at index \[1\]"),
        (lambda: dataclasses.replace(SMALL[8], ball_id=0), r"BallObservation\.position: expected None without a ball"),
        (lambda: dataclasses.replace(SMALL[8], position=[0, 0]), r"BallObservation\.position: expected shape \(3,\)"),
        (lambda: dataclasses.replace(SMALL[9], covariance=None), r"BallEstimate\.covariance: expected a \(6, 6\) covariance"),
        (lambda: dataclasses.replace(SMALL[9], state=None), r"BallEstimate\.covariance: expected None without a state"),
        (lambda: dataclasses.replace(SMALL[9], covariance=np.zeros(36)), r"BallEstimate\.covariance: expected shape \(6, 6\)"),
        (lambda: dataclasses.replace(SMALL[9], playable=False), r"BallEstimate\.hit_position: expected None unless playable"),
        (lambda: dataclasses.replace(SMALL[9], hit_velocity=None), r"BallEstimate\.hit_velocity: expected 3 values when playable"),
        (lambda: dataclasses.replace(SMALL[9], playable=1), r"BallEstimate\.playable: expected a bool"),
        (lambda: dataclasses.replace(SMALL[9], playable=False, hit_position=None, hit_velocity=None),
         r"BallEstimate\.hit_time_ns: expected 0 unless playable, got \d+"),
        (lambda: dataclasses.replace(SMALL[9], playable=False, hit_position=None, hit_velocity=None, hit_time_ns=0),
         r"BallEstimate\.effective_mass: expected 0 unless playable, got [\d.]+"),
        (lambda: dataclasses.replace(SMALL[9], effective_mass=math.inf), r"BallEstimate\.effective_mass: expected a finite"),
        (lambda: dataclasses.replace(SMALL[10], impulse=-1.0), r"Impact\.impulse: expected a float >= 0"),
        (lambda: dataclasses.replace(SMALL[10], inverse_effective_mass=-1e-3),
         r"Impact\.inverse_effective_mass: expected a float >= 0"),
        (lambda: dataclasses.replace(SMALL[10], normal=[0.0, 0.0, 2.0]),
         r"Impact\.normal: expected a unit vector \(\|n\| = 1 within 1e-09\), got \|n\| = 2\.0"),
        (lambda: dataclasses.replace(SMALL[10], normal=[0.0, 0.0, 1.0 + 2e-9]), r"Impact\.normal: expected a unit vector"),
    ],
)
def test_construction_validates(build: Callable[[], object], pattern: str) -> None:
    with pytest.raises(ProtocolError, match=pattern):
        build()


def test_protocol_error_is_a_value_error() -> None:
    assert issubclass(ProtocolError, ValueError)


# ---------------------------------------------------------------------- keys


def _all_keys(robot: str) -> list[str]:
    return [
        keys.state(robot),
        keys.command(robot),
        keys.gains(robot),
        keys.goal(robot),
        keys.disturbance(robot),
        keys.clock(robot),
        keys.status(robot, "plant"),
        keys.throw(robot),
        keys.camera(robot),
        keys.ball(robot),
        keys.impact(robot),
    ]


def test_keys_are_namespaced_by_robot() -> None:
    assert _all_keys("doggy") == [
        "tloc/doggy/state",
        "tloc/doggy/command",
        "tloc/doggy/gains",
        "tloc/doggy/goal",
        "tloc/doggy/disturbance",
        "tloc/doggy/clock",
        "tloc/doggy/status/plant",
        "tloc/doggy/throw",
        "tloc/doggy/camera",
        "tloc/doggy/ball",
        "tloc/doggy/impact",
    ]
    assert keys.all_topics("doggy") == "tloc/doggy/**"


@pytest.mark.parametrize(("a", "b"), [("doggy", "kitty"), ("a", "ab"), ("ab", "a"), ("status", "state")])
def test_two_robots_keys_never_overlap(a: str, b: str) -> None:
    own, other = zenoh.KeyExpr(keys.all_topics(a)), zenoh.KeyExpr(keys.all_topics(b))
    for key in map(zenoh.KeyExpr, _all_keys(a)):
        assert own.includes(key)
        assert not key.intersects(other)
    assert not own.intersects(other)


BAD_NAMES = [
    "",
    "a/b",
    "/",
    "*",
    "**",
    "a*",
    "$*",
    "a$b",
    "a?",
    "#x",
    " a",
    "a b",
    "a\tb",
    "a\n",
    "a\u00a0b",
    "a\x00",
    7,
    None,
]


@pytest.mark.parametrize("name", BAD_NAMES, ids=repr)
def test_bad_robot_names_are_rejected(name: Any) -> None:
    with pytest.raises(ProtocolError, match=r"robot name: "):
        keys.state(name)
    with pytest.raises(ProtocolError, match=r"node name: "):
        keys.status(ROBOT, name)


def test_every_key_is_a_valid_zenoh_key() -> None:
    for key in _all_keys("doggy-2_α.v1") + [keys.all_topics("x")]:
        assert str(zenoh.KeyExpr(key)) == key


def test_parse_key_maps_keys_to_message_classes() -> None:
    found = {keys.parse_key(key) for key in _all_keys(ROBOT)}
    assert {t.message_class for t in found} == set(protocol.MESSAGE_TYPES)
    assert keys.parse_key(zenoh.KeyExpr("tloc/doggy/status/optimiser")) == keys.Topic("doggy", "status", "optimiser")
    assert keys.parse_key("tloc/doggy/gains").message_class is GainSchedule


@pytest.mark.parametrize(
    "key",
    [
        "tloc/doggy",
        "other/doggy/state",
        "tloc/doggy/stat",
        "tloc/doggy/state/x",
        "tloc/doggy/status",
        "tloc/a b/state",
        "tloc/doggy/status/a/b",
    ],
)
def test_parse_key_rejects_foreign_keys(key: str) -> None:
    with pytest.raises(ProtocolError):
        keys.parse_key(key)


def test_topic_tables_are_complete() -> None:
    assert set(keys.TOPIC_MESSAGES.values()) == set(protocol.MESSAGE_TYPES)
    assert set(keys.QOS) == set(keys.TOPIC_MESSAGES) == set(keys.PROTOBUF_TYPES)
    assert keys.PROTOBUF_TYPES["gains"] == "tloc.v1.GainSchedule"
    assert keys.PROTOBUF_TYPES["status"] == "tloc.v1.Status"


def test_publisher_options_fit_declare_publisher() -> None:
    accepted = set(inspect.signature(zenoh.Session.declare_publisher).parameters)
    for topic in keys.TOPIC_MESSAGES:
        options = keys.publisher_options(topic)
        assert set(options) <= accepted
        assert str(options["encoding"]) == f"application/protobuf;{keys.PROTOBUF_TYPES[topic]}"


# ------------------------------------------------------ schemas, MCAP, codegen


def _assert_matches(raw: Any, message: Message) -> None:
    """A protobuf message decoded without project code holds the dataclass's values."""
    assert raw.DESCRIPTOR.full_name == type(message).protobuf_type()
    assert raw.header.schema_version == protocol.SCHEMA_VERSION
    for field in dataclasses.fields(message):
        value, got = getattr(message, field.name), getattr(raw, field.name)
        if isinstance(value, np.ndarray):
            assert np.array(got).tobytes() == value.ravel().tobytes()
        elif dataclasses.is_dataclass(value):
            assert {f.name: getattr(got, f.name) for f in dataclasses.fields(value)} == dataclasses.asdict(value)
        elif value is None:  # an absent optional field, or an empty repeated one
            assert len(got) == 0 if hasattr(got, "__len__") else not raw.HasField(field.name)
        elif isinstance(value, dict):
            assert dict(got) == dict(value)
        else:
            assert got == value
    if isinstance(message, GainSchedule):
        assert raw.horizon == message.horizon


def _class_from_schema(name: str, schema: bytes) -> Any:
    """What a generic tool does: rebuild the class from the schema bytes in a fresh pool."""
    pool = descriptor_pool.DescriptorPool()
    for file in descriptor_pb2.FileDescriptorSet.FromString(schema).file:
        pool.Add(file)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(name))


@pytest.mark.parametrize("topic", sorted(keys.TOPIC_MESSAGES))
def test_file_descriptor_set_alone_decodes_each_topic(topic: str) -> None:
    cls = keys.TOPIC_MESSAGES[topic]
    rebuilt = _class_from_schema(keys.PROTOBUF_TYPES[topic], cls.file_descriptor_set())
    assert rebuilt is not cls._PB
    for message in SAMPLES:
        if type(message) is cls:
            _assert_matches(rebuilt.FromString(message.encode()), message)


def test_mcap_round_trip_decodes_without_project_code(tmp_path: Path) -> None:
    from mcap.reader import make_reader
    from mcap.writer import Writer
    from mcap_protobuf.decoder import DecoderFactory

    path = tmp_path / "all.mcap"
    messages = {keys.parse_key(k).topic: k for k in _all_keys(ROBOT)}
    with path.open("wb") as stream:
        writer = Writer(stream)
        writer.start()
        for log_time, message in enumerate(SAMPLES[:KINDS]):
            cls = type(message)
            schema_id = writer.register_schema(
                name=cls.protobuf_type(), encoding=protocol.SCHEMA_ENCODING, data=cls.file_descriptor_set()
            )
            topic = next(t for t, c in keys.TOPIC_MESSAGES.items() if c is cls)
            channel_id = writer.register_channel(
                topic=messages[topic], message_encoding=protocol.MESSAGE_ENCODING, schema_id=schema_id
            )
            writer.add_message(channel_id=channel_id, log_time=log_time, data=message.encode(), publish_time=log_time)
        writer.finish()

    with path.open("rb") as stream:
        read = list(make_reader(stream, decoder_factories=[DecoderFactory()]).iter_decoded_messages())
    assert len(read) == KINDS
    for (schema, channel, record, decoded), message in zip(read, SAMPLES[:KINDS], strict=True):
        assert schema.encoding == "protobuf" and channel.message_encoding == "protobuf"
        assert keys.parse_key(channel.topic).message_class is type(message)
        assert type(decoded) is not type(message)._PB  # built from the file's schema, not our module
        _assert_matches(decoded, message)
        assert type(message).decode(record.data) == message


def test_committed_tloc_pb2_matches_the_proto() -> None:
    """grpcio-tools is in the test extra: without it this fails (ImportError) rather than skip."""
    from protocol.generate import compile_file_descriptor

    compiled = descriptor_pb2.FileDescriptorProto.FromString(compile_file_descriptor())
    committed = descriptor_pb2.FileDescriptorProto.FromString(pb.DESCRIPTOR.serialized_pb)
    assert committed == compiled, "protocol/tloc_pb2.py is stale: run .venv/bin/python protocol/generate.py"


def test_generated_code_does_not_pin_the_protobuf_runtime() -> None:
    """Gencode calling runtime_version would demand protobuf >= its protoc version (see generate.py)."""
    source = Path(pb.__file__).read_text()
    assert "runtime_version" not in source
    assert "# Protobuf Python Version: 5.26.1" in source


@pytest.mark.parametrize("message", SAMPLES, ids=IDS)
def test_every_payload_ends_with_its_run_id(message):
    """What the transport checks before parsing: the header is last on the wire, its run id last in it."""
    run_id = message.header.run_id
    assert message.encode().endswith(header_tail(run_id)) and len(header_tail(run_id)) == (9 if run_id else 0)
    other = dataclasses.replace(message, header=dataclasses.replace(message.header, run_id=12345))
    assert other.encode().endswith(header_tail(12345)) and not other.encode().endswith(header_tail(12346))


@pytest.mark.parametrize(
    ("pb_type", "fields", "pattern"),
    [
        (pb.State, {"tick": UINT64_MAX, "x": [0.0] * 12, "bat_position": [0.0] * 3, "bat_velocity": [0.0] * 3},
         r"State\.tick: expected 0 <= value <= 3600000"),
        (pb.State, {"sim_time_ns": 2**63 - 1, "x": [0.0] * 12, "bat_position": [0.0] * 3, "bat_velocity": [0.0] * 3},
         r"State\.sim_time_ns: expected 0 <= value <= 3600000000000"),
        (pb.Command, {"tick": UINT64_MAX, "torque": [0.0] * 3}, r"Command\.tick: expected 0 <= value"),
        (pb.GainSchedule, {"id": 1, "first_tick": UINT64_MAX, "forecast": [0.0] * 12}, r"GainSchedule\.first_tick"),
        (pb.GainSchedule, {"id": 1, "first_tick": MAX_TICK, "horizon": 1}, r"GainSchedule\.horizon: expected 0 <= value <= 0"),
        (pb.Goal, {"id": 1, "position": [0.0] * 3, "velocity": [0.0] * 3, "hit_time_ns": 2**63 - 1},
         r"Goal\.hit_time_ns: expected 0 <= value <= 3600000000000"),
        (pb.Clock, {"tick": UINT64_MAX}, r"Clock\.tick"),
        (pb.Status, {"node": "plant", "state": 3, "sim_time_ns": MAX_RUN_NS + 1}, r"Status\.sim_time_ns"),
    ],
)
def test_decoding_rejects_ticks_and_times_beyond_the_longest_run(pb_type, fields, pattern):
    """Well-formed payloads with extreme ticks or times: rejected at the boundary, never a node's overflow later."""
    message = pb_type(**fields)
    cls = next(c for c in protocol.MESSAGE_TYPES if c._PB is pb_type)
    message.header.CopyFrom(pb.Header(schema_version=protocol.SCHEMA_VERSION, type=cls._TYPE, robot=ROBOT, publisher="x"))
    with pytest.raises(ProtocolError, match=pattern):
        cls.decode(message.SerializeToString())


# ------------------------------------------- kinds against the descriptor


def _descriptor_with(name: str, change: Callable[[Any], None]) -> Any:
    """tloc.v1.<name> as the .proto would describe it after ``change`` (of its DescriptorProto), in a fresh pool."""
    file = descriptor_pb2.FileDescriptorProto.FromString(pb.DESCRIPTOR.serialized_pb)
    change(next(m for m in file.message_type if m.name == name))
    pool = descriptor_pool.DescriptorPool()
    pool.Add(file)
    return pool.FindMessageTypeByName(f"tloc.v1.{name}")


F = descriptor_pb2.FieldDescriptorProto


@pytest.mark.parametrize(
    ("change", "pattern"),
    [
        (lambda m: m.field.add(name="spin", number=7, type=F.TYPE_DOUBLE, label=F.LABEL_OPTIONAL),
         r"State does not match tloc\.v1\.State: tloc\.proto field 'spin' has no kind"),
        (lambda m: m.field.remove(next(f for f in m.field if f.name == "impacts")), r"'impacts' is not a field of the \.proto"),
        (lambda m: setattr(next(f for f in m.field if f.name == "tick"), "type", F.TYPE_DOUBLE), r"'tick': Integer expects"),
        (lambda m: setattr(next(f for f in m.field if f.name == "impacts"), "type", F.TYPE_UINT32),
         r"'impacts': Integer expects a range within \[0, 4294967295\]"),
        (lambda m: setattr(next(f for f in m.field if f.name == "x"), "label", F.LABEL_OPTIONAL), r"'x': Floats expects a repeated double"),
    ],
)
def test_a_field_and_its_kind_must_agree(change: Callable[[Any], None], pattern: str) -> None:
    """What runs at import for every message: a .proto field without a kind, or of another type, fails loudly."""
    from protocol.layout import _Layout

    with pytest.raises(TypeError, match=pattern):
        _Layout(State, _descriptor_with("State", change), {})
    _Layout(State, _descriptor_with("State", lambda m: None), {})  # unchanged: fine


@pytest.mark.parametrize("change", [
    lambda m: m.field.add(name="host", number=7, type=F.TYPE_STRING, label=F.LABEL_OPTIONAL),  # after run_id: breaks the tail
    lambda m: m.field.remove(next(f for f in m.field if f.name == "sequence")),
    lambda m: setattr(next(f for f in m.field if f.name == "run_id"), "number", 9),
])
def test_the_hand_written_header_must_match_the_proto(change: Callable[[Any], None]) -> None:
    """The header is encoded and decoded by hand (and the run id must stay its last field): any change fails at import."""
    from protocol.messages import check_header_fields

    with pytest.raises(TypeError, match=r"tloc\.v1\.Header has fields .* by hand: update both"):
        check_header_fields(_descriptor_with("Header", change))
    check_header_fields(_descriptor_with("Header", lambda m: None))


@pytest.mark.parametrize("change", [
    lambda m: m.field.add(name="spin", number=16, type=F.TYPE_DOUBLE, label=F.LABEL_OPTIONAL),  # after the header
    lambda m: setattr(next(f for f in m.field if f.name == "header"), "number", 14),
    lambda m: m.field.remove(next(f for f in m.field if f.name == "header")),
])
def test_every_message_ends_with_its_header(change: Callable[[Any], None]) -> None:
    """header_tail and the canonical codec read the header as field 15, the last: anything else fails at import."""
    from protocol.messages import check_header_field

    with pytest.raises(TypeError, match=r"tloc\.v1\.State: expected `Header header = 15;` as its last field"):
        check_header_field(_descriptor_with("State", change))
    check_header_field(_descriptor_with("State", lambda m: None))


# ------------------------------------------------- canonical fast codec

FLAT = [cls for cls in protocol.MESSAGE_TYPES if cls._CANONICAL is not None]


def test_the_flat_messages_have_the_fast_codec() -> None:
    assert FLAT == [State, Command, Clock, Throw]


def _random_flat(cls: type[Message], rng: np.random.Generator) -> Message:
    """A valid message of a flat class: ints anywhere in their range (0 and the bounds often), awkward doubles."""
    names = ["doggy", "plant", "ünï", "a" * 200]

    def integer(low: int, high: int) -> int:
        choice = rng.integers(4)
        return [low, high, int(rng.integers(low, min(high, 2**62)))][min(choice, 2)] if choice < 3 else \
            int(rng.integers(low, min(high, 200) + 1))

    header = Header(robot=str(rng.choice(names)), publisher=str(rng.choice(names)), sequence=integer(0, UINT64_MAX),
                    run_id=integer(0, UINT64_MAX))
    values: dict[str, Any] = {}
    for field in dataclasses.fields(cls):
        kind = field.metadata.get("kind")
        if isinstance(kind, protocol.layout.Integer):
            values[field.name] = integer(kind.low, kind.high)
        elif isinstance(kind, protocol.layout.Floats):
            values[field.name] = rng.standard_normal(kind.shape) * 10.0 ** rng.integers(-300, 300) if rng.integers(2) \
                else rng.permutation(_awkward(rng, kind.shape).ravel()).reshape(kind.shape)
    return cls(header=header, **values)


def _outcome(decode: Callable[[], Message]) -> tuple[str, Any]:
    try:
        message = decode()
    except ProtocolError as error:
        return "error", str(error)
    return "message", (message, message.header, [getattr(message, f.name).tobytes() for f in dataclasses.fields(message)
                                                 if isinstance(getattr(message, f.name), np.ndarray)])


def _same_as_protobuf(cls: type[Message], data: bytes) -> tuple[str, Any]:
    """Decode ``data`` (fast path first) and through protobuf's parser: the same message, bit for bit, or the same error."""
    fast, slow = _outcome(lambda: cls.decode(data)), _outcome(lambda: cls._parsed(data))
    assert fast == slow, data
    return fast


@pytest.mark.parametrize("cls", FLAT)
def test_fast_codec_round_trips_random_messages_as_protobuf_does(cls: type[Message]) -> None:
    rng = np.random.default_rng(11)
    fast_decodes = 0
    for _ in range(400):
        message = _random_flat(cls, rng)
        data = message.encode()
        assert data == message._serialised()  # protobuf's deterministic serialisation, byte for byte
        assert _same_as_protobuf(cls, data)[1][0] == message
        fast_decodes += cls._CANONICAL.decode(cls, data) is not None
    assert fast_decodes > 100  # the fast path does read canonical payloads (only 10-byte varints are left to protobuf)


def _fields(message: Message) -> dict[str, Any]:
    return {f.name: getattr(message, f.name) for f in dataclasses.fields(message) if f.name != "header"}


def _built(build: Callable[..., Message], *args: Any, **fields: Any) -> tuple[str, Any]:
    """What ``build(*args, **fields)`` gives: the message (equal, the same bytes, read-only arrays) or its error."""
    try:
        message = build(*args, **fields)
    except ProtocolError as error:
        return "error", str(error)
    arrays = [value for value in _fields(message).values() if isinstance(value, np.ndarray)]
    assert not any(a.flags.writeable for a in arrays)
    return "message", (message, message.header, message.encode(), [a.tobytes() for a in arrays], [a.shape for a in arrays])


@pytest.mark.parametrize("cls", FLAT)
def test_fast_constructor_builds_the_constructors_message(cls: type[Message]) -> None:
    """``fast`` on a node's own numbers (plain ints, float64 arrays) gives what the constructor gives, bit for
    bit, in copies; on anything else (lists, other dtypes, numpy ints, a wrong shape, a field left to its
    default, a NaN, a bad range) the constructor's message or its error."""
    rng = np.random.default_rng(5)
    as_given = 0
    for _ in range(300):
        message = _random_flat(cls, rng)
        fields = {name: value.copy() if isinstance(value, np.ndarray) else value for name, value in _fields(message).items()}
        arrays = [name for name, value in fields.items() if isinstance(value, np.ndarray)]
        ints = [name for name, value in fields.items() if type(value) is int]
        change = rng.integers(9) if arrays else rng.choice([0, 5, 6, 8])
        name = str(rng.choice(arrays if 1 <= change <= 4 or change == 7 else ints))
        if change == 1:
            fields[name] = fields[name].tolist()
        elif change == 2:
            fields[name] = fields[name].astype(">f8")  # float64, but not the native dtype
        elif change == 3:
            fields[name] = np.append(fields[name], 1.0)
        elif change == 4:
            fields[name] = fields[name].copy()
            fields[name][rng.integers(fields[name].size)] = rng.choice([np.nan, np.inf, -np.inf])
        elif change == 5:
            fields[name] = np.uint64(fields[name])
        elif change == 6:
            fields[name] = -1 if rng.integers(2) else 2**64
        elif change == 7:
            fields[name] = fields[name][::-1]  # a view with negative strides
        elif change == 8 and cls is State:
            del fields["impacts"]  # to its default
        as_given += change == 0
        fast = _built(cls.fast, message.header, **fields)
        assert fast == _built(cls, header=message.header, **fields), (change, name)
        if fast[0] == "message":
            for value in fields.values():
                if isinstance(value, np.ndarray):
                    value[...] = 7.0  # the message holds copies
            assert _built(dataclasses.replace, fast[1][0]) == fast
    assert as_given > 20


def test_fast_header_is_the_constructors_header() -> None:
    assert Header.fast(ROBOT, "plant", 5, 2**64 - 1) == Header(robot=ROBOT, publisher="plant", sequence=5, run_id=2**64 - 1)
    assert Header.fast(ROBOT, "firmware", 0) == Header(robot=ROBOT, publisher="firmware", sequence=0)
    for robot, publisher, sequence, run_id, error in [
        (ROBOT, "a/b", 1, 0, "Header.publisher: 'a/b' contains '/'"),
        ("", "plant", 1, 0, "Header.robot: expected a non-empty name"),
        (ROBOT, "plant", -1, 0, "Header.sequence: expected 0 <= value"),
        (ROBOT, "plant", 1, 2**64, "Header.run_id: expected 0 <= value"),
        (ROBOT, "plant", 1.0, 0, "Header.sequence: expected an integer"),
    ]:
        with pytest.raises(ProtocolError, match=re.escape(error)):
            Header.fast(robot, publisher, sequence, run_id)
    assert Header.fast(ROBOT, "plant", np.uint64(3)).sequence.__class__ is int  # converted, as by the constructor


def _varint(value: int) -> bytes:
    return protocol.messages._varint(value % 2**64)


def _wire_fields(message: Message) -> list[tuple[int, bytes]]:
    """(field number, encoded field) of ``message``'s canonical payload, in order (header last)."""
    raw = type(message)._PB.FromString(message.encode())
    out = []
    for field, value in raw.ListFields():
        single = type(message)._PB()
        getattr(single, field.name).MergeFrom(value) if field.message_type or _is_list(value) else setattr(single, field.name, value)
        out.append((field.number, single.SerializeToString()))
    return out


def _is_list(value: Any) -> bool:
    return hasattr(value, "__len__") and not isinstance(value, (str, bytes))


def _unpacked(number: int, values: np.ndarray) -> bytes:
    return b"".join(_varint(number << 3 | 1) + np.float64(v).tobytes() for v in values.ravel())


def _packed(number: int, values: np.ndarray) -> bytes:
    data = np.ascontiguousarray(values, dtype="<f8").tobytes()
    return _varint(number << 3 | 2) + _varint(len(data)) + data


def _rewrapped(header: bytes, more: bytes) -> bytes:
    """The header field ``header`` (tag, length, body) with ``more`` appended to its body."""
    size, start = protocol.messages._varint_at(header, 1)
    return header[:1] + _varint(size + len(more)) + header[start:] + more


def _variants(message: Message, rng: np.random.Generator) -> list[bytes]:
    """Valid non-canonical encodings of ``message`` and invalid ones, all decodable by protobuf or not."""
    cls = type(message)
    fields = _wire_fields(message)
    numbers = {f.name: f.number for f in cls._PB.DESCRIPTOR.fields}
    arrays = [f.name for f in dataclasses.fields(message) if isinstance(getattr(message, f.name), np.ndarray)]
    ints = [f.name for f in dataclasses.fields(message) if type(getattr(message, f.name)) is int]
    body, header = b"".join(d for n, d in fields if n != 15), dict(fields)[15]
    out = [
        header + body,  # header first
        b"".join(d for _, d in reversed(fields)),
        body + _varint(20 << 3) + b"\x05" + header,  # an unknown varint field
        body + header + _varint(21 << 3 | 2) + b"\x02ab",  # an unknown field after the header: the run-id tail check fails
        body + header + header,  # a duplicate header: merged
        body + _rewrapped(header, b"\x31" + bytes(range(8))),  # the header's run id twice: the last wins
        body + _rewrapped(header, b"\x48\x01"),  # an unknown field in the header
        body[:-1] + header if body else header,  # truncated field
    ]
    for name in ints:  # a default value written explicitly; a duplicate, the last one wins; a non-minimal varint
        number = numbers[name]
        out += [_varint(number << 3) + b"\x00" + body + header, body + _varint(number << 3) + _varint(7) + header,
                _varint(number << 3) + b"\x81\x00" + body + header, _varint(number << 3) + b"\xff" * 9 + b"\x01" + body + header]
    for name in arrays:
        number, value = numbers[name], getattr(message, name)
        rest = b"".join(d for n, d in fields if n not in (numbers[name], 15))
        half = value.size // 2
        out += [
            rest + _unpacked(number, value) + header,  # unpacked, after the others
            rest + _packed(number, value.ravel()[:half]) + _packed(number, value.ravel()[half:]) + header,  # in two chunks
            rest + _packed(number, value) + _packed(number, value) + header,  # twice: concatenated, too many
            rest + _packed(number, value.ravel()[:-1]) + header,  # one short
            rest + _packed(number, np.where(np.arange(value.size) == rng.integers(value.size), math.nan, value.ravel())) + header,
            rest + header,  # missing
        ]
    return out


@pytest.mark.parametrize("cls", FLAT)
def test_fast_decoder_agrees_with_protobuf_on_other_encodings(cls: type[Message]) -> None:
    """Payloads protobuf accepts though ours never write them, and broken ones: the same message or the same error."""
    rng = np.random.default_rng(12)
    kinds = set()
    for _ in range(40):
        message = _random_flat(cls, rng)
        for data in _variants(message, rng):
            kinds.add(_same_as_protobuf(cls, data)[0])
        data = message.encode()
        for length in range(0, len(data), 7):
            _same_as_protobuf(cls, data[:length])
        for position in rng.integers(len(data), size=20):  # a flipped bit anywhere
            _same_as_protobuf(cls, data[:position] + bytes([data[position] ^ 1 << int(rng.integers(8))]) + data[position + 1:])
    assert kinds == {"message", "error"}


def test_fast_decoder_leaves_new_names_to_validation() -> None:
    """A name not seen yet is validated by the protobuf path (which remembers it), with its error if bad."""
    fresh = pb.Clock(tick=3)
    fresh.header.CopyFrom(pb.Header(schema_version=protocol.SCHEMA_VERSION, type=pb.MESSAGE_TYPE_CLOCK,
                                    robot="brand-new-robot", publisher="a b"))
    data = fresh.SerializeToString()
    assert Clock._CANONICAL.decode(Clock, data) is None
    assert _same_as_protobuf(Clock, data) == ("error", "Header.publisher: 'a b' contains ' '; names must be non-empty, "
                                                       "printable and contain no '/', '*', '$', '?', '#' or whitespace")


@pytest.mark.parametrize("message", SAMPLES, ids=IDS)
def test_every_encoder_writes_protobufs_deterministic_bytes(message: Message) -> None:
    """encode() (the fast codec, arrays by hand or protobuf) and the arrays-by-hand path on any message."""
    reference = message._serialised()
    assert message.encode() == reference
    assert message._with_arrays_by_hand() == reference
    if type(message)._CANONICAL is not None:
        assert type(message)._CANONICAL.encode(message) == reference


def test_a_missing_gain_array_and_a_long_horizon_are_protocol_errors() -> None:
    with pytest.raises(ProtocolError, match=r"^GainSchedule\.gains: expected shape \(N, 3, 13\) with N >= 0, got \(\)$"):
        _schedule(gains=None)
    with pytest.raises(ProtocolError, match=r"^GainSchedule\.forecast: expected shape \(3, 12\), got \(\)$"):
        _schedule(forecast=None)
    raw = pb.GainSchedule(id=1, first_tick=MAX_TICK - 3, horizon=MAX_TICK + 1)
    raw.header.CopyFrom(pb.Header(schema_version=protocol.SCHEMA_VERSION, type=pb.MESSAGE_TYPE_GAIN_SCHEDULE, robot=ROBOT,
                                  publisher="x"))
    with pytest.raises(ProtocolError, match=r"^GainSchedule\.horizon: expected 0 <= value <= 3, got 3600001$"):
        GainSchedule.decode(raw.SerializeToString())


# ------------------------------------------------- arrays taken from the payload

BY_HAND = GainSchedule._BY_HAND


def test_the_gain_schedule_alone_takes_its_arrays_from_the_payload() -> None:
    """Every message that writes its arrays by hand reads them by hand; only variable arrays can be (fixed ones
    the engine joins into one buffer from protobuf's fields)."""
    from protocol.messages import _ArraysByHand

    assert [cls for cls in protocol.MESSAGE_TYPES if cls._ARRAYS_BY_HAND] == [GainSchedule]
    assert [cls for cls in protocol.MESSAGE_TYPES if cls._BY_HAND is not None] == [GainSchedule]
    assert _ArraysByHand.fits(GainSchedule._LAYOUT) and _ArraysByHand.fits(BallEstimate._LAYOUT)
    assert not _ArraysByHand.fits(Goal._LAYOUT) and not _ArraysByHand.fits(State._LAYOUT)


def test_the_decoder_by_hand_serves_optional_arrays_too() -> None:
    """BallEstimate's arrays are variable, some absent: a decoder by hand built for it gives protobuf's message
    or error on its samples and their variants (it is not used for BallEstimate, whose arrays are small)."""
    from protocol.messages import _ArraysByHand

    by_hand, rng, taken = _ArraysByHand(BallEstimate._LAYOUT), np.random.default_rng(15), 0
    for message in (m for m in SAMPLES if isinstance(m, BallEstimate)):
        for data in [message.encode()] + _variants(message, rng):
            fast = _outcome(functools.partial(_by_hand_or_parsed, by_hand, BallEstimate, data))
            assert fast == _outcome(functools.partial(BallEstimate._parsed, data)), data
            taken += _taken(data, by_hand, BallEstimate)
    assert taken > 10


def _by_hand_or_parsed(by_hand: Any, cls: type[Message], data: bytes) -> Message:
    """What Message.decode does with a decoder by hand."""
    return by_hand.decode(cls, data) or cls._parsed(data)


def _random_schedule(rng: np.random.Generator, horizon: int) -> GainSchedule:
    """A valid schedule: ints small or at their bounds (10-byte varints), the optional fields there or not."""
    big = bool(rng.integers(2))
    timing = OptimiserTiming(forecast_ms=0.0, linearise_ms=0.0, discretise_ms=0.0, dp_ms=0.0, total_ms=0.0) \
        if rng.integers(2) else OptimiserTiming(**{name: float(rng.uniform(0, 50)) for name in
                                                   ("forecast_ms", "linearise_ms", "discretise_ms", "dp_ms", "total_ms")})
    return GainSchedule(
        header=_header(int(rng.integers(2**62)) if big else 3, run_id=UINT64_MAX if big else 0),
        id=UINT64_MAX if big else int(rng.integers(1, 1000)), first_tick=MAX_TICK - horizon if big else int(rng.integers(100)),
        gains=_awkward(rng, (horizon, 3, 13)), forecast=_awkward(rng, (horizon + 1, 12)),
        goal_id=UINT64_MAX if big else int(rng.integers(2)), timing=timing, ends_at_impact=bool(rng.integers(2)))


@pytest.mark.parametrize("horizon", [0, 1, 2, 50, 300])
def test_gain_schedules_decode_by_hand_as_through_protobuf(horizon: int) -> None:
    """Real schedules, the acknowledgement (N = 0) among them, with and without their optional fields: the
    fast path takes each one and gives protobuf's message, bit for bit."""
    rng = np.random.default_rng(horizon)
    for _ in range(8):
        message = _random_schedule(rng, horizon)
        data = message.encode()
        assert BY_HAND.decode(GainSchedule, data) is not None
        assert _same_as_protobuf(GainSchedule, data)[1][0] == message


def test_gain_schedule_decode_takes_the_fast_path(monkeypatch: pytest.MonkeyPatch) -> None:
    """With protobuf's path gone, a schedule still decodes (a NaN still fails with its error); a payload the
    walk leaves to protobuf gets there."""
    message = _random_schedule(np.random.default_rng(1), 5)
    nan = dataclasses.replace(message, gains=np.zeros((5, 3, 13)))
    poisoned = nan.encode().replace(np.float64(0.0).tobytes(), np.float64(math.nan).tobytes(), 1)
    monkeypatch.setattr(GainSchedule, "_parsed", classmethod(lambda cls, data: pytest.fail("the protobuf path")))
    assert GainSchedule.decode(message.encode()) == message
    with pytest.raises(ProtocolError, match=re.escape("GainSchedule.gains: expected finite values, got nan at index [0, 0, 0]")):
        GainSchedule.decode(poisoned)
    monkeypatch.setattr(GainSchedule, "_parsed", classmethod(lambda cls, data: "protobuf's"))
    assert GainSchedule.decode(message.encode() + _packed(4, np.zeros(39))) == "protobuf's"  # the gains repeated


def test_decoded_arrays_are_aligned_read_only_copies() -> None:
    """The payload's doubles start at an odd offset: a view would be unaligned (another path through numpy
    and BLAS, other rounding). The arrays are copies of their own: changing the payload changes nothing."""
    message = _random_schedule(np.random.default_rng(2), 40)
    data = bytearray(message.encode())
    start = BY_HAND._spans(bytes(data))["gains"][1]
    assert not np.frombuffer(data, "<f8", 40 * 39, start).flags.aligned
    decoded = BY_HAND.decode(GainSchedule, data)
    data[:] = bytes(len(data))
    assert decoded == message
    for array in (decoded.gains, decoded.forecast):
        assert array.dtype == np.float64 and array.flags.c_contiguous and array.flags.aligned
        assert not array.flags.writeable and not array.base.flags.writeable and array.base.flags.owndata
        with pytest.raises(ValueError):
            array[0] = 1.0


def _gain_schedule_variants(message: GainSchedule, rng: np.random.Generator) -> list[bytes]:
    """Besides _variants: what the walk must leave to protobuf (or read as protobuf does) in a schedule."""
    data, gains, forecast = message.encode(), message.gains.ravel(), message.forecast.ravel()
    spans = BY_HAND._spans(data)
    (g_start, g_values, g_end), (f_start, _, f_end) = spans["gains"], spans["forecast"]
    head, between, tail = data[:g_start], data[g_end:f_start], data[f_end:]
    packed_forecast = data[f_start:f_end]
    return [
        head + _packed(4, gains) + _packed(4, gains[:0]) + between + packed_forecast + tail,  # an empty repeat
        head + _packed(4, gains[:0]) + _packed(4, gains) + between + packed_forecast + tail,
        data + _packed(5, forecast),  # the forecast repeated after the header
        head + _unpacked(4, gains[:3]) + _packed(4, gains[3:]) + between + packed_forecast + tail,  # unpacked, then packed
        head + b"\x22" + _varint(len(gains) * 8 + 1) + gains.tobytes() + b"\x00" + between + packed_forecast + tail,  # 8k + 1
        head + b"\x22" + _varint(len(gains) * 8 - 4) + gains.tobytes()[:-4] + between + packed_forecast + tail,  # 8k - 4
        head + b"\xa2\x00" + _varint(len(gains) * 8) + gains.tobytes() + between + packed_forecast + tail,  # a long tag
        head + b"\xa2\x80\x80\x80\x80\x00" + _varint(len(gains) * 8) + gains.tobytes() + between + packed_forecast + tail,  # too long
        head + b"\x22\x80\x80\x80\x80\x00" + between + packed_forecast + tail,  # no gains, their length 0 in 6 bytes
        head + b"\x22" + bytes([len(gains) * 8 & 0x7F | 0x80]) + bytes([len(gains) * 8 >> 7 | 0x80]) + b"\x00" + gains.tobytes()
        + between + packed_forecast + tail,  # a length not in its shortest form
        head + b"\x20\x05" + between + packed_forecast + tail,  # the gains' number as a varint
        head + b"\x25" + bytes(4) + between + packed_forecast + tail,  # ... as a fixed32
        _varint(100 << 3) + b"\x01" + data,  # an unknown field with a two-byte tag
        _varint(100 << 3) + b"\x81\x00" + data,
        b"\x80\x01\x01" + data,  # a two-byte tag of field number 16, varint
        b"\x80\x80\x01\x01" + data,
        _varint(2**29 - 1 << 3 | 5) + bytes(4) + data,  # the highest field number
        _varint(2**29 << 3) + b"\x01" + data,  # above it
        b"\x00\x01" + data,  # field number 0
        _varint(20 << 3 | 3) + _varint(20 << 3 | 4) + data,  # an empty group
        _varint(20 << 3 | 6) + data,  # no wire type
        _varint(20 << 3 | 7) + data,
        _varint(20 << 3 | 1) + bytes(8) + data,
        _varint(20 << 3) + b"\xff" * 9 + b"\x01" + data,  # a 10-byte varint
        _varint(20 << 3) + b"\xff" * 10 + b"\x01" + data,  # an 11-byte one
        _varint(20 << 3) + b"\xff" * 9 + b"\x7f" + data,  # 10 bytes, beyond 64 bits
        _varint(20 << 3 | 2) + b"\xff" * 9 + b"\x01" + data,  # a length beyond the payload
        data + _varint(20 << 3 | 1) + bytes(7),  # the last field a byte short
        data + _varint(20 << 3 | 5),
        data[:g_start] + data[g_values:],  # no tag: the values read as fields
        bytes(rng.permutation(np.frombuffer(data, np.uint8))),  # the bytes shuffled
    ]


def test_gain_schedule_decode_by_hand_agrees_with_protobuf_on_other_encodings() -> None:
    """Payloads protobuf accepts though ours never write them, and broken ones: the same message or the same
    error, whether the fast path reads them or leaves them to protobuf (both happen)."""
    rng = np.random.default_rng(13)
    outcomes = set()
    for horizon in (1, 2, 3, 7):
        for _ in range(4):
            message = _random_schedule(rng, horizon)
            for data in _variants(message, rng) + _gain_schedule_variants(message, rng):
                outcomes.add((_same_as_protobuf(GainSchedule, data)[0], _taken(data)))
    assert outcomes == {("message", True), ("message", False), ("error", True), ("error", False)}


def _taken(data: bytes, by_hand: Any = BY_HAND, cls: type[Message] = GainSchedule) -> bool:
    """Whether the fast path decides ``data`` (a message or a ProtocolError) rather than leave it to protobuf."""
    try:
        return by_hand.decode(cls, data) is not None
    except ProtocolError:
        return True


def test_gain_schedule_decode_by_hand_agrees_with_protobuf_on_truncations_and_mutations() -> None:
    """Every prefix of a small schedule, and a few thousand seeded changes of bytes (a random byte, a flipped
    bit, a byte inserted or deleted) anywhere: the same message or the same error."""
    rng = np.random.default_rng(14)
    message = _random_schedule(rng, 2)
    data = message.encode()
    for length in range(len(data) + 1):
        _same_as_protobuf(GainSchedule, data[:length])
    outcomes = set()
    for _ in range(3000):
        message = _random_schedule(rng, int(rng.integers(4)))
        data = bytearray(message.encode())
        for _ in range(int(rng.integers(1, 4))):
            position, change = int(rng.integers(len(data))), rng.integers(4)
            if change == 0:
                data[position] = int(rng.integers(256))
            elif change == 1:
                data[position] ^= 1 << int(rng.integers(8))
            elif change == 2:
                data.insert(position, int(rng.integers(256)))
            else:
                del data[position]
        outcomes.add((_same_as_protobuf(GainSchedule, bytes(data))[0], _taken(bytes(data))))
    assert outcomes == {("message", True), ("error", True), ("error", False)}
