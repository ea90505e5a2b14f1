"""The lab core (pure): the emulated links and the step bookkeeping, with no clock, transport or file.

Three drivers run the same objects: the lab process (:mod:`lab_sim.process`, Zenoh and wall
clock), the in-process simulation (:mod:`deploy.inprocess`, an in-memory bus), and the report
(:mod:`deploy.logs.report`, which re-accounts the recorded :class:`StepRecord` s through the same
:meth:`RunMetrics.record <common.metrics.RunMetrics.record>` and :func:`lab_summary`).

* :class:`Relay` - the WiFi and Ethernet links. A message handed to it comes back as a typed
  event: a delivery due at ``sent + delay`` (:class:`StateDelivery`, :class:`PlanDelivery`,
  :class:`CommandDelivery`) or a :class:`Dropped`. The driver schedules deliveries on its clock and
  hands each to its receiver when due; the relay counts and measures them.
* :class:`LabCore` - one run's step bookkeeping: which agents are alive or lost, the state list of
  each step, the commands (applied to the :class:`~lab_sim.plant.Plant`) and metrics that answer
  it, when a step is answered, the :class:`StepRecord` and metrics of a finished step, the
  formation check and the summary.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from common import sanity
from common.config import Config, NetworkConfig
from common.messages import AgentMetrics, Command, PlanMessage, StepRecord, VehicleStates
from common.metrics import RunMetrics
from common.nodes import CENTRAL, LAB, Node, controller_nodes
from common.scenario import Scenario
from lab_sim.network import NetStats, NetworkModel, eth_link, wifi_link
from lab_sim.plant import make_plant


# -- the emulated links ------------------------------------------------------------------------------
@dataclass(frozen=True)
class Delivery:
    """A message on its way: due at ``due_ns`` on ``link`` from ``src`` to ``dst``; sent at ``sent_ns``."""

    link: str
    src: Node
    dst: Node
    payload: bytes
    sent_ns: int
    due_ns: int

    @property
    def kind(self) -> str:
        """The link kind, ``eth`` or ``wifi`` (the delay statistics' key)."""
        return self.link.split(":", 1)[0]


@dataclass(frozen=True)
class StateDelivery(Delivery):
    """The lab's state list for agent ``dst`` (WiFi)."""


@dataclass(frozen=True)
class PlanDelivery(Delivery):
    """Agent ``src``'s protocol message for agent ``dst`` (Ethernet)."""


@dataclass(frozen=True)
class CommandDelivery(Delivery):
    """A command for vehicle ``command.vehicle_id`` (WiFi), decoded once on arrival at the lab."""

    command: Command | None = None


@dataclass(frozen=True)
class Dropped:
    """A message the emulation lost (``cause``: ``eth``, ``wifi``, or ``unmatched`` for a receiver never there)."""

    link: str
    src: Node
    dst: Node
    payload: bytes
    sent_ns: int
    cause: str


class Relay:
    """The WiFi and Ethernet links of the lab: delays, jitter and loss from :class:`NetworkModel`."""

    def __init__(self, network: NetworkModel, stats: NetStats | None = None):
        self.network = network
        self.stats = stats or NetStats()

    def _send(self, cls: type, link: str, src: Node, dst: Node, payload: bytes, sent_ns: int, now_ns: int,
              cause: str, **extra: Any) -> Delivery | Dropped:
        delay = self.network.draw(link)
        if delay is None:
            self.stats.dropped[cause] += 1
            return Dropped(link, src, dst, payload, sent_ns, cause)
        return cls(link, src, dst, payload, sent_ns, max(sent_ns + delay, now_ns), **extra)

    def state_list(self, targets: list[Node], payload: bytes, now_ns: int, copies: int = 1) -> list[Delivery | Dropped]:
        """The step's state list to every target agent, over its WiFi link, ``copies`` times (``lab.wifi_copies``)."""
        return [self._send(StateDelivery, wifi_link(who), LAB, who, payload, now_ns, now_ns, "wifi") for who in targets
                for _ in range(copies)]

    def fabric(self, src: int, vehicle_ids: list[int], n: int, payload: bytes, sent_ns: int,
               now_ns: int) -> list[Delivery | Dropped]:
        """Agent ``src``'s protocol message to every other agent of its sub-graph, over link ``eth:src->dst``."""
        return [self._send(PlanDelivery, eth_link(src, dst), Node.agent(src), Node.agent(dst), payload, sent_ns, now_ns,
                           "eth") for dst in vehicle_ids if dst != src and 0 <= dst < n]

    def command(self, cmd: Command, payload: bytes, sent_ns: int, now_ns: int) -> Delivery | Dropped:
        """A command to its vehicle over the vehicle's WiFi link."""
        return self._send(CommandDelivery, wifi_link(cmd.vehicle_id), Node.from_wire(cmd.sender),
                          Node.agent(cmd.vehicle_id), payload, sent_ns, now_ns, "wifi", command=cmd)

    def delivered(self, d: Delivery, now_ns: int) -> None:
        """Count a delivery made at ``now_ns`` and measure its delay."""
        if isinstance(d, PlanDelivery):
            self.stats.relayed += 1
        self.stats.delay(d.kind, (now_ns - d.sent_ns) / 1e6)

    def unmatched(self, d: Delivery) -> Dropped:
        """A delivery whose receiver never subscribed: dropped."""
        self.stats.dropped["unmatched"] += 1
        return Dropped(d.link, d.src, d.dst, d.payload, d.sent_ns, "unmatched")


# -- the step bookkeeping -----------------------------------------------------------------------------
@dataclass(frozen=True)
class FinishedStep:
    """What :meth:`LabCore.finish_step` returns: the record, the metrics that counted, the formation check."""

    record: StepRecord
    counted: list[AgentMetrics]
    reached: bool  # every vehicle at its goal after the step
    over: bool  # reached, and the run stops there (sim.stop_at_formation)


class LabCore:
    """The bookkeeping of one run's control steps; see the module docstring."""

    def __init__(self, cfg: Config, scenario: Scenario, controller: str, keep_steps: bool = True):
        """keep_steps: keep every step's figures in ``metrics.per_step`` (the lab process does not: it runs for hours)."""
        self.cfg, self.scenario, self.controller = cfg, scenario, controller
        self.n = scenario.n
        self.nodes = controller_nodes(controller, self.n)
        self.dt_ns = int(round(cfg.controller.dt_s * 1e9))
        self.plant = make_plant(cfg, np.array(scenario.starts))
        self.metrics = RunMetrics(cfg, scenario, scenario.paths(cfg), controller, keep_steps=keep_steps)
        self.alive: set[Node] = set()
        self.ever_alive: set[Node] = set()
        self.lost: set[Node] = set()
        self.limits = sanity.Limits.of(cfg, scenario)  # what a message of this run may hold
        self.losses: list[dict[str, Any]] = []  # liveliness events: an agent lost or back, when
        self._lost_in_step: set[Node] = set()  # lost at any time during the current step (a rejoin within it too)
        self.step = -1
        self.plans: list[np.ndarray | None] = [None] * self.n
        self._commands: dict[int, set[int]] = {}
        self._metrics: dict[int, dict[Node, AgentMetrics]] = {}
        self._step_states = self.plant.states.copy()
        self.truth: VehicleStates | None = None  # the current step's state list with the true states (the log's)

    @property
    def n_steps(self) -> int:
        return int(round(self.cfg.sim.duration_s / self.cfg.controller.dt_s))

    @property
    def sim_now_ns(self) -> int:
        """Simulated time at the start of the current step."""
        return max(self.step, 0) * self.dt_ns

    # -- agents ---------------------------------------------------------------------------------------
    def node_of(self, node: Node | None) -> Node | None:
        """``node`` if it is one of this run's controllers, else None."""
        return node if node in self.nodes else None

    def agent_up(self, node: Node) -> bool:
        """Agent ``node``'s liveliness token is there. True if it was lost and is re-admitted now: from the next
        step it gets the state list again and its vehicle takes commands again (a frozen process that resumed,
        a session that came back after its lease, a restarted agent process)."""
        self.alive.add(node)
        self.ever_alive.add(node)
        if node not in self.lost:
            return False
        self.lost.discard(node)
        self.losses.append({"node": node.name, "event": "back", "step": self.step, "sim_time_s": self.sim_now_ns / 1e9})
        for j in self.vehicles_of(node):
            self.plant.release(j)
        return True

    def agent_lost(self, node: Node) -> bool:
        """Agent ``node`` is gone: its vehicle(s) take no command from now on and follow the agreed plan they
        follow to its end, at rest (:class:`Plant`). True if it was alive until now."""
        if node not in self.alive:
            return False
        self.alive.discard(node)
        self.lost.add(node)
        self.losses.append({"node": node.name, "event": "lost", "step": self.step, "sim_time_s": self.sim_now_ns / 1e9})
        self._lost_in_step.add(node)
        for j in self.vehicles_of(node):
            self.plant.lose(j)
        return True

    def vehicles_of(self, node: Node) -> list[int]:
        return list(range(self.n)) if node == CENTRAL else [node.vehicle]

    def expected(self) -> list[Node]:
        """The controllers whose answer the current step waits for: those alive."""
        return [a for a in self.nodes if a in self.alive]

    @property
    def all_gone(self) -> bool:
        return bool(self.ever_alive) and not self.expected()

    # -- one step ---------------------------------------------------------------------------------------
    def begin_step(self, step: int) -> VehicleStates:
        """Step ``step`` starts: the state list the agents get (uncontrolled: vehicles whose agent is lost; the
        poses as the lab's positioning measured them); ``truth`` becomes the same list with the true states."""
        self.step = step
        self._step_states = self.plant.states.copy()
        controlled = np.array([0 if any(j in self.vehicles_of(a) for a in self.lost) else 1 for j in range(self.n)],
                              dtype=np.uint8)
        sent = VehicleStates(sender=LAB.wire, step=step, sim_time_ns=step * self.dt_ns, states=self.plant.measured(),
                             controlled=controlled, command_steps=self.plant.following(step * self.dt_ns),
                             pose_age_ns=self.plant.pose_age_ns)
        self.truth = replace(sent, states=self._step_states.copy(), pose_age_ns=0)
        return sent

    def state_targets(self) -> list[Node]:
        """Who gets the state list: every controller not lost."""
        return [a for a in self.nodes if a not in self.lost]

    def command_problem(self, key_vehicle: int | None, cmd: Command) -> str | None:
        """Why a command received on vehicle ``key_vehicle``'s key is refused (:func:`common.sanity.command_problem`),
        or None."""
        return sanity.command_problem(cmd, key_vehicle, self.step, self.limits)

    def plan_problem(self, key_sender: int | None, msg: PlanMessage) -> str | None:
        """Why a protocol message on ``key_sender``'s egress key is refused, or None."""
        if self.node_of(Node.agent(key_sender) if key_sender is not None else None) is None:
            return f"a plan message on the key of {key_sender}, not an agent of this run"
        return sanity.plan_problem(msg, key_sender, self.step, self.limits)

    def metrics_problem(self, node: Node | None, m: AgentMetrics) -> str | None:
        """Why metrics received on ``node``'s key are refused, or None."""
        if self.node_of(node) is None or (node.is_agent and m.sender != node.wire):  # type: ignore[union-attr]
            return f"metrics of {m.sender} on the key of {node}"
        return sanity.metrics_problem(m, self.step)

    def apply_command(self, cmd: Command, sim_now_ns: int) -> bool:
        """A command reached its vehicle at simulated time ``sim_now_ns``; True if the plant took it."""
        if not self.plant.apply(cmd, sim_now_ns):
            return False
        if cmd.plan.shape == (self.cfg.controller.horizon_steps + 1, 5):
            self.plans[cmd.vehicle_id] = cmd.plan
        if cmd.step >= self.step:
            self._commands.setdefault(cmd.step, set()).add(cmd.vehicle_id)
        return True

    def add_metrics(self, node: Node, m: AgentMetrics) -> None:
        """Metrics of ``node`` arrived; a late one (an earlier step) is only recorded by the driver."""
        if m.step >= self.step:
            self._metrics.setdefault(m.step, {})[node] = m

    def missing(self, step: int) -> list[Node]:
        """Live controllers whose command(s) or metrics for ``step`` have not arrived."""
        got_cmd, got_metrics = self._commands.get(step, set()), self._metrics.get(step, {})
        return [a for a in self.expected() if a not in got_metrics or not set(self.vehicles_of(a)) <= got_cmd]

    def answered(self, step: int) -> bool:
        return not self.missing(step)

    def finish_step(self, substates: list[np.ndarray], deadline_missed: bool = False, inbox_full: int = 0,
                    step_compute_ms: float | None = None, oversized: int = 0) -> FinishedStep:
        """Step ``self.step`` is over (the plant ran ``substates``): account it (see :class:`FinishedStep`)."""
        step, before = self.step, self._step_states
        counted = sorted(self._metrics.pop(step, {}).items())
        agent_metrics = [m for _, m in counted]
        plans = [p if p is not None else np.repeat(before[k:k + 1], self.cfg.controller.horizon_steps + 1, axis=0)
                 for k, p in enumerate(self.plans)]
        record = StepRecord(sender=LAB.wire, step=step, sim_time_ns=step * self.dt_ns, states=before,
                            substates=np.array(substates).reshape(len(substates), self.n, 5),
                            end_states=self.plant.states.copy(), plans=np.array(plans),
                            counted=tuple(int(node.wire) for node, _ in counted), deadline_missed=bool(deadline_missed),
                            inbox_full=inbox_full, lost=tuple(sorted(int(x.wire) for x in self.lost | self._lost_in_step)),
                            oversized=oversized,
                            tracking_m=self.plant.take_tracking())
        reached = self.metrics.record(record, agent_metrics, step_compute_ms)
        self._lost_in_step = set(self.lost)
        for book in (self._commands, self._metrics):
            for k in [k for k in book if k <= step]:
                del book[k]
        return FinishedStep(record, agent_metrics, reached, reached and self.cfg.sim.stop_at_formation)

    def advance_plant(self, substeps: int | None = None, first: int = 0) -> list[np.ndarray]:
        """Run the plant over sub-steps ``first .. first + substeps`` of the current step (default: all)."""
        k = self.cfg.sim.plant_substeps
        sub_ns = self.dt_ns // k
        count = k - first if substeps is None else substeps
        if count == k and first == 0:
            return self.plant.advance(self.step * self.dt_ns, self.dt_ns)
        return self.plant.advance(self.step * self.dt_ns + first * sub_ns, count * sub_ns)


def lab_summary(metrics: RunMetrics, seed: int | None, *, clock: str, time_scale: float, lost: list[Node],
                stats: NetStats, network: NetworkConfig, recorded_messages: int,
                losses: list[dict[str, Any]] | None = None, timing: str | None = None) -> dict[str, Any]:
    """The lab's summary: the run's figures and the network's (the lab process and the report alike).
    ``losses``: the lab's liveliness events (an agent lost or back, with the step and simulated time); ``timing``:
    :func:`common.config.fleet_timing` of the run."""
    summary = metrics.summary(seed)
    summary["clock"] = clock
    if timing is not None:
        summary["timing"] = timing
    summary["time_scale"] = time_scale
    summary["agents_lost"] = sorted(x.name for x in lost)
    if losses is not None:
        summary["agent_losses"] = losses
    summary["network"] = stats.summary()
    summary["network_config"] = network.to_dict()
    summary["recorded_messages"] = recorded_messages
    return summary
