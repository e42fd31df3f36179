"""launch's command line checked before anything starts: every user mistake is one sentence (exit code 2).

A run that starts on a bad argument fails late and far from its cause: an
unwritable ``--json`` after the whole run, a port in use as a Zenoh traceback
in a child's log, a latency no goal can be planned with as 118 rejected goals
and a timeout of the goal node two minutes later. :func:`check` finds each of
them at once; ``launch.parse_args`` turns its ValueError into the usage error.
"""

from __future__ import annotations

import argparse
import math
import os
import socket
import tempfile
from pathlib import Path

from nodes.bus.transport import check_endpoint, check_zenoh_config
from nodes.run.scenarios import Scenario
from protocol import keys

__all__ = ["check", "writable_directory", "writable_file", "port_free"]


def check(args: argparse.Namespace, sc: Scenario) -> None:
    """ValueError (its message names the option) for the first argument launch cannot run with."""
    keys.validate_name(args.robot, "--robot")
    if not 0 <= args.port <= 65535:
        raise ValueError(f"--port: expected 0 (a free one) to 65535, got {args.port}")
    for option, endpoints, listen in (("--listen", args.listen, True), ("--connect", args.connect, False)):
        for endpoint in endpoints or ():
            try:
                check_endpoint(endpoint, listen=listen)
            except ValueError as error:
                raise ValueError(f"{option}: {error}") from None
    if args.zenoh_config is not None:
        try:
            check_zenoh_config(args.zenoh_config)
        except ValueError as error:
            raise ValueError(f"--zenoh-config: {error}") from None
    for option in ("start_timeout_s", "run_timeout_s"):
        value = getattr(args, option)
        if not (math.isfinite(value) and value > 0):
            raise ValueError(f"--{option.replace('_', '-')}: expected a positive number of seconds, got {value}")
    _check_latency(sc.latency_ms, sc)  # resolved: the file's, an option's or the mode's default
    for host, port in _tcp_listeners(args):
        port_free(host, port, "--port" if args.listen is None else "--listen")
    writable_directory(args.recordings, "--recordings")
    if args.run_dir is not None:
        writable_directory(args.run_dir, "--run-dir")
    if args.json is not None:
        writable_file(args.json, "--json")


def _check_latency(latency_ms: int, sc: Scenario) -> None:
    """A schedule built from the state at tick k applies from k + D: a goal at or before D can never be planned."""
    if latency_ms < 0:
        raise ValueError(f"--latency-ms: expected >= 0, got {latency_ms}")
    latency_ticks = latency_ms * 1e-3 / sc.params.timing.firmware_period_s
    first = min(sc.goal_ticks())
    if latency_ticks >= first:
        raise ValueError(f"--latency-ms: expected less than the earliest goal's T = {first * sc.params.timing.firmware_period_s * 1e3:.0f} "
                         f"ms of scenario {sc.name} (the first schedule applies only from t = latency), got {latency_ms}")


def _tcp_listeners(args: argparse.Namespace) -> list[tuple[str, int]]:
    """(host, port) of every TCP endpoint launch itself will listen on with a fixed port."""
    if args.listen is None:
        return [("127.0.0.1", args.port)] if args.port else []
    out = []
    for endpoint in args.listen:
        proto, _, address = endpoint.partition("/")
        host, _, port = address.partition("?")[0].partition("#")[0].rpartition(":")
        if proto == "tcp" and int(port):
            out.append((host.strip("[]"), int(port)))
    return out


def port_free(host: str, port: int, option: str) -> None:
    """ValueError unless a TCP listener could bind ``host:port`` now (SO_REUSEADDR, as Zenoh binds: only a
    live listener counts, not a closed connection in TIME_WAIT)."""
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    with socket.socket(family, socket.SOCK_STREAM) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind((host, port))
        except OSError as error:
            raise ValueError(f"{option}: cannot listen on {host}:{port}: {error.strerror or error}") from None


def writable_directory(path: Path, option: str) -> None:
    """Create ``path`` if needed and prove it takes a file (permission bits say nothing to root; a
    read-only mount and a file in the way do)."""
    try:
        path.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryFile(dir=path):
            pass
    except OSError as error:
        what = "a file, not a directory" if path.is_file() else error.strerror or str(error)
        raise ValueError(f"{option}: expected a writable directory, got {str(path)!r}: {what}") from None


def writable_file(path: Path, option: str) -> None:
    """Prove ``path`` can be written at the end of the run: open it for appending (an existing file is
    left as it is; one this made is removed again)."""
    existed = path.exists()
    try:
        if path.is_dir():
            raise IsADirectoryError(21, "a directory")
        path.parent.mkdir(parents=True, exist_ok=True)
        with path.open("a"):
            pass
    except OSError as error:
        raise ValueError(f"{option}: expected a writable file, got {str(path)!r}: {error.strerror or error}") from None
    if not existed:
        os.unlink(path)
