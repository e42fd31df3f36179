"""Several hosts: a node left out of launch joins with only --connect; one node per role; addresses others reach.

The loopback tests run anywhere. The two-host test builds two network
namespaces joined by a veth pair (root and ``ip netns`` needed, skipped
otherwise), with addresses 10.200.X.1 and .2 that exist only inside them.
"""

from __future__ import annotations

import contextlib
import os
import random
import shutil
import subprocess
import sys
import tempfile
import time
import uuid
from collections.abc import Iterator
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import pytest

from nodes.bus import addresses
from nodes.bus.transport import BusConfig, PeerAlive, ZenohTransport, alive_key
from nodes.logs.mcap_file import RecordingFile
from nodes.run.scenarios import ScriptedDisturbance, scenario
from nodes.run.supervise import free_port

from memory_stack import MemoryStack
from stack import ROOT, env, kill_pid, launched, processes

pytestmark = pytest.mark.timeout(400)

COMMAND = r"python -m nodes\.(\w+) --connect (\S+)"


def _node(argv: list[str], prefix: tuple[str, ...] = ()) -> subprocess.Popen:
    """One node process (``python -m`` argv, after ``prefix``); the caller stops it by PID."""
    return subprocess.Popen([*prefix, sys.executable, "-m", *argv], cwd=ROOT, env=env(), stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, start_new_session=True)


def started(*argvs: list[str], prefix: tuple[str, ...] = ()):
    """Node processes (``python -m`` each argv, after ``prefix``), killed by PID on the way out."""
    return processes(*([sys.executable, "-m", *argv] for argv in argvs), prefix=prefix)


def _assert_equals_node_logic(result: dict, sc) -> None:
    """Every goal's state is the one the node logic computes in one process (MemoryStack), to the bit."""
    reference = MemoryStack(sc).run()
    assert [g["tick"] for g in result["goals"]] == sc.goal_ticks()
    for goal in result["goals"]:
        np.testing.assert_array_equal(goal["final_state"], reference.states_at[goal["tick"]])


# ------------------------------------------------------------------ addresses

def test_the_endpoint_for_other_hosts_is_each_interface_address_never_0000(monkeypatch):
    monkeypatch.setattr(addresses, "host_addresses", lambda: ["10.1.2.3", "192.168.7.9"])
    assert addresses.reachable_endpoints(("tcp/0.0.0.0:7447",)) == ["tcp/10.1.2.3:7447", "tcp/192.168.7.9:7447"]
    assert addresses.reachable_endpoints(("tcp/10.1.2.3:7447",)) == ["tcp/10.1.2.3:7447"]
    assert addresses.beyond_loopback(("tcp/0.0.0.0:7447",)) == ("tcp/10.1.2.3:0", "tcp/192.168.7.9:0")
    assert addresses.beyond_loopback(("tcp/127.0.0.1:7447",)) == ()
    # A Unix socket is on this host whatever its path: never handed to other hosts.
    assert addresses.beyond_loopback(("unixsock-stream//tmp/x:1.sock", "tcp/127.0.0.1:7447")) == ()
    assert addresses.reachable_endpoints(("unixsock-stream//tmp/x.sock", "tcp/10.1.2.3:7447")) == ["tcp/10.1.2.3:7447"]


def test_a_run_on_one_host_gets_a_private_socket_directory_unless_no_socket_path_fits(monkeypatch, tmp_path):
    directory = addresses.local_socket_dir()
    try:
        assert directory.is_dir() and directory.stat().st_mode & 0o777 == 0o700
        assert addresses.unix_endpoint(directory, "optimiser") == f"unixsock-stream/{directory}/optimiser.sock"
        with pytest.raises(ValueError, match="at most 9 characters"):
            addresses.unix_endpoint(directory, "optimiser2")
    finally:
        directory.rmdir()
    deep = tmp_path / ("d" * 100)  # a socket's address holds 104 bytes at most (macOS; 108 on Linux)
    deep.mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(deep))
    assert addresses.local_socket_dir() is None and list(deep.iterdir()) == []
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path / "gone"))  # no such directory: TCP, no traceback
    assert addresses.local_socket_dir() is None


def _socket_inodes(pid: int) -> set[int]:
    out = set()
    for fd in Path(f"/proc/{pid}/fd").iterdir():
        with contextlib.suppress(FileNotFoundError):  # closed meanwhile
            if (link := os.readlink(fd)).startswith("socket:["):
                out.add(int(link[8:-1]))
    return out


def _connected_unix_inodes() -> set[int]:
    rows = [line.split() for line in Path("/proc/net/unix").read_text().splitlines()[1:]]
    return {int(row[6]) for row in rows if row[5] == "03"}  # St 03: connected


def _tcp_inodes() -> set[int]:
    return {int(line.split()[9]) for table in ("/proc/net/tcp", "/proc/net/tcp6") if Path(table).exists()
            for line in Path(table).read_text().splitlines()[1:]}


@pytest.mark.skipif(not Path("/proc/net/unix").exists(), reason="reads Linux's socket tables")
def test_a_run_on_one_host_links_its_nodes_by_unix_sockets_alone_and_removes_them_after(tmp_path):
    # Lockstep: the wiring is the same in either mode, and a realtime stack would need the REALTIME group.
    with launched(tmp_path, "--scenario", "batting", "--no-record") as run:
        sockets = Path(run.wait_for_line(r"the nodes link by Unix sockets in (\S+)")[1])
        pids = run.pids()
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:  # until plant and firmware each hold links to launch and each other
            if all(len(_socket_inodes(pids[n]) & _connected_unix_inodes()) >= 2 for n in ("plant", "firmware")):
                break
            time.sleep(0.05)
        else:
            pytest.fail(f"plant and firmware never held two Unix links each:\n{run.output}")
        assert {"launch.sock", "plant.sock", "firmware.sock"} <= {p.name for p in sockets.iterdir()}
        for node in ("plant", "firmware"):
            assert not _socket_inodes(pids[node]) & _tcp_inodes(), f"{node} holds a TCP socket"
        assert run.wait() == 0, run.output
    assert not sockets.exists()


def test_a_node_listens_where_the_hosts_it_connects_to_reach_it():
    assert addresses.default_listen(()) == ("tcp/127.0.0.1:0",)
    assert addresses.default_listen(("tcp/127.0.0.1:7447", "tcp/localhost:1")) == ("tcp/127.0.0.1:0",)
    # A UDP socket's connect only picks the route; nothing is sent. Loopback stays loopback.
    assert addresses.local_address_towards("127.0.0.1", 9) == "127.0.0.1"
    with pytest.raises(ValueError, match="expected PROTOCOL/HOST:PORT"):
        addresses.split_endpoint("10.0.0.1")


# ------------------------------------------------------------ one host, by hand

def test_a_node_left_out_joins_with_only_the_printed_command(tmp_path):
    """launch --without optimiser prints the command; run as printed, the optimiser fetches the configuration
    from the bus and the lockstep run equals the node logic to the bit."""
    with launched(tmp_path, "--scenario", "c", "--without", "optimiser", "--no-record") as run:
        role, endpoint = run.wait_for_line(COMMAND).groups()
        assert (role, endpoint) == ("optimiser", run.endpoint)
        assert "waiting for the optimiser to join" in run.output
        with started(["nodes.optimiser", "--connect", endpoint]) as (optimiser,):
            assert run.wait() == 0, run.output
            out, _ = optimiser.communicate(timeout=30)  # it ends with the run: launch's liveliness token goes
            assert optimiser.returncode == 0, out
        r = run.result()["c"]
    assert "optimiser joined" in run.output and "stopped:" in out
    assert r["nodes"]["optimiser"]["state"] == "STOPPED"  # its last Status reached launch
    assert r["nodes"]["optimiser"]["counters"]["updates"] == 6 and r["completed"]
    _assert_equals_node_logic(r, scenario("c"))


def test_a_second_node_of_a_role_refuses_and_a_second_token_fails_the_run(tmp_path):
    with launched(tmp_path, "--scenario", "a", "--without", "goal", "--no-record") as run:
        run.wait_for_line(r"waiting for the goal to join")
        tester = ZenohTransport(BusConfig(robot=run.robot, listen=(f"tcp/127.0.0.1:{free_port()}",),
                                          connect=(run.endpoint,), run_id=run.run_id), "tester", watch=True)
        try:
            deadline = time.monotonic() + 120
            while time.monotonic() < deadline and tester.receive(0.1) != PeerAlive("optimiser"):
                pass  # until launch's optimiser is ready
            # The node itself: its role's token is there, so it never starts.
            with started(["nodes.optimiser", "--connect", run.endpoint]) as (second,):
                out, _ = second.communicate(timeout=120)
            assert second.returncode == 2, out
            assert f"the optimiser of robot {run.robot!r} is already on the bus" in out
            # launch: two tokens of one role (a node that came up at the same moment) fail the run at once.
            token = tester.session.liveliness().declare_token(alive_key(run.robot, "firmware", run.run_id, "elsewhere-1"))
            code = run.wait(timeout=60)
            token.undeclare()
        finally:
            tester.close()
    assert code == 1, run.output
    assert f"two or more firmware nodes of robot {run.robot!r} on the bus" in run.output
    assert "elsewhere-1" in run.output and "one firmware per run" in run.output


# ----------------------------------------------------------------- two hosts

@dataclass
class Hosts:
    """Two network namespaces, A and B, joined by a veth pair."""

    a: str
    b: str
    address_a: str
    address_b: str
    processes: list[subprocess.Popen] = field(default_factory=list)

    def run(self, host: str) -> tuple[str, ...]:
        return ("ip", "netns", "exec", host)


def _ip(*args: str) -> None:
    subprocess.run(["ip", *args], check=True, capture_output=True, text=True, timeout=30)


@pytest.fixture
def two_hosts() -> Iterator[Hosts]:
    if os.geteuid() != 0:
        pytest.skip("two network namespaces need root")
    if shutil.which("ip") is None:
        pytest.skip("two network namespaces need iproute2's ip (apt-get install -y iproute2)")
    tag, x = uuid.uuid4().hex[:6], random.randint(1, 254)
    hosts = Hosts(f"tloc-a-{tag}", f"tloc-b-{tag}", f"10.200.{x}.1", f"10.200.{x}.2")
    made: list[str] = []
    try:
        for name in (hosts.a, hosts.b):
            try:
                _ip("netns", "add", name)
            except subprocess.CalledProcessError as error:
                pytest.skip(f"ip netns add failed here: {error.stderr.strip()}")
            made.append(name)
        veth_a, veth_b = f"tva{tag}", f"tvb{tag}"
        _ip("link", "add", veth_a, "type", "veth", "peer", "name", veth_b)
        for name, veth, address in ((hosts.a, veth_a, hosts.address_a), (hosts.b, veth_b, hosts.address_b)):
            _ip("link", "set", veth, "netns", name)
            _ip("-n", name, "addr", "add", f"{address}/24", "dev", veth)
            _ip("-n", name, "link", "set", veth, "up")
            _ip("-n", name, "link", "set", "lo", "up")
        yield hosts
    finally:
        for p in hosts.processes:
            if p.poll() is None:
                kill_pid(p.pid)
        for name in made:  # deleting a namespace deletes its end of the veth pair, and so the pair
            subprocess.run(["ip", "netns", "del", name], capture_output=True, timeout=30)


def test_the_optimiser_on_another_host_joins_with_only_connect(tmp_path, two_hosts):
    """launch in A (listening on every interface, without the optimiser), the optimiser in B with only the
    printed --connect, a disturbance from B: acknowledged, and the lockstep run equals the node logic to the bit."""
    h = two_hosts
    port = 7447
    with launched(tmp_path, "--scenario", "batting", "--listen", f"tcp/0.0.0.0:{port}", "--without", "optimiser",
                  prefix=h.run(h.a)) as run:
        role, endpoint = run.wait_for_line(COMMAND).groups()
        assert (role, endpoint) == ("optimiser", f"tcp/{h.address_a}:{port}")  # A's address, never 0.0.0.0
        assert f"bus endpoint tcp/{h.address_a}:{port}" in run.output
        # The plant waits for the run to start; a disturbance from B reaches it (B listens where A reaches it).
        disturb = subprocess.run([*h.run(h.b), sys.executable, "-m", "nodes.disturb", "--torque", "5", "0", "1",
                                  "--at", "3.0", "--until", "3.05", "--robot", run.robot, "--connect", endpoint],
                                 cwd=ROOT, env=env(), capture_output=True, text=True, timeout=120)
        assert disturb.returncode == 0 and "acknowledged" in disturb.stderr, disturb.stderr
        optimiser = _node(["nodes.optimiser", "--connect", endpoint], h.run(h.b))
        h.processes.append(optimiser)
        assert run.wait() == 0, run.output
        r = run.result()["batting"]
        assert optimiser.wait(timeout=30) == 0  # it ended with the run
    assert r["completed"] and r["nodes"]["plant"]["counters"]["disturbances_received"] == 1
    assert r["nodes"]["optimiser"]["counters"]["updates"] == 72
    disturbed = replace(scenario("batting"), disturbances=(ScriptedDisturbance((5.0, 0.0, 1.0), 3.0, 3.05),))
    _assert_equals_node_logic(r, disturbed)
    # The recorder in A heard the optimiser in B (it listens where B reaches it): every schedule is in the file.
    recorded = [m for m in RecordingFile(r["recording"]).messages() if m.key == f"tloc/{run.robot}/gains"]
    assert len(recorded) == r["nodes"]["optimiser"]["counters"]["schedules"] > 72
    Path(r["recording"]).unlink()
