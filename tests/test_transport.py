"""The Zenoh transport's gates, on real loopback sessions, and the gate rule itself."""

from __future__ import annotations

import dataclasses
import time

import numpy as np
import pytest

from nodes.bus.node import NodeHealth, unheard_peers_gate
from nodes.bus.transport import BusConfig, Received, Rejected, ZenohTransport, gate_refuses
from nodes.run.supervise import free_port
from protocol import messages as msg
from protocol import tloc_pb2 as pb


def _state(tick: int, x0: float = 0.0) -> msg.State:
    x = np.zeros(12)
    x[0] = x0
    return msg.State(header=msg.Header(robot="gated", publisher="plant", sequence=tick), tick=tick,
                     sim_time_ns=tick * 1_000_000, x=x, bat_position=np.zeros(3), bat_velocity=np.zeros(3))


def _wrong_version(tick: int) -> bytes:
    m = pb.State(tick=tick)
    m.header.schema_version, m.header.type = msg.SCHEMA_VERSION + 1, pb.MESSAGE_TYPE_STATE
    return m.SerializeToString()


def _nan_state(tick: int) -> bytes:
    m = pb.State.FromString(_state(tick).encode())
    m.x[0] = float("nan")
    return m.SerializeToString()


def due(m) -> bool:
    return m.tick % 50 == 0


def test_gate_drops_only_well_formed_messages_it_does_not_want():
    assert gate_refuses("state", _state(7).encode(), due)
    assert not gate_refuses("state", _state(50).encode(), due)
    assert not gate_refuses("state", b"\x00\xffgarbage", due)  # does not parse: the loop rejects it
    assert not gate_refuses("state", _wrong_version(7), due)  # not our version: the loop rejects it
    assert not gate_refuses("state", msg.Clock(header=_state(0).header, tick=7, sim_time_ns=0).encode(), due)  # not a State
    # A NaN in a message this node never reads is not its business (the firmware, which reads every state, rejects it).
    assert gate_refuses("state", _nan_state(7), due)
    assert not gate_refuses("state", _nan_state(50), due)


def _status(node: str) -> bytes:
    return msg.Status(header=msg.Header(robot="gated", publisher=node, sequence=0), node=node, state=msg.NodeState.RUNNING,
                      counters={"ticks": 5}, last_error="", sim_time_ns=0).encode()


def test_the_unheard_peers_gate_wants_a_peers_status_until_it_is_heard_and_never_its_own():
    health = NodeHealth("plant")
    gate = unheard_peers_gate(health)
    assert not gate_refuses("status", _status("firmware"), gate)
    assert gate_refuses("status", _status("plant"), gate)
    assert health.hear(msg.Status.decode(_status("firmware")))
    assert gate_refuses("status", _status("firmware"), gate)
    assert not gate_refuses("status", _status("optimiser"), gate)
    assert not gate_refuses("status", b"\x00\xffgarbage", gate)  # the loop rejects it, and counts it


def test_parse_ours_checks_version_and_type():
    assert msg.State.parse_ours(_state(3).encode()).tick == 3
    assert msg.State.parse_ours(_wrong_version(3)) is None
    assert msg.Command.parse_ours(_state(3).encode()) is None
    assert msg.State.parse_ours(b"\xff\xff\xff") is None
    assert msg.State.parse_ours(b"") is None  # parses, but has no header


def _collect(transport: ZenohTransport, count: int, timeout_s: float = 10.0) -> list:
    events, deadline = [], time.monotonic() + timeout_s
    while len(events) < count and time.monotonic() < deadline:
        event = transport.receive(0.05)
        if event is not None:
            events.append(event)
    return events


def test_a_gated_subscriber_on_a_real_session_is_woken_only_by_what_it_wants():
    port = free_port()
    config = BusConfig(robot="gated", listen=(f"tcp/127.0.0.1:{port}",))
    receiver = ZenohTransport(config, "optimiser", subscribe=("state",), gates={"state": due})
    sender = ZenohTransport(BusConfig(robot="gated", listen=(), connect=(f"tcp/127.0.0.1:{port}",)), "plant")
    try:
        deadline = time.monotonic() + 10
        while not receiver.counters.get("gated.state") and time.monotonic() < deadline:  # until the sessions have met
            sender.publish("state", _state(1))
            time.sleep(0.05)
        while receiver.receive(0.2) is not None:
            pass
        before = receiver.counters["gated.state"]
        for tick in range(100, 201):
            sender.publish("state", _state(tick))
        for payload in (b"\x00\xffgarbage", _wrong_version(101), _nan_state(150)):
            sender.session.put("tloc/gated/state", payload)
        events = _collect(receiver, 6)
        received = [e.message.tick for e in events if isinstance(e, Received)]
        rejected = [e for e in events if isinstance(e, Rejected)]
        assert received == [100, 150, 200]
        assert len(rejected) == 3 and any("schema_version" in e.error for e in rejected)
        assert any("finite" in e.error for e in rejected)
        assert receiver.counters["gated.state"] - before == 98  # the other 98 states never reached the loop
    finally:
        sender.close()
        receiver.close()


def test_a_deferred_topic_waits_outside_the_inbox_until_the_node_asks_for_it():
    port = free_port()
    receiver = ZenohTransport(BusConfig(robot="gated", listen=(f"tcp/127.0.0.1:{port}",)), "firmware",
                              subscribe=("state", "clock"), defer=("clock",))
    sender = ZenohTransport(BusConfig(robot="gated", listen=(), connect=(f"tcp/127.0.0.1:{port}",)), "plant")
    clock = msg.Clock(header=msg.Header(robot="gated", publisher="goal", sequence=0), tick=7, sim_time_ns=0)
    try:
        deadline = time.monotonic() + 10
        while receiver.receive(0.05) is None and time.monotonic() < deadline:  # until the sessions have met
            sender.publish("state", _state(1))
        while receiver.receive(0.2) is not None:
            pass
        sender.publish("clock", clock)
        sender.publish("state", _state(2))
        events = _collect(receiver, 2, timeout_s=1.0)
        assert [e.message.tick for e in events] == [2]  # the clock never reached the inbox
        later, deadline = [], time.monotonic() + 5
        while not later and time.monotonic() < deadline:
            later = receiver.deferred()
        assert [type(e.message) for e in later] == [msg.Clock] and later[0].message.tick == 7
        assert receiver.deferred() == []
    finally:
        sender.close()
        receiver.close()


def test_a_client_reaches_the_run_through_the_peer_it_connects_to_and_links_to_no_other():
    """A tool joining a running stack as a client (nodes.disturb) talks to every node through the peer it
    connects to, and no other node opens a link to it; a peer joining the same way is linked to by all of them
    (gossip), each link a handshake in a running node's process."""
    a_port, b_port = free_port(), free_port()
    a = ZenohTransport(BusConfig(robot="joins", listen=(f"tcp/127.0.0.1:{a_port}",)), "launch")
    b = ZenohTransport(BusConfig(robot="joins", listen=(f"tcp/127.0.0.1:{b_port}",), connect=(f"tcp/127.0.0.1:{a_port}",)),
                       "plant", subscribe=("disturbance",))
    joining = BusConfig(robot="joins", connect=(f"tcp/127.0.0.1:{a_port}",))
    client = ZenohTransport(dataclasses.replace(joining, client=True), "disturb", subscribe=("status",))
    peer = ZenohTransport(joining, "viewer")
    disturbance = msg.Disturbance(header=client.header("disturbance"), torque=np.array([1.0, 0, 0]), start_ns=0, end_ns=None)
    try:
        got, deadline = [], time.monotonic() + 10
        while not got and time.monotonic() < deadline:
            client.publish("disturbance", disturbance)
            got = [e for e in _collect(b, 1, timeout_s=0.1) if isinstance(e, Received)]
        assert got and got[0].message.torque.tolist() == [1.0, 0, 0]  # through a
        b.publish("status", msg.Status(header=b.header("status"), node="plant", state=msg.NodeState.RUNNING,
                                       counters={}, last_error="", sim_time_ns=0))
        assert [e.message.node for e in _collect(client, 1, timeout_s=5) if isinstance(e, Received)] == ["plant"]
        deadline = time.monotonic() + 5
        while peer.session.info.zid() not in b.session.info.peers_zid() and time.monotonic() < deadline:
            time.sleep(0.05)
        assert peer.session.info.zid() in b.session.info.peers_zid()  # gossip linked b to the joining peer ...
        assert client.session.info.zid() not in b.session.info.peers_zid()  # ... but not to the client
        assert list(client.session.info.peers_zid()) == [a.session.info.zid()]  # its one link
    finally:
        for t in (peer, client, b, a):
            t.close()


def test_deferred_topics_are_subscribed_and_ungated():
    config = BusConfig(robot="gated", listen=(f"tcp/127.0.0.1:{free_port()}",))
    with pytest.raises(ValueError, match="defer: expected ungated subscribed topics"):
        ZenohTransport(config, "x", subscribe=("goal",), defer=("gains",))
    with pytest.raises(ValueError, match="defer: expected ungated subscribed topics"):
        ZenohTransport(config, "x", subscribe=("state",), gates={"state": due}, defer=("state",))


def test_publishers_of_the_publish_topics_are_declared_before_the_first_message():
    """A declaration at the first put made every peer update its routes on the tick's path (realtime tick 0
    was missed so); with ``publish`` the publisher exists, matched by a subscriber, before anything is put."""
    port = free_port()
    listener = ZenohTransport(BusConfig(robot="early", listen=(f"tcp/127.0.0.1:{port}",)), "plant", subscribe=("command",))
    firmware = ZenohTransport(BusConfig(robot="early", listen=(), connect=(f"tcp/127.0.0.1:{port}",)), "firmware",
                              publish=("command", "status"))
    try:
        assert set(firmware._publishers) == {"command", "status"} and firmware.published == {}
        deadline = time.monotonic() + 10
        while not firmware._publishers["command"].matching_status.matching and time.monotonic() < deadline:
            time.sleep(0.01)
        assert firmware._publishers["command"].matching_status.matching
        assert not firmware._publishers["status"].matching_status.matching  # nobody subscribes to it here
    finally:
        firmware.close()
        listener.close()
    with pytest.raises(ValueError, match="publish: expected topics from"):
        ZenohTransport(BusConfig(robot="early", listen=(f"tcp/127.0.0.1:{free_port()}",)), "x", publish=("nope",))


def test_gates_only_for_subscribed_topics():
    with pytest.raises(ValueError, match="gates: expected gates only for subscribed topics"):
        ZenohTransport(BusConfig(robot="gated", listen=(f"tcp/127.0.0.1:{free_port()}",)), "x", subscribe=("goal",),
                       gates={"state": due})


def test_shared_memory_transport_is_off_unless_a_config_file_says(tmp_path):
    """Zenoh's shared-memory pool, made on first use, cost the first two gain schedules 6-16 ms each."""
    key = "transport/shared_memory/transport_optimization/enabled"
    assert BusConfig().zenoh_config().get_json(key) == "false"
    own = tmp_path / "zenoh.json5"
    own.write_text('{ transport: { shared_memory: { transport_optimization: { enabled: true } } } }')
    assert BusConfig(config_file=own).zenoh_config().get_json(key) == "true"


def test_liveliness_of_another_run_is_no_peer():
    """A node of another run on the same robot name that comes and goes (a second stack's firmware exiting) is
    neither PeerAlive nor PeerLost to this run's nodes; a watcher without a run sees both."""
    from nodes.bus.transport import PeerAlive, PeerLost, alive_key

    port = free_port()
    ours = ZenohTransport(BusConfig(robot="alive", listen=(f"tcp/127.0.0.1:{port}",), run_id=5), "plant", watch=True)
    tool = ZenohTransport(BusConfig(robot="alive", listen=(), connect=(f"tcp/127.0.0.1:{port}",)), "tool", watch=True)
    other = ZenohTransport(BusConfig(robot="alive", listen=(), connect=(f"tcp/127.0.0.1:{port}",)), "x")
    try:
        time.sleep(0.5)
        token = other.session.liveliness().declare_token(alive_key("alive", "firmware", 6))
        time.sleep(0.5)
        token.undeclare()
        token = other.session.liveliness().declare_token(alive_key("alive", "firmware", 5))
        time.sleep(0.5)
        token.undeclare()
        seen = [e for e in _collect(ours, 2, timeout_s=3) if isinstance(e, (PeerAlive, PeerLost))]
        assert seen == [PeerAlive("firmware"), PeerLost("firmware")], seen  # run 5's only
        seen = [e for e in _collect(tool, 5, timeout_s=3) if isinstance(e, (PeerAlive, PeerLost)) and e.node == "firmware"]
        assert seen == [PeerAlive("firmware"), PeerLost("firmware")] * 2, seen
    finally:
        for t in (other, tool, ours):
            t.close()


def test_each_topic_inbox_is_bounded_and_a_full_one_does_not_block_the_others():
    """A flood on one topic (this run's, so not dropped as foreign) fills that topic's share of the inbox only:
    what comes on beyond INBOX_LIMIT is dropped and counted, other topics still get in, and taking from the
    inbox makes room again."""
    from nodes.bus.transport import INBOX_LIMIT, MemoryBus

    bus = MemoryBus(robot="gated")
    node = bus.endpoint("firmware", ("state", "gains"))
    state = msg.State(header=msg.Header(robot="gated", publisher="plant", sequence=0, run_id=bus.run_id), tick=1,
                      sim_time_ns=1_000_000, x=np.zeros(12), bat_position=np.zeros(3), bat_velocity=np.zeros(3)).encode()
    for _ in range(INBOX_LIMIT + 5):
        bus.inject("state", state)
    bus.inject("gains", b"\x07" + msg.header_tail(bus.run_id))
    assert node.counters == {"overflow.state": 5} and len(node.inbox) == INBOX_LIMIT + 1
    assert isinstance(node.receive(0), Received)
    bus.inject("state", state)  # room for one again
    assert node.counters == {"overflow.state": 5} and len(node.inbox) == INBOX_LIMIT + 1
    assert sum(isinstance(e, Rejected) for e in iter(lambda: node.receive(0), None)) == 1  # the gains junk, rejected
