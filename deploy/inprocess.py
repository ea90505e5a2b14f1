"""In-process simulation: the controllers and the lab core in one process.

The same :class:`~lab_sim.core.LabCore` as the lab process keeps the steps (state lists, commands
to the plant, metrics, step records, formation check); the same controllers
(:func:`agent.factory.make_controller`) decide them. Agents exchange the real message objects,
encoded and decoded by the codec; a message goes to every agent of its sender's sub-graph (its
``vehicle_ids``), as on the lab's fabric. Two timings (``sim.timing``):

* ``ideal`` (:class:`InProcessBus`): no network; the messages in the order they were sent until every
  controller has decided. Each controller's computation is timed on its own, and a virtual clock per
  controller (its own compute time, plus waiting for the messages it needed) gives the time each would
  have taken on its own compute node: a step's computation time is the slowest controller's. Decisions
  are deterministic for a given seed; only the measured times vary.
* ``modelled`` (:class:`TimedBus`): every message on the simulated time line
  (:class:`lab_sim.timeline.Timeline`, the lab's own; the fleet's simulated clock runs the same one with each
  agent in its own process, :mod:`lab_sim.modelled`). The state lists, the agents' messages and the commands go
  through the lab core's :class:`~lab_sim.core.Relay` (the ``[network]`` delays, jitter and loss, seeded as in
  the lab); each controller is one compute node that handles one event at a time
  (:func:`agent.controller.activate`), and each activation costs a modelled time (``sim.compute_base_ms`` plus
  ``sim.compute_per_work_us`` per solver iteration and decision variable, see
  :data:`agent.ocp.SOLVER_WORK_WEIGHT`), so its answers leave later; the agents' deadlines
  (``controller.deadline_fraction`` of the period, less the state list's delay) fall on the same line, and a
  command reaches the plant when it arrives (at the next 50 Hz sub-step; one that arrives after its first period
  is refused, as in the lab). With ``lab.untimed_first_step`` step 0 is decided before the clock starts, as in the
  real-time lab. Nothing depends on the machine's speed: the same seed gives the same run everywhere, for any N
  and any delay.
"""

from __future__ import annotations

import heapq
import itertools
import time
from collections.abc import Callable
from dataclasses import dataclass
from functools import partial

import numpy as np

from agent.controller import Controller, StepResult, activate, advances_on
from agent.factory import make_controller
from agent.ocp import SolveLog
from agent.protocol import SolverBank
from common import codec
from common.activation import Activation
from common.config import Config, timing_of
from common.errors import ProtocolError
from common.messages import PlanMessage, VehicleStates
from common.metrics import RunMetrics
from common.model import VehicleModel
from common.nodes import CENTRAL, Node
from common.scenario import Scenario
from lab_sim.core import FinishedStep, LabCore
from lab_sim.timeline import Timeline


@dataclass
class SimOutcome:
    summary: dict
    metrics: RunMetrics
    trajectory: np.ndarray  # (steps + 1, N, 5) ground-truth states at the control instants
    messages: int = 0  # protocol messages the agents sent (SCDMPC)


class InProcessBus:
    """Delivers each controller's messages to the agents of its sub-graph and keeps the virtual clocks."""

    def __init__(self, controllers: list[Controller], clock: Callable[[], int] = time.perf_counter_ns):
        """clock: what the controllers' work is timed with [ns] (the agents' solver bank's work clock: no
        solver build is charged)."""
        self.controllers = controllers
        self.clock = clock
        self.by_vehicle = {c.node.vehicle: k for k, c in enumerate(controllers) if c.node.is_agent}
        self.messages = 0

    def run_step(self, states_msg: VehicleStates) -> tuple[list[StepResult], list[float]]:
        """Run one protocol step to completion; returns results and per-controller virtual times [ms].

        Messages are delivered one at a time in the order of their virtual send times, and a controller
        that has not decided handles each as it arrives: its clock moves to the arrival, plus the time it
        took. So a controller's time is what it waited for the messages it needed and its own work, not the
        latest of every message that came on the way (delivered a round at a time, the slowest solve of each
        round set everyone's clock)."""
        payload = codec.encode(states_msg)
        clock = [0] * len(self.controllers)
        queue: list[tuple[int, int, bytes]] = []  # (virtual send time [ns], order, encoded message)
        order = itertools.count()

        def send(sent_ns: int, msgs: list[PlanMessage]) -> None:
            for m in msgs:
                heapq.heappush(queue, (sent_ns, next(order), codec.encode(m)))

        for k, c in enumerate(self.controllers):
            t0 = self.clock()
            out = c.begin_step(codec.decode(payload, VehicleStates))
            clock[k] += self.clock() - t0
            send(clock[k], out)
        while queue:
            stamp, _, raw = heapq.heappop(queue)
            msg = codec.decode(raw, PlanMessage)
            self.messages += 1
            for dst in msg.vehicle_ids.tolist():
                k = self.by_vehicle.get(dst)
                if dst == msg.sender or k is None:
                    continue
                c = self.controllers[k]
                if c.result is not None:  # decided: it keeps the message for later steps, answers at once
                    send(stamp, c.receive(msg))
                    continue
                clock[k] = max(clock[k], stamp)
                t0 = self.clock()
                out = c.receive(msg)
                if advances_on(c.status(), msg):  # as the agent's shell and the modelled bus
                    out += c.advance()
                clock[k] += self.clock() - t0
                send(clock[k], out)
        stalled = {str(c.node): c.status().waiting_for for c in self.controllers if c.result is None}
        if stalled:
            raise ProtocolError(f"step {states_msg.step}: protocol stalled, agents waiting for {stalled}")
        return [c.result for c in self.controllers], [t * 1e-6 for t in clock]  # type: ignore[misc]


class TimedBus:
    """The controllers of this process driven by the simulated time line (``sim.timing = "modelled"``,
    :class:`lab_sim.timeline.Timeline`): each activation the time line hands out runs on its controller here."""

    def __init__(self, controllers: list[Controller], core: LabCore, cfg: Config):
        self.controllers = controllers
        self.by_node = {c.node: c for c in controllers}
        self.timeline = Timeline(core, cfg, [c.node for c in controllers], [c.solver_effort for c in controllers])

    @property
    def messages(self) -> int:
        return self.timeline.messages

    def drain(self, next_activation: Callable[[], Activation | None], _until_ns: int | None = None) -> bool:
        """Run every activation ``next_activation`` hands out on its controller (a :data:`lab_sim.timeline.Drain`)."""
        while (act := next_activation()) is not None:
            self.timeline.finish(act, activate(self.by_node[act.node], act))
        return True

    def run_until(self, t_ns: int) -> None:
        """Handle every event due at or before ``t_ns``, in time order."""
        self.drain(partial(self.timeline.next, t_ns))


def build_controllers(kind: str, scenario: Scenario, cfg: Config, solve_log: SolveLog | None = None,
                      bank: SolverBank | None = None) -> list[Controller]:
    """Every controller of a run: the central one (CMPC) or one agent per vehicle sharing one solver bank
    (``bank``, or a new one), which builds each solver when first needed."""
    paths = scenario.paths(cfg)
    if kind == "cmpc":
        return [make_controller(kind, CENTRAL, paths, cfg, solve_log=solve_log)]
    bank = (bank or SolverBank(VehicleModel(cfg.vehicle), cfg, solve_log)).share()  # the same problems for every agent
    return [make_controller(kind, Node.agent(i), paths, cfg, bank) for i in range(scenario.n)]


def simulate(scenario: Scenario, cfg: Config, controller: str, progress: Callable[[int, int], None] | None = None,
             solve_log: SolveLog | None = None,
             inspect: Callable[[int, list[Controller]], None] | None = None,
             bank: SolverBank | None = None) -> SimOutcome:
    """Closed-loop run of ``controller`` ("scdmpc" or "cmpc") on ``scenario``; see module docstring.

    progress(done_steps, total_steps) is called after every step; solve_log, if given, collects
    every OCP solve time [s] by number of vehicles in the OCP; inspect(step, controllers), if given,
    sees every controller at the end of each step (tests check invariants on their results); bank: the
    agents' solvers built already (the experiment's run host), used if they are this config's
    (:meth:`SolverBank.serves`) and no solve_log is asked for; otherwise a new bank, built as needed.
    """
    if controller not in ("scdmpc", "cmpc"):
        raise ValueError(f"unknown controller {controller!r}")
    core = LabCore(cfg, scenario, controller)
    # one bank for all agents, each solver built when first needed (a fleet of 16 uses about 16 of its 24) and not
    # charged to the step that needs it (the bank's work clock); decisions do not depend on when a solver is built
    if controller != "scdmpc":
        bank = None
    elif bank is None or solve_log is not None or not bank.serves(cfg):
        bank = SolverBank(VehicleModel(cfg.vehicle), cfg, solve_log)
    controllers = build_controllers(controller, scenario, cfg, solve_log, bank)
    for c in controllers:
        core.agent_up(c.node)
    timing = timing_of(cfg)
    step_of = _ideal_step if timing == "ideal" else _modelled_step
    clock = bank.work_clock_ns if bank is not None else time.perf_counter_ns
    bus: InProcessBus | TimedBus = InProcessBus(controllers, clock) if timing == "ideal" else TimedBus(controllers, core, cfg)
    trajectory = [core.plant.states.copy()]
    for step in range(core.n_steps):
        done = step_of(bus, core, step, inspect)  # type: ignore[arg-type]
        trajectory.append(core.plant.states.copy())
        if progress:
            progress(step + 1, core.n_steps)
        if done.over:
            break
    summary = core.metrics.summary(scenario.seed)
    if isinstance(bus, TimedBus):
        summary["network"] = bus.timeline.relay.stats.summary()
    return SimOutcome(summary=summary, metrics=core.metrics, trajectory=np.array(trajectory), messages=bus.messages)


def _ideal_step(bus: InProcessBus, core: LabCore, step: int,
                inspect: Callable[[int, list[Controller]], None] | None) -> FinishedStep:
    """One step with no network: every controller decides, then the plant runs the period."""
    states_msg = core.begin_step(step)
    results, clocks = bus.run_step(states_msg)
    for c, r in zip(bus.controllers, results):
        for cmd in r.commands:
            core.apply_command(cmd, states_msg.sim_time_ns)
        core.add_metrics(c.node, r.metrics)
    if inspect:
        inspect(step, bus.controllers)
    return core.finish_step(core.advance_plant(), step_compute_ms=max(clocks))


def _modelled_step(bus: TimedBus, core: LabCore, step: int,
                   inspect: Callable[[int, list[Controller]], None] | None) -> FinishedStep:
    """One period on the simulated time line (:meth:`Timeline.period`, as the lab's)."""
    substates = bus.timeline.period(core.begin_step(step), bus.drain) or []
    if inspect:
        inspect(step, bus.controllers)
    return core.finish_step(substates, deadline_missed=bool(core.missing(step)),
                            step_compute_ms=bus.timeline.step_compute_ms.pop(step, 0.0))
