"""One event of the simulated time line and what a controller did with it (in-memory types, not messages).

The modelled timing (``sim.timing = "modelled"``) puts every message and every controller's computation on one
simulated clock (:class:`lab_sim.timeline.Timeline`). Each time a controller has something to handle, the time
line hands it an :class:`Activation`; the controller's shell runs it through
:func:`agent.controller.activate` and hands back the :class:`Part` s it produced, which the time line charges
and sends. In-process both sides are in one process; in the fleet the lab holds the time line and each agent
process runs its own activations (the wire forms are :class:`common.messages.ActivationEvent` and
:class:`common.messages.ActivationPart`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from common.messages import AgentMetrics, Command, PlanMessage
from common.nodes import Node

KINDS = ("state", "plan", "tick")


def answer_deadline_ns(period_ns: int, deadline_fraction: float, sent_ns: int, recv_ns: int) -> int:
    """When the answer to a state list sent at ``sent_ns`` and received at ``recv_ns`` must leave: the
    fraction of the period after the send, less the delay the state list took (the command goes back on
    the same link, assumed as slow), so that it still reaches the vehicle in its period."""
    sent = sent_ns if sent_ns <= recv_ns else recv_ns
    return sent + int(period_ns * deadline_fraction) - (recv_ns - sent)


@dataclass(frozen=True)
class Activation:
    """What controller ``node`` handles at simulated time ``start_ns``: ``kind`` "state" (``payload``: the encoded
    state list; ``deadline_ns``: when its answer must leave, None without deadlines), "plan" (``payload``: a
    neighbour's encoded message) or "tick" (the deadline of step ``step`` has come); a state list's ``step`` is its
    step."""

    node: Node
    kind: str
    start_ns: int
    payload: bytes = b""
    deadline_ns: int | None = None
    step: int = -1


@dataclass
class Answer:
    """A step's commands and metrics as a controller's shell sent them: the lab's form of a
    :class:`~agent.controller.StepResult` (what :class:`Part` needs of it)."""

    commands: tuple[Command, ...]
    metrics: AgentMetrics


@dataclass
class Part:
    """What one part of an activation produced (a state list that ends the step under way has two: the end of the
    old step, then the new one), each charged one activation of compute time.

    messages: the protocol messages it sends; effort: the controller's ``solver_effort`` after it; result: the
    step's :class:`~agent.controller.StepResult` (or anything with its ``commands`` and ``metrics``) once decided,
    None before; begins_step: the step this part began (its state list's), or None."""

    messages: list[PlanMessage]
    effort: float
    result: Any = None
    begins_step: int | None = None
