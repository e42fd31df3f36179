"""SIGTERM/SIGINT stop a node where it waits (nodes.bus.stop): never between taking a sequence number and
putting the message, never between taking an event and handling it."""

from __future__ import annotations

import os
import signal
import threading
import time

import pytest

from nodes.bus import stop
from nodes.bus.node import NodeHealth, StopRequested, status_message
from nodes.bus.transport import BusConfig, MemoryBus, ZenohTransport
from nodes.run.supervise import free_port


@pytest.fixture
def stop_handler():
    """This process's stop handler for the test; pytest's handlers and no pending stop afterwards."""
    previous = {s: signal.getsignal(s) for s in stop.STOP_SIGNALS}
    stop.install_stop_handler()
    yield
    stop.install_stop_handler()  # forgets a stop the test left pending
    for s, handler in previous.items():
        signal.signal(s, handler)


def signal_self(signum: int = signal.SIGTERM) -> None:
    os.kill(os.getpid(), signum)
    time.sleep(0)  # a call: Python runs the handler by now


def test_a_signal_while_a_status_is_built_neither_loses_it_nor_stops_before_the_next_wait(stop_handler):
    bus = MemoryBus()
    node, listener = bus.endpoint("firmware"), bus.endpoint("recorder", subscribe=("status",))
    health = NodeHealth("firmware")

    def status(stopping: bool):
        header = node.header("status")  # the sequence number is taken here ...
        if stopping:
            signal_self()  # ... and the stop comes before the message is put
        return "status", status_message(health, header, 0)

    node.publish(*status(stopping=True))
    node.publish(*status(stopping=False))  # the node's work goes on until it waits
    with pytest.raises(StopRequested, match="SIGTERM"):
        node.receive(0.05)
    assert [event.message.header.sequence for event in iter(lambda: listener.receive(0), None)] == [0, 1]
    assert node.receive(0) is None  # raised once: a drain after the stop may wait again


def test_a_receive_blocked_on_an_empty_inbox_ends_at_once_on_a_signal(stop_handler):
    port = free_port()
    transport = ZenohTransport(BusConfig(robot="doggy", listen=(f"tcp/127.0.0.1:{port}",), connect=()), "firmware",
                               subscribe=("command",))
    try:
        timer = threading.Timer(0.2, os.kill, (os.getpid(), signal.SIGTERM))
        start = time.monotonic()
        timer.start()
        with pytest.raises(StopRequested):
            transport.receive(10.0)
        waited = time.monotonic() - start
        timer.join()
        assert waited < 3.0, f"receive woke {waited:.2f} s after it began (the signal came at 0.2 s; it waits 10 s)"
        assert transport.receive(0) is None  # the wake marker, if still there, is no event
    finally:
        transport.close()


def test_a_stop_inside_deferred_stop_is_raised_once_at_its_end(stop_handler):
    bus = MemoryBus()
    node = bus.endpoint("recorder")
    done = []
    with pytest.raises(StopRequested, match="SIGINT"):
        with stop.deferred_stop():
            signal_self(signal.SIGINT)
            signal_self(signal.SIGTERM)  # a second signal inside the block is held too
            assert node.receive(0) is None  # no stop point raises inside
            stop.sleep(0)
            done.append(True)
    assert done == [True]
    stop.check()  # raised once


def test_a_second_signal_outside_a_stop_point_raises_at_once(stop_handler):
    signal_self()
    ran_on = True  # the first only noted the stop
    with pytest.raises(StopRequested):
        signal_self(signal.SIGINT)
    assert ran_on


def test_sleep_is_a_stop_point(stop_handler):
    timer = threading.Timer(0.2, os.kill, (os.getpid(), signal.SIGTERM))
    start = time.monotonic()
    timer.start()
    with pytest.raises(StopRequested):
        stop.sleep(10.0)
    timer.join()
    assert time.monotonic() - start < 3.0
    signal_self()
    with pytest.raises(StopRequested):  # a stop requested before the sleep
        stop.sleep(10.0)
