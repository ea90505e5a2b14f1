"""Node identity: who sends and receives in a run (an agent of vehicle i, the central controller, the lab).

One type instead of sentinels: :class:`Node` is what keys, link names, the lab's bookkeeping and
the controllers use. On the wire (message ``sender`` fields, MCAP metadata) a node keeps its
historical form, so old logs stay readable: :attr:`Node.wire` is the vehicle id for an agent,
``-1`` for the central controller and ``"lab"`` for the lab; :meth:`Node.from_wire` reads it back.
:attr:`Node.name` is the key segment (``"3"``, ``"central"``, ``"lab"``); :attr:`Node.path` the
``src``/``dst`` label of a recorded channel (``"agent/3"``, ``"central"``, ``"lab"``).
"""

from __future__ import annotations

import enum
from dataclasses import dataclass


class NodeKind(enum.Enum):
    AGENT = "agent"
    CENTRAL = "central"
    LAB = "lab"


@dataclass(frozen=True, order=True)
class Node:
    """A node of a run; create with :meth:`agent`, or use :data:`CENTRAL` and :data:`LAB`."""

    kind: NodeKind
    vehicle: int = -1  # the vehicle id of an agent; -1 for the others

    def __post_init__(self) -> None:
        if (self.kind is NodeKind.AGENT) != (self.vehicle >= 0):
            raise ValueError(f"{self.kind.value} node with vehicle {self.vehicle}")

    @staticmethod
    def agent(i: int) -> Node:
        return Node(NodeKind.AGENT, int(i))

    @property
    def is_agent(self) -> bool:
        return self.kind is NodeKind.AGENT

    @property
    def name(self) -> str:
        """The key segment: the vehicle id of an agent, else ``central`` / ``lab``."""
        return str(self.vehicle) if self.is_agent else self.kind.value

    @property
    def path(self) -> str:
        """The ``src``/``dst`` label in the log: ``agent/<i>``, ``central``, ``lab``."""
        return f"agent/{self.vehicle}" if self.is_agent else self.kind.value

    @property
    def wire(self) -> int | str:
        """The ``sender`` value in messages: the vehicle id, -1 for the central controller, ``"lab"``."""
        if self.is_agent:
            return self.vehicle
        return -1 if self.kind is NodeKind.CENTRAL else "lab"

    @staticmethod
    def from_wire(value: int | str) -> Node:
        """The node of a message's ``sender``; raises ValueError for anything else."""
        if value == "lab":
            return LAB
        if isinstance(value, bool) or not isinstance(value, int) or value < -1:
            raise ValueError(f"sender {value!r}: expected a vehicle id, -1 (central) or 'lab'")
        return CENTRAL if value == -1 else Node.agent(value)

    @staticmethod
    def parse(name: str) -> Node | None:
        """The node of a key segment (``"3"``, ``"central"``, ``"lab"``), or None."""
        if name.isdigit():
            return Node.agent(int(name))
        return {"central": CENTRAL, "lab": LAB}.get(name)

    def __str__(self) -> str:
        return self.path


CENTRAL = Node(NodeKind.CENTRAL)
LAB = Node(NodeKind.LAB)


def controller_nodes(controller: str, n_vehicles: int) -> list[Node]:
    """The controller nodes of a run: the central one for ``cmpc``, one agent per vehicle for ``scdmpc``."""
    return [CENTRAL] if controller == "cmpc" else [Node.agent(i) for i in range(n_vehicles)]
