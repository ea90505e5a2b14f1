"""Test hosts as Linux network namespaces: a lab host with a bridge and compute hosts on veth links to it.

Addresses are from 10.213.0.0/24, inside the namespaces only (the machine's own namespace gets no
address and no route). Everything is removed on every exit path: the processes left in the
namespaces are killed, the namespaces deleted (which deletes their links). Needs root; where the
machine does not allow namespaces, :func:`require_namespaces` skips with the reason.
"""

from __future__ import annotations

import contextlib
import os
import secrets
import signal
import subprocess
from collections.abc import Iterator
from dataclasses import dataclass

import pytest

SUBNET = "10.213.0"


def _ip(*args: str) -> None:
    subprocess.run(["ip", *args], check=True, capture_output=True, text=True, timeout=10)


def require_namespaces() -> None:
    """Skip the test, saying why, where network namespaces cannot be made."""
    probe = f"scdmpc-probe-{secrets.token_hex(3)}"
    try:
        _ip("netns", "add", probe)
    except FileNotFoundError:
        pytest.skip("multi-host tests need iproute2 (the ip command)")
    except subprocess.CalledProcessError as exc:
        pytest.skip(f"multi-host tests need network namespaces (root): ip netns add: {exc.stderr.strip()}")
    _ip("netns", "del", probe)


@dataclass(frozen=True)
class LabNetwork:
    lab: str  # the lab host's namespace
    lab_address: str
    hosts: tuple[str, ...]  # compute hosts' namespaces
    addresses: tuple[str, ...]
    lab_ends: tuple[str, ...]  # each host's link, its end in the lab namespace

    def exec_prefix(self, ns: str) -> list[str]:
        return ["ip", "netns", "exec", ns]

    def link_down(self, host: int) -> None:
        """Cut host ``host``'s link (no reset reaches anyone: the lab must notice by the lease)."""
        _ip("-n", self.lab, "link", "set", self.lab_ends[host], "down")


def _kill_inside(ns: str) -> None:
    with contextlib.suppress(subprocess.SubprocessError, OSError):
        pids = subprocess.run(["ip", "netns", "pids", ns], capture_output=True, text=True, timeout=10).stdout.split()
        for pid in pids:
            with contextlib.suppress(ProcessLookupError, ValueError):
                os.kill(int(pid), signal.SIGKILL)


def leftover_pids(net: LabNetwork) -> list[int]:
    """Processes still running in the test's namespaces."""
    out = []
    for ns in (net.lab, *net.hosts):
        text = subprocess.run(["ip", "netns", "pids", ns], capture_output=True, text=True, timeout=10).stdout
        out += [int(p) for p in text.split()]
    return out


@contextlib.contextmanager
def lab_network(n_hosts: int) -> Iterator[LabNetwork]:
    """A lab namespace (bridge at 10.213.0.1) and ``n_hosts`` hosts (10.213.0.11, .12, ...) on veth links."""
    require_namespaces()
    tag = secrets.token_hex(3)
    lab = f"scdmpc-{tag}-lab"
    hosts = tuple(f"scdmpc-{tag}-h{i + 1}" for i in range(n_hosts))
    made: list[str] = []
    try:
        for ns in (lab, *hosts):
            _ip("netns", "add", ns)
            made.append(ns)
            _ip("-n", ns, "link", "set", "lo", "up")
        _ip("-n", lab, "link", "add", "br0", "type", "bridge")
        _ip("-n", lab, "addr", "add", f"{SUBNET}.1/24", "dev", "br0")
        _ip("-n", lab, "link", "set", "br0", "up")
        ends, addresses = [], []
        for i, ns in enumerate(hosts):
            lab_end, host_end = f"v{tag}l{i}", f"v{tag}h{i}"
            _ip("link", "add", lab_end, "netns", lab, "type", "veth", "peer", "name", host_end, "netns", ns)
            _ip("-n", lab, "link", "set", lab_end, "master", "br0")
            _ip("-n", lab, "link", "set", lab_end, "up")
            address = f"{SUBNET}.{11 + i}"
            _ip("-n", ns, "addr", "add", f"{address}/24", "dev", host_end)
            _ip("-n", ns, "link", "set", host_end, "up")
            ends.append(lab_end)
            addresses.append(address)
        yield LabNetwork(lab, f"{SUBNET}.1", hosts, tuple(addresses), tuple(ends))
    finally:
        for ns in made:
            _kill_inside(ns)
        for ns in made:
            with contextlib.suppress(subprocess.SubprocessError):
                _ip("netns", "del", ns)
