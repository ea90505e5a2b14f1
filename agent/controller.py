"""The one controller interface that every driver uses, and the factory that builds either controller.

A controller is a pure message-in/message-out object (no transport, clock or file):

* :meth:`Controller.begin_step` takes the lab's state list (and the wall-clock deadline, if any)
  and returns the protocol messages to send;
* :meth:`Controller.receive` buffers a neighbour's :class:`PlanMessage`;
* :meth:`Controller.advance` does what the messages received so far allow (``now_ns`` past the
  deadline: give up and fall back) and returns the messages to send;
* :meth:`Controller.abort_step` gives the step up (a neighbour is gone, a newer state list came);
* :attr:`Controller.result` is the :class:`StepResult` once the step is decided: one command per
  controlled vehicle, and the metrics;
* :meth:`Controller.status` is a snapshot for shells (diagnostics, subscriptions);
* :attr:`Controller.solver_effort` sums the solver work so far (iterations x decision variables,
  weighted by solver): the in-process simulation's modelled computation time is drawn from it, so
  that it is the same on every machine.

:class:`agent.protocol.ScdmpcAgent` (one vehicle, SCDMPC) and :class:`agent.cmpc.CentralController`
(every vehicle, CMPC: decided within ``begin_step``, never sends a protocol message) implement it;
the agent process, the in-process simulation and the offline re-run drive both the same way;
:func:`agent.factory.make_controller` builds either.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Protocol

import numpy as np

from common import codec
from common.activation import Activation, Part
from common.messages import AgentMetrics, Command, PlanMessage, VehicleStates
from common.model import SPEED, STEER, VehicleModel
from common.nodes import Node


@dataclass
class StepResult:
    """What one step produced: a command per controlled vehicle and the controller's metrics."""

    commands: tuple[Command, ...]
    metrics: AgentMetrics
    plans: dict[int, np.ndarray]  # vehicle -> the applied plan (N_p + 1, 5)
    copies: dict[int, np.ndarray]  # SCDMPC: the final synchronized copies of every vehicle of V_i

    @property
    def command(self) -> Command:
        """The command of a single-vehicle controller (an SCDMPC agent)."""
        if len(self.commands) != 1:
            raise ValueError(f"{len(self.commands)} commands: use .commands")
        return self.commands[0]


def plan_command(sender: Node, step: int, vehicle: int, start_time_ns: int, dt_s: float, plan: np.ndarray,
                 fallback: bool) -> Command:
    """The command that makes ``vehicle`` follow ``plan`` (N_p + 1, 5): its inputs in force from step 1 on."""
    return Command(sender=int(sender.wire), step=step, vehicle_id=vehicle, start_time_ns=start_time_ns,
                   dt_ns=int(round(dt_s * 1e9)), inputs=plan[1:, SPEED:STEER + 1].copy(), plan=plan.copy(), fallback=fallback)


def states_at_step(msg: VehicleStates, model: VehicleModel) -> VehicleStates:
    """The state list with every pose predicted to its step's start (``sim_time_ns``): a pose measured
    ``pose_age_ns`` earlier is moved on with the vehicle's inputs in force (the latency of the lab's
    positioning). The same message if the poses are current."""
    if msg.pose_age_ns <= 0 or len(msg.states) == 0:
        return msg
    z = np.asarray(msg.states, dtype=float)
    moved = model.rollout_many(z, z[:, None, SPEED:STEER + 1], msg.pose_age_ns * 1e-9)[:, 1]
    return replace(msg, states=moved, pose_age_ns=0)


@dataclass(frozen=True)
class Status:
    """A snapshot of a controller for its shell."""

    step: int  # the current step (-1 before the first)
    decided: bool  # the step's result is there
    phase: str  # "sync", "decision", "decided" or "idle"
    round: int  # protocol round of the phase
    outer: int  # outer iteration
    neighbours: tuple[int, ...]  # current coupling neighbours (whose links to listen to)
    waiting_for: tuple[int, ...]  # neighbours whose message of the current round has not arrived


class Controller(Protocol):
    node: Node
    vehicles: tuple[int, ...]  # the vehicles it commands
    result: StepResult | None
    solver_effort: float  # the solver work (OcpResult.work) of every solve so far (the modelled time)

    def begin_step(self, states: VehicleStates, deadline_ns: int | None = None) -> list[PlanMessage]: ...

    def receive(self, msg: PlanMessage) -> list[PlanMessage]:
        """Take a neighbour's message; returns what to send at once in answer (a commit asked for again), also
        after the step is decided."""
        ...

    def advance(self, now_ns: int | None = None) -> list[PlanMessage]: ...

    def abort_step(self, reason: str) -> list[PlanMessage]: ...

    def status(self) -> Status: ...

    def neighbours_at(self, states: VehicleStates) -> tuple[int, ...]:
        """The coupling neighbours the controller will have for this state list (subscribe before solving)."""
        ...


# -- what every shell does with a state list ------------------------------------------------------------------
def is_new_state_list(status: Status, msg: VehicleStates) -> bool:
    """A state list of a step after the controller's own: the others are copies (``lab.wifi_copies``) or lists
    overtaken by a newer one on a jittery link, which every shell drops."""
    return msg.step > status.step


def end_superseded(ctrl: Controller, status: Status) -> list[PlanMessage] | None:
    """Before a new state list begins its step: the messages that give up the step under way (``superseded``), or
    None if there is none undecided."""
    if status.decided or status.step < 0:
        return None
    return ctrl.abort_step("superseded")


def advances_on(status: Status, msg: PlanMessage) -> bool:
    """Whether a received message can let the undecided step under way advance: one of its step, or a late one of
    the previous step (a commit the step waits for, committed variant)."""
    return not status.decided and msg.step in (status.step, status.step - 1)


def activate(ctrl: Controller, act: Activation) -> list[Part]:
    """What ``ctrl`` does with one event of the simulated time line (every driver of the modelled timing: the
    in-process bus and the agent process in the lab's simulated clock); no parts: the event changed nothing (a
    copy of a state list, a message kept for later, a deadline of a step already decided)."""
    status = ctrl.status()
    if act.kind == "state":
        msg = codec.decode(act.payload, VehicleStates)
        if not is_new_state_list(status, msg):
            return []  # a copy or an overtaken list
        parts = []
        ending = end_superseded(ctrl, status)
        if ending is not None:
            parts.append(Part(ending, ctrl.solver_effort, ctrl.result))
        out = ctrl.begin_step(msg, act.deadline_ns)
        return [*parts, Part(out, ctrl.solver_effort, ctrl.result, begins_step=msg.step)]
    if act.kind == "plan":
        msg = codec.decode(act.payload, PlanMessage)
        out = ctrl.receive(msg)  # an answer (a commit asked for again)
        if advances_on(ctrl.status(), msg):  # as the agent's shell: only a message that can let its step advance
            out += ctrl.advance(act.start_ns)
        elif not out:
            return []  # kept for later steps, or one of an older step; nothing to do now
        return [Part(out, ctrl.solver_effort, ctrl.result)]
    if status.decided or status.step != act.step:  # the deadline of a step that is decided or over
        return []
    return [Part(ctrl.advance(act.start_ns), ctrl.solver_effort, ctrl.result)]
