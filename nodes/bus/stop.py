"""Clean shutdown: SIGTERM/SIGINT end a node's loop where it waits, never half-way through its work.

A Python signal handler runs in the main thread between two bytecodes, wherever that thread is. Had it
raised there, a stop could fall between taking a message's sequence number and putting the message (a
gap in the sequence a recording then shows as a loss), or between taking an event off the inbox and
handling it. So the handler only notes the stop; :class:`StopRequested` is raised at a *stop point*:

- on entry to ``Transport.receive`` (:func:`check`), and when a receive that is waiting is woken by the
  stop (the handler calls the functions :func:`wake_on_stop` registered: a ZenohTransport puts a
  marker into its inbox, which a blocked ``get`` returns at once);
- in :func:`sleep`, where nothing is half-done;
- at the end of a :func:`deferred_stop` block (inside one, no stop point raises).

A second signal before the first was raised raises at once, wherever the main thread is (except in a
deferred_stop block): a user whose node is stuck outside any stop point (a long warm-up, say) can still
stop it with a second Ctrl-C. A stop is raised once; code that handles it may wait again.
"""

from __future__ import annotations

import signal
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager

__all__ = ["STOP_SIGNALS", "StopRequested", "check", "deferred_stop", "install_stop_handler", "sleep", "wake_on_stop"]

STOP_SIGNALS = (signal.SIGTERM, signal.SIGINT)


class StopRequested(Exception):
    """SIGTERM or SIGINT: finish cleanly (Status STOPPED, session closed)."""


class _Stop:
    """The main thread's view of a requested stop (one per process; only the main thread runs handlers)."""

    def __init__(self) -> None:
        self.signal: str | None = None  # the first stop signal's name, once one came
        self.held = 0  # depth of deferred_stop blocks
        self.sleeping = False  # in sleep(): raising there loses nothing
        self.wakers: list[Callable[[], None]] = []

    def handle(self, signum: int, frame) -> None:  # noqa: ARG002
        name = signal.Signals(signum).name
        if not self.held and (self.signal is not None or self.sleeping):
            self.signal = name
            self.deliver()
        first = self.signal is None
        self.signal = self.signal or name
        if first and not self.held:
            for wake in list(self.wakers):
                wake()

    def check(self) -> None:
        if self.signal is not None and not self.held:
            self.deliver()

    def deliver(self) -> None:
        """Raise the requested stop, once: code that handles it may wait again (drain, say) without raising."""
        name, self.signal = self.signal, None
        raise StopRequested(name)


_stop = _Stop()


def install_stop_handler() -> None:
    """Make SIGTERM and SIGINT request a stop (see the module docstring); forgets an earlier request."""
    _stop.signal = None
    for s in STOP_SIGNALS:
        signal.signal(s, _stop.handle)


def check() -> None:
    """A stop point: raise StopRequested if a stop was requested (and no deferred_stop block holds it)."""
    _stop.check()


def sleep(seconds: float) -> None:
    """``time.sleep``, as a stop point: a stop requested before or during it raises StopRequested."""
    _stop.check()
    _stop.sleeping = True
    try:
        time.sleep(seconds)
    finally:
        _stop.sleeping = False


def wake_on_stop(wake: Callable[[], None]) -> Callable[[], None]:
    """Call ``wake()`` from the signal handler when a stop is requested (it must be safe there, like
    ``queue.SimpleQueue.put``); returns the function that unregisters it."""
    _stop.wakers.append(wake)
    return lambda: _stop.wakers.remove(wake) if wake in _stop.wakers else None


@contextmanager
def deferred_stop() -> Iterator[None]:
    """No stop point raises inside the block; a stop requested before or during it raises at its end.

    Where a node's work spans a wait and what follows it (the recorder takes from its own inbox, then
    writes: raised between the two, a message would be lost; raised inside the MCAP writer, a chunk
    would be cut in half), the whole is one block.
    """
    _stop.held += 1
    try:
        yield
    finally:
        _stop.held -= 1
    _stop.check()
