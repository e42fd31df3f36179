"""Addresses that work across hosts: where a node listens, and which endpoint to give a remote node.

Zenoh peers complete their mesh by gossip: each peer tells the others the
locators it listens on, and they connect there. A peer that listens on
127.0.0.1 hands remote peers an address they cannot reach, so every peer of
a run that spans hosts listens on an address of an interface the other hosts
reach. ``0.0.0.0`` is not such an address to hand out: it is expanded here
into the host's interface addresses.

A run on one host links its processes by Unix-domain sockets rather than
loopback TCP: the bare round trip is shorter (154 against 164 µs on one
CPU), and loopback TCP stalled a realtime run's firmware for 40–44 ms in
about one run in six (docs/performance.md).
"""

from __future__ import annotations

import fcntl
import ipaddress
import os
import socket
import struct
import tempfile
from pathlib import Path

__all__ = ["LOOPBACK_LISTEN", "split_endpoint", "is_loopback", "host_addresses", "local_address_towards",
           "default_listen", "reachable_endpoints", "beyond_loopback", "is_unix", "local_socket_dir",
           "unix_endpoint"]

LOOPBACK_LISTEN = "tcp/127.0.0.1:0"
_SIOCGIFADDR = 0x8915
UNIX_PREFIX = "unixsock-stream/"
_SUN_PATH = 104  # bytes of a Unix socket's address, its terminating NUL included: 108 on Linux, 104 on macOS
_LONGEST_SOCKET = len("/optimiser.sock")  # the longest name a run's process gives its socket


def split_endpoint(endpoint: str) -> tuple[str, str, int]:
    """``tcp/10.0.0.1:7447`` -> ("tcp", "10.0.0.1", 7447); ValueError naming the endpoint otherwise."""
    try:
        protocol, rest = endpoint.split("/", 1)
        host, port = rest.rsplit(":", 1)
        return protocol, host.strip("[]"), int(port.split("#", 1)[0])
    except ValueError:
        raise ValueError(f"endpoint {endpoint!r}: expected PROTOCOL/HOST:PORT, e.g. tcp/192.168.1.5:7447") from None


def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def host_addresses() -> list[str]:
    """This host's IPv4 interface addresses, loopback excluded, in interface order (Linux)."""
    out = []
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        for _, name in socket.if_nameindex():
            try:
                packed = fcntl.ioctl(s.fileno(), _SIOCGIFADDR, struct.pack("256s", name.encode()[:15]))
            except OSError:  # no IPv4 address on this interface
                continue
            address = socket.inet_ntoa(packed[20:24])
            if not is_loopback(address) and address not in out:
                out.append(address)
    return out


def local_address_towards(host: str, port: int) -> str:
    """The address of the interface this host would use to reach ``host``: a UDP socket's connect picks the
    route and sends nothing."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.connect((host, port))
        return s.getsockname()[0]


def default_listen(connect: tuple[str, ...]) -> tuple[str, ...]:
    """Where a node listens when not told: loopback if all it connects to is on this host, else (any free
    port) on the interfaces that reach the hosts it connects to, so that their peers can reach it back."""
    hosts = [split_endpoint(e)[1:] for e in connect]
    remote = [(h, p) for h, p in hosts if not is_loopback(h)]
    if not remote:
        return (LOOPBACK_LISTEN,)
    return tuple(dict.fromkeys(f"tcp/{local_address_towards(h, p)}:0" for h, p in remote))


def is_unix(endpoint: str) -> bool:
    """A Unix-domain socket endpoint (``unixsock-stream/<path>``): on this host, whatever its path."""
    return endpoint.startswith(UNIX_PREFIX)


def local_socket_dir() -> Path | None:
    """A new private directory (mode 0700) for the sockets of a run's processes on this host, or None where
    there can be none: not POSIX, no writable temporary directory, or its path too long for a socket's address."""
    if os.name != "posix":
        return None
    try:
        directory = Path(tempfile.mkdtemp(prefix="tloc-"))
    except OSError:
        return None
    if len(os.fsencode(directory)) + _LONGEST_SOCKET >= _SUN_PATH:
        directory.rmdir()
        return None
    return directory


def unix_endpoint(directory: Path, name: str) -> str:
    """Where process ``name`` listens in ``directory`` (from ``local_socket_dir``)."""
    if len(name) + len("/.sock") > _LONGEST_SOCKET:
        raise ValueError(f"socket name {name!r}: expected at most {_LONGEST_SOCKET - len('/.sock')} characters")
    return f"{UNIX_PREFIX}{directory / name}.sock"


def _expand(endpoint: str, port: int | None = None) -> list[str]:
    """An endpoint with its unspecified host (0.0.0.0) replaced by each interface address."""
    protocol, host, own_port = split_endpoint(endpoint)
    port = own_port if port is None else port
    hosts = (host_addresses() or ["127.0.0.1"]) if host == "0.0.0.0" else [host]
    return [f"{protocol}/{h}:{port}" for h in hosts]


def reachable_endpoints(listen: tuple[str, ...]) -> list[str]:
    """The endpoints a node on another host can connect to, for what launch listens on (0.0.0.0: every
    interface address)."""
    return list(dict.fromkeys(e for endpoint in listen if not is_unix(endpoint) for e in _expand(endpoint)))


def beyond_loopback(listen: tuple[str, ...]) -> tuple[str, ...]:
    """For what launch listens on, where its children listen too (any free port) so that peers on other hosts
    reach them: the non-loopback interfaces among ``listen`` (0.0.0.0: every one); () if launch listens on
    loopback only."""
    remote = [e for e in listen if not is_unix(e) and not is_loopback(split_endpoint(e)[1])]
    return tuple(dict.fromkeys(e for endpoint in remote for e in _expand(endpoint, 0)))
