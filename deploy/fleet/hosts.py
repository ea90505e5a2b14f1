"""The host inventory of a multi-host fleet (``scdmpc launch --hosts FILE``), docs/deploy.md.

::

    [lab]                       # the machine that runs scdmpc launch, the lab and its router
    address = "10.0.0.1"        # the router listens on tcp/<address>:<port>; agents connect there
    port = 7447                 # optional; 0 or absent: any free port

    [hosts.node1]               # one table per compute node
    address = "10.0.0.11"       # where the node is (shown in the summary; the firewall must let it reach the lab)
    prefix = "ssh lab@10.0.0.11"   # how a process is started there (a real lab), or
                                    # "ip netns exec node1" (a network namespace, the tests)
    python = "/opt/scdmpc/.venv/bin/python"   # optional; default: the launcher's interpreter
    agents = [0, 1]             # vehicle ids, or ["central"] for the CMPC process

Agents that no host names run on the lab's machine. Each process gets its run spec and credential on
standard input (nothing is copied to the node, no secret is on a command line), and its output
comes back through the prefix into ``DIR/logs/``.
"""

from __future__ import annotations

import ipaddress
import shlex
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from common.errors import ConfigError
from common.nodes import Node, controller_nodes

LAB_HOST = "lab"


@dataclass(frozen=True)
class Host:
    """A machine that runs controller processes; ``prefix`` is the command that starts one there."""

    name: str
    address: str
    prefix: tuple[str, ...] = ()
    python: str | None = None
    nodes: tuple[Node, ...] = ()


@dataclass(frozen=True)
class Inventory:
    lab_address: str
    lab_port: int
    hosts: tuple[Host, ...]

    def host_of(self, node: Node) -> Host | None:
        """The host ``node`` runs on, or None: the lab's machine."""
        return next((h for h in self.hosts if node in h.nodes), None)

    def placement(self) -> dict[str, str]:
        """Host name by node name (the run spec's ``hosts``), for every placed node."""
        return {node.name: h.name for h in self.hosts for node in h.nodes}


def _address(value: Any, where: str) -> str:
    try:
        return str(ipaddress.ip_address(value))
    except (ValueError, TypeError):
        raise ConfigError(f"{where}: expected an IP address, got {value!r}") from None


def _node(value: Any, where: str, nodes: list[Node]) -> Node:
    node = Node.parse(str(value)) if isinstance(value, (int, str)) and not isinstance(value, bool) else None
    if node is None or node not in nodes:
        names = f"0..{len(nodes) - 1}" if nodes and nodes[0].is_agent else "\"central\""
        raise ConfigError(f"{where}: {value!r} is not a controller of this run (expected {names})")
    return node


def load_inventory(path: Path, controller: str, n_vehicles: int) -> Inventory:
    """Read and check a host inventory for a run of ``controller`` with ``n_vehicles`` (one-line errors)."""
    try:
        data = tomllib.loads(Path(path).read_text(encoding="utf-8"))
    except OSError as exc:
        raise ConfigError(f"--hosts {path}: {exc.strerror}") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"--hosts {path}: not TOML: {exc}") from None
    unknown = set(data) - {"lab", "hosts"}
    if unknown:
        raise ConfigError(f"--hosts {path}: unknown table(s) {', '.join(sorted(unknown))}; expected [lab] and [hosts.NAME]")
    lab = data.get("lab")
    if not isinstance(lab, dict) or "address" not in lab:
        raise ConfigError(f"--hosts {path}: expected a [lab] table with the address the router listens on")
    lab_address = _address(lab["address"], f"--hosts {path}: lab.address")
    port = lab.get("port", 0)
    if isinstance(port, bool) or not isinstance(port, int) or not 0 <= port <= 65535:
        raise ConfigError(f"--hosts {path}: lab.port: expected a TCP port 0..65535, got {port!r}")
    nodes = controller_nodes(controller, n_vehicles)
    hosts: list[Host] = []
    placed: dict[Node, str] = {}
    tables = data.get("hosts", {})
    if not isinstance(tables, dict):
        raise ConfigError(f"--hosts {path}: hosts: expected tables [hosts.NAME]")
    for name, h in tables.items():
        where = f"--hosts {path}: hosts.{name}"
        if name == LAB_HOST:
            raise ConfigError(f"{where}: the name {LAB_HOST!r} is the lab's machine; choose another")
        if not isinstance(h, dict):
            raise ConfigError(f"{where}: expected a table")
        extra = set(h) - {"address", "prefix", "python", "agents"}
        if extra:
            raise ConfigError(f"{where}: unknown key(s) {', '.join(sorted(extra))}; expected address, prefix, python, agents")
        prefix = h.get("prefix", "")
        if isinstance(prefix, str):
            prefix = shlex.split(prefix)
        if not isinstance(prefix, list) or not all(isinstance(p, str) and p for p in prefix):
            raise ConfigError(f"{where}.prefix: expected a command (a string or a list of strings)")
        python = h.get("python")
        if python is not None and (not isinstance(python, str) or not python):
            raise ConfigError(f"{where}.python: expected the path of a Python interpreter")
        agents = h.get("agents", [])
        if not isinstance(agents, list):
            raise ConfigError(f"{where}.agents: expected a list of vehicle ids")
        host_nodes = []
        for a in agents:
            node = _node(a, f"{where}.agents", nodes)
            if node in placed:
                raise ConfigError(f"{where}.agents: {node.name} is also placed on {placed[node]}")
            placed[node] = name
            host_nodes.append(node)
        hosts.append(Host(name, _address(h.get("address"), f"{where}.address"), tuple(prefix), python, tuple(host_nodes)))
    return Inventory(lab_address, port, tuple(hosts))
