"""The simulated time line (pure): the lab's links and every controller's computation on one clock.

``sim.timing = "modelled"``: the state lists, the agents' messages and the commands go through the lab core's
:class:`~lab_sim.core.Relay` (the ``[network]`` delays, jitter and loss, seeded); each controller is one compute
node that handles one event at a time, and each activation costs a modelled time (``sim.compute_base_ms`` plus
``sim.compute_per_work_us`` per unit of solver work, :data:`agent.ocp.SOLVER_WORK_WEIGHT`), so its answers leave
later; the agents' deadlines (``controller.deadline_fraction`` of the period, less the state list's delay) fall on
the same line, and a command reaches the plant when it arrives. Nothing depends on the machine's speed.

A driver asks :meth:`Timeline.next` for the next :class:`~common.activation.Activation` due, has the controller
run it (:func:`agent.controller.activate`) and hands the :class:`~common.activation.Part` s back to
:meth:`Timeline.finish`. Two drivers: the in-process simulation (:class:`deploy.inprocess.TimedBus`, the
controllers in the same process) and the lab process in the simulated clock (:mod:`lab_sim.clock`, each agent in
its own process).
"""

from __future__ import annotations

import heapq
import itertools
from collections.abc import Callable
from dataclasses import replace
from functools import partial
from typing import Any

import numpy as np

from common import codec
from common.activation import Activation, Part, answer_deadline_ns
from common.config import Config
from common.messages import AgentMetrics, VehicleStates
from common.nodes import Node
from lab_sim.core import Delivery, Dropped, LabCore, Relay
from lab_sim.network import NetworkModel

Drain = Callable[[Callable[[], Activation | None], int | None], bool]  # see Timeline.period


class Timeline:
    """The events of the simulated time line: deliveries on the lab's links, deadlines, and each controller's
    compute node (when it is free, what its current step has cost)."""

    def __init__(self, core: LabCore, cfg: Config, nodes: list[Node], efforts: list[float] | None = None,
                 keep_log: bool = False):
        """nodes: the controllers; efforts: their ``solver_effort`` so far (0 for new controllers); keep_log: keep
        every delivery and drop in :attr:`log` for the driver to record (the lab process)."""
        self.core, self.cfg = core, cfg
        self.relay = Relay(NetworkModel(cfg.network))
        self.nodes = list(nodes)
        self.index = {node: k for k, node in enumerate(self.nodes)}
        self.events: list[tuple[int, int, str, int, Any]] = []  # (due [ns], order, kind, controller, item)
        self._order = itertools.count()
        n = len(self.nodes)
        self.free_at = [0] * n  # when each compute node is done with what it has started
        self.effort = list(efforts) if efforts is not None else [0.0] * n
        self.compute_ns = [0] * n  # modelled computation in the controller's current step
        self.solver_ns = [0] * n
        self.answered = [True] * n  # its current step's commands have left
        self.step_of = [-1] * n  # the step each controller is in (the last it began)
        self.step_compute_ms: dict[int, float] = {}
        self.messages = 0  # protocol messages the controllers sent
        self.timed = True
        self._untimed_t = 0
        self.log: list[tuple[Delivery | Dropped, int]] | None = [] if keep_log else None  # (delivery or drop, at [ns])

    def _note(self, event: Delivery | Dropped, at_ns: int) -> Delivery | Dropped:
        if self.log is not None:
            self.log.append((event, at_ns))
        return event

    def _push(self, due_ns: int, kind: str, k: int, item: Any) -> None:
        heapq.heappush(self.events, (due_ns, next(self._order), kind, k, item))

    def start_step(self, states_msg: VehicleStates, timed: bool = True) -> None:
        """The lab sends the step's state list (over each controller's WiFi link); ``timed``: with deadlines."""
        self.timed = timed
        payload = codec.encode(states_msg)
        for d in self.relay.state_list(self.core.state_targets(), payload, states_msg.sim_time_ns, self.cfg.lab.wifi_copies):
            if isinstance(d, Dropped):
                self._note(d, states_msg.sim_time_ns)
            elif d.dst in self.index:
                self._push(d.due_ns, "state", self.index[d.dst], (d, states_msg.step))
                if not timed:
                    self.answered[self.index[d.dst]] = False  # step 0 waits for it (a lost one: not)

    def next(self, until_ns: int) -> Activation | None:
        """The next activation due at or before ``until_ns`` (commands due on the way reach the plant), or None."""
        while self.events and self.events[0][0] <= until_ns:
            due, _, kind, k, item = heapq.heappop(self.events)
            if kind == "command":
                self._command(item, due, due)
            elif (act := self._activation(k, due, kind, item)) is not None:
                return act
        return None

    def concurrent(self, first: Activation, until_ns: int) -> list[Activation]:
        """The activations due at or before ``until_ns`` that may run at the same time as ``first`` (just handed out
        by :meth:`next`) and make the same run as one after another: each of another controller, and due no later
        than anything one before it can send arrives (every activation costs at least ``sim.compute_base_ms``), so
        that handing them out one at a time would have given the same ones in the same order. Finish them in
        that order."""
        base = int(round(self.cfg.sim.compute_base_ms * 1e6))
        horizon, busy, out = first.start_ns + base, {first.node: first}, []
        while self.events and self.events[0][0] <= min(horizon, until_ns):
            due, _, kind, k, item = self.events[0]
            taken = busy.get(self.nodes[k]) if kind != "command" else None
            if taken is not None and not (kind == "state" and taken.kind == "state" and item[1] <= taken.step):
                break  # the controller's next event: after what it is doing now
            heapq.heappop(self.events)
            if kind == "command":
                self._command(item, due, due)
            elif taken is not None:  # a copy of the state list the controller is beginning: it would do nothing with it
                self.relay.delivered(self._note(item[0], due), due)
            elif (act := self._activation(k, due, kind, item)) is not None:
                out.append(act)
                busy[act.node] = act
                horizon = min(horizon, act.start_ns + base)
        return out

    def next_untimed(self) -> Activation | None:
        """Step 0 before the clock starts (``lab.untimed_first_step``, as in the real-time lab): the next activation
        until every controller has answered, its commands taken at time 0; then None, and the time line starts
        there (what is still on its way keeps its remaining delay)."""
        while self.events and not all(self.answered):
            due, _, kind, k, item = heapq.heappop(self.events)
            self._untimed_t = due
            if kind == "command":
                self._command(item, due, 0)
            elif (act := self._activation(k, due, kind, item)) is not None:
                return act
        while self.events and self.events[0][2] == "command":  # the last answers' commands, still on their way
            due, _, _, _, item = heapq.heappop(self.events)
            self._command(item, due, 0)
        t = self._untimed_t
        self.events = [(max(due - t, 0), order, kind, k, item) for due, order, kind, k, item in self.events]
        heapq.heapify(self.events)
        self.free_at = [max(f - t, 0) for f in self.free_at]
        return None

    def period(self, states_msg: VehicleStates, drain: Drain) -> list[np.ndarray] | None:
        """One period on the simulated time line, the state list ``states_msg`` (begun in the core) first: the
        events and the plant's sub-steps interleaved; the plant's states at its sub-steps, or None if ``drain``
        said stop. ``drain(next_activation, until_ns)`` runs the activations that ``next_activation`` hands out
        until it hands out none (``until_ns``: the time they are due by, None for the untimed step 0), and says
        whether to go on: both drivers, the in-process bus and the lab, run the same period."""
        core = self.core
        untimed = states_msg.step == 0 and self.cfg.lab.untimed_first_step
        self.start_step(states_msg, timed=not untimed)
        if untimed and not drain(self.next_untimed, None):
            return None
        t0, substeps = states_msg.sim_time_ns, self.cfg.sim.plant_substeps
        sub_ns = core.dt_ns // substeps
        substates: list[np.ndarray] = []
        for k in range(substeps):
            if not drain(partial(self.next, t0 + k * sub_ns), t0 + k * sub_ns):  # what has arrived by the sub-step
                return None
            substates += core.advance_plant(1, k)
        if not drain(partial(self.next, t0 + core.dt_ns), t0 + core.dt_ns):  # due at the period's end: it counts
            return None
        return substates

    def _command(self, d: Delivery, due: int, at_ns: int) -> None:
        """A command reaches its vehicle at ``due`` on the link; the plant takes it as of ``at_ns``."""
        self.relay.delivered(self._note(d, due), due)  # type: ignore[arg-type]
        self.core.apply_command(d.command, at_ns)  # type: ignore[attr-defined]

    def _activation(self, k: int, due: int, kind: str, item: Any) -> Activation | None:
        """The activation of event ``item``, or None for one that its controller would do nothing with (it is
        known here, and so costs nothing: a copy of a state list or one overtaken by a newer one, and the deadline
        of a step that is decided or over; :func:`agent.controller.activate` returns no part for them)."""
        start = max(due, self.free_at[k])
        node = self.nodes[k]
        if kind == "tick":
            if self.answered[k] or item != self.step_of[k]:
                return None
            return Activation(node, kind, start, step=item)
        delivery, step = item if kind == "state" else (item, -1)
        self.relay.delivered(self._note(delivery, due), due)
        if kind == "state" and step <= self.step_of[k]:
            return None
        deadline = None
        if kind == "state" and self.timed:
            deadline = answer_deadline_ns(self.core.dt_ns, self.cfg.controller.deadline_fraction, delivery.sent_ns, due)
        return Activation(node, kind, start, delivery.payload, deadline, step)

    def finish(self, act: Activation, parts: list[Part]) -> list[AgentMetrics]:
        """Charge the parts of ``act`` on its controller's compute node and send what they sent; the metrics of a
        step answered by them (its modelled computation time in them), which the core has counted."""
        k = self.index[act.node]
        answered = []
        for part in parts:
            if part.begins_step is not None:
                self.step_of[k] = part.begins_step
                self.compute_ns[k] = self.solver_ns[k] = 0
                self.answered[k] = False
                if self.timed:
                    self._push(act.deadline_ns, "tick", k, part.begins_step)  # type: ignore[arg-type]
            metrics = self._emit(k, part, act.start_ns)
            if metrics is not None:
                answered.append(metrics)
        return answered

    def _emit(self, k: int, part: Part, start: int) -> AgentMetrics | None:
        """Charge one part's modelled time; its messages and (once decided) commands leave after it."""
        sim = self.cfg.sim
        effort, self.effort[k] = part.effort - self.effort[k], part.effort
        solver_ns = int(round(sim.compute_per_work_us * effort * 1e3))
        cost = int(round(sim.compute_base_ms * 1e6)) + solver_ns
        self.compute_ns[k] += cost
        self.solver_ns[k] += solver_ns
        done = self.free_at[k] = start + cost
        n = len(self.core.plant.states)
        for m in part.messages:
            self.messages += 1
            payload = codec.encode(m)
            for d in self.relay.fabric(m.sender, m.vehicle_ids.tolist(), n, payload, done, done):
                if isinstance(d, Dropped):
                    self._note(d, done)
                    continue
                target = self.index.get(d.dst)
                if target is None:
                    self._note(self.relay.unmatched(d), done)
                else:
                    self._push(d.due_ns, "plan", target, d)
        r = part.result
        if r is None or self.answered[k]:
            return None
        self.answered[k] = True
        r.metrics = replace(r.metrics, computation_time_ns=self.compute_ns[k], solver_time_ns=self.solver_ns[k])
        step = r.metrics.step
        self.step_compute_ms[step] = max(self.step_compute_ms.get(step, 0.0), self.compute_ns[k] * 1e-6)
        self.core.add_metrics(self.nodes[k], r.metrics)
        for cmd in r.commands:
            payload = codec.encode(cmd)
            for _ in range(self.cfg.lab.wifi_copies):  # each copy on its own; the plant takes the first
                d = self.relay.command(cmd, payload, done, done)
                if isinstance(d, Delivery):
                    self._push(d.due_ns, "command", -1, d)
                else:
                    self._note(d, done)
        return r.metrics
