"""The one module that builds Zenoh key expressions (DESIGN.md §4, Key expressions).

Every key starts with the run prefix ``scdmpc/<run_id>``. Agents subscribe to their own keys and
to the per-link keys of their *current* neighbours only, never to a wildcard over all agents.

=====================================  =========================================================
key                                    what
=====================================  =========================================================
``P/wifi/<i>/state``                   lab -> agent i: step trigger + state list (WiFi link i)
``P/agent/<i>/command``                agent i -> lab: command for vehicle i (WiFi link i)
``P/agent/<i>/plan``                   agent i egress: protocol messages, to the fabric
``P/eth/<q>/<i>``                      fabric -> agent i: agent q's messages (Ethernet link q->i)
``P/agent/<i>/metrics``                agent i -> lab: per-step metrics
``P/agent/<i>/startup``                agent i -> launcher: solvers built so far, while it starts (JSON)
``P/timeline/<i>/event``               lab -> agent i, modelled timing: an event of the simulated time line
``P/agent/<i>/part``                   agent i -> lab, modelled timing: what an event made it do
``P/alive/agent/<i>``, ``P/alive/lab``  liveliness tokens (``<i>``: a vehicle id or ``central``)
``P/lab/control``                      launcher -> lab: start / stop
``P/lab/netem``                        netem tool -> lab: change link settings (JSON)
``P/lab/progress``                     lab -> launcher: progress (JSON)
``P/lab/truth``                        recorder only: ground-truth vehicle states (the state list with the true states)
``P/lab/step``                         lab -> recorder, viewers: the lab's record of each step (StepRecord)
``<prefix>/replay/control``            replay tool: pause / resume / toggle / stop
=====================================  =========================================================

Nodes are :class:`common.nodes.Node` values; an ``int`` stands for the agent of that vehicle.
"""

from __future__ import annotations

import re

from common.nodes import LAB, Node

_RUN_ID = re.compile(r"^[A-Za-z0-9_\-]{1,64}$")


def replay_control(prefix: str) -> str:
    """The control key of a replay publishing under ``prefix`` (the run's prefix or ``--prefix``)."""
    return f"{prefix}/replay/control"


def _seg(node: Node | int) -> str:
    return node.name if isinstance(node, Node) else str(Node.agent(node).vehicle)


class Keys:
    """Key expressions of one run."""

    def __init__(self, run_id: str):
        if not _RUN_ID.match(run_id):
            raise ValueError(f"run id {run_id!r}: expected 1-64 letters, digits, '-' or '_'")
        self.run_id = run_id
        self.prefix = f"scdmpc/{run_id}"

    def state(self, node: Node | int) -> str:
        return f"{self.prefix}/wifi/{_seg(node)}/state"

    def command(self, vehicle: int) -> str:
        return f"{self.prefix}/agent/{_seg(vehicle)}/command"

    def all_commands(self) -> str:
        return f"{self.prefix}/agent/*/command"

    def egress(self, node: Node | int) -> str:
        return f"{self.prefix}/agent/{_seg(node)}/plan"

    def all_egress(self) -> str:
        return f"{self.prefix}/agent/*/plan"

    def link(self, src: Node | int, dst: Node | int) -> str:
        return f"{self.prefix}/eth/{_seg(src)}/{_seg(dst)}"

    def all_links(self) -> str:
        return f"{self.prefix}/eth/*/*"

    def metrics(self, node: Node | int) -> str:
        return f"{self.prefix}/agent/{_seg(node)}/metrics"

    def all_metrics(self) -> str:
        return f"{self.prefix}/agent/*/metrics"

    def event(self, node: Node | int) -> str:
        return f"{self.prefix}/timeline/{_seg(node)}/event"

    def all_events(self) -> str:
        return f"{self.prefix}/timeline/*/event"

    def part(self, node: Node | int) -> str:
        return f"{self.prefix}/agent/{_seg(node)}/part"

    def all_parts(self) -> str:
        return f"{self.prefix}/agent/*/part"

    def startup(self, node: Node | int) -> str:
        return f"{self.prefix}/agent/{_seg(node)}/startup"

    def all_startup(self) -> str:
        return f"{self.prefix}/agent/*/startup"

    def agent_alive(self, node: Node | int) -> str:
        return f"{self.prefix}/alive/agent/{_seg(node)}"

    def all_agents_alive(self) -> str:
        return f"{self.prefix}/alive/agent/*"

    def all_alive(self) -> str:
        return f"{self.prefix}/alive/**"

    def lab_alive(self) -> str:
        return f"{self.prefix}/alive/lab"

    def control(self) -> str:
        return f"{self.prefix}/lab/control"

    def netem(self) -> str:
        return f"{self.prefix}/lab/netem"

    def progress(self) -> str:
        return f"{self.prefix}/lab/progress"

    def truth(self) -> str:
        return f"{self.prefix}/lab/truth"

    def step_record(self) -> str:
        return f"{self.prefix}/lab/step"

    def node_of(self, key: str) -> Node | None:
        """The node in ``P/agent/<node>/...`` or ``P/alive/agent/<node>`` (an agent or the central one)."""
        rest = key[len(self.prefix) + 1:] if key.startswith(self.prefix + "/") else ""
        parts = rest.split("/")
        name = None
        if len(parts) >= 2 and parts[0] == "agent":
            name = parts[1]
        elif len(parts) == 3 and parts[:2] == ["alive", "agent"]:
            name = parts[2]
        node = Node.parse(name) if name is not None else None
        return node if node != LAB else None

    def agent_of(self, key: str) -> int | None:
        """The vehicle id of the agent in ``P/agent/<i>/...`` or ``P/alive/agent/<i>`` keys, else None."""
        node = self.node_of(key)
        return node.vehicle if node is not None and node.is_agent else None

    def link_ends(self, key: str) -> tuple[int, int] | None:
        """(src, dst) vehicle ids of a ``P/eth/<src>/<dst>`` key, else None."""
        rest = key[len(self.prefix) + 1:] if key.startswith(self.prefix + "/") else ""
        parts = rest.split("/")
        if len(parts) == 3 and parts[0] == "eth" and parts[1].isdigit() and parts[2].isdigit():
            return int(parts[1]), int(parts[2])
        return None
