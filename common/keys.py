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
``P/alive/agent/<i>``, ``P/alive/lab``  liveliness tokens
``P/lab/control``                      launcher -> lab: start / stop
``P/lab/netem``                        netem tool -> lab: change link settings (JSON)
``P/lab/progress``                     lab -> launcher: progress (JSON)
``P/lab/truth``                        recorder only: ground-truth vehicle states
``P/lab/step``                         recorder only: the lab's record of each step (StepRecord)
=====================================  =========================================================
"""

from __future__ import annotations

import re

_RUN_ID = re.compile(r"^[A-Za-z0-9_\-]{1,64}$")


class Keys:
    """Key expressions of one run."""

    def __init__(self, run_id: str):
        if not _RUN_ID.match(run_id):
            raise ValueError(f"run id {run_id!r}: expected 1-64 letters, digits, '-' or '_'")
        self.run_id = run_id
        self.prefix = f"scdmpc/{run_id}"

    def state(self, i: int | str) -> str:
        return f"{self.prefix}/wifi/{i}/state"

    def command(self, i: int) -> str:
        return f"{self.prefix}/agent/{i}/command"

    def all_commands(self) -> str:
        return f"{self.prefix}/agent/*/command"

    def egress(self, i: int) -> str:
        return f"{self.prefix}/agent/{i}/plan"

    def all_egress(self) -> str:
        return f"{self.prefix}/agent/*/plan"

    def link(self, src: int, dst: int) -> str:
        return f"{self.prefix}/eth/{src}/{dst}"

    def metrics(self, i: int | str) -> str:
        return f"{self.prefix}/agent/{i}/metrics"

    def all_metrics(self) -> str:
        return f"{self.prefix}/agent/*/metrics"

    def agent_alive(self, i: int | str) -> str:
        return f"{self.prefix}/alive/agent/{i}"

    def all_agents_alive(self) -> str:
        return f"{self.prefix}/alive/agent/*"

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

    def node_of(self, key: str) -> str | None:
        """The node name in ``P/agent/<node>/...`` or ``P/alive/agent/<node>`` (an id or ``central``)."""
        rest = key[len(self.prefix) + 1:] if key.startswith(self.prefix + "/") else ""
        parts = rest.split("/")
        if len(parts) >= 2 and parts[0] == "agent":
            return parts[1]
        if len(parts) == 3 and parts[:2] == ["alive", "agent"]:
            return parts[2]
        return None

    def agent_of(self, key: str) -> int | None:
        """The agent id in ``P/agent/<i>/...`` or ``P/alive/agent/<i>`` keys, else None."""
        node = self.node_of(key)
        return int(node) if node is not None and node.isdigit() else None

    def link_ends(self, key: str) -> tuple[int, int] | None:
        """(src, dst) of a ``P/eth/<src>/<dst>`` key, else None."""
        rest = key[len(self.prefix) + 1:] if key.startswith(self.prefix + "/") else ""
        parts = rest.split("/")
        if len(parts) == 3 and parts[0] == "eth" and parts[1].isdigit() and parts[2].isdigit():
            return int(parts[1]), int(parts[2])
        return None
