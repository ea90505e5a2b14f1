"""In-process simulation: the controllers and the lab core in one process, with an ideal network.

The same :class:`~lab_sim.core.LabCore` as the lab process keeps the steps (state lists, commands
to the plant, metrics, step records, formation check); the same controllers
(:func:`agent.factory.make_controller`) decide them. Agents exchange the real message objects,
encoded and decoded by the codec, through an in-memory bus, round by round; a message goes to
every agent of its sender's sub-graph (its ``vehicle_ids``), as on the lab's fabric. Each
controller's computation is timed on its own, and a virtual clock per controller (its own compute
time, plus waiting for the messages it needed) gives the time each would have taken on its own
compute node with an ideal network: a step's computation time is the slowest controller's.
Controller decisions are deterministic for a given seed; only the measured times vary.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from agent.controller import Controller, StepResult
from agent.factory import make_controller
from agent.protocol import SolverBank
from common import codec
from common.config import Config
from common.errors import ProtocolError
from common.messages import PlanMessage, VehicleStates
from common.metrics import RunMetrics
from common.nodes import CENTRAL, Node
from common.scenario import Scenario
from lab_sim.core import LabCore


@dataclass
class SimOutcome:
    summary: dict
    metrics: RunMetrics
    trajectory: np.ndarray  # (steps + 1, N, 5) ground-truth states at the control instants
    messages: int = 0  # protocol messages the agents sent (SCDMPC)


class InProcessBus:
    """Delivers each controller's messages to the agents of its sub-graph and keeps the virtual clocks."""

    def __init__(self, controllers: list[Controller]):
        self.controllers = controllers
        self.by_vehicle = {c.node.vehicle: k for k, c in enumerate(controllers) if c.node.is_agent}
        self.messages = 0

    def _deliver(self, queue: list[tuple[int, bytes]]) -> dict[int, int]:
        """Deliver every queued message to its recipients; returns controller -> latest arrival stamp."""
        arrival: dict[int, int] = {}
        for stamp, raw in queue:
            msg = codec.decode(raw, PlanMessage)
            self.messages += 1
            for dst in msg.vehicle_ids.tolist():
                k = self.by_vehicle.get(dst)
                if dst != msg.sender and k is not None:
                    self.controllers[k].receive(msg)
                    arrival[k] = max(arrival.get(k, 0), stamp)
        return arrival

    def run_step(self, states_msg: VehicleStates) -> tuple[list[StepResult], list[float]]:
        """Run one protocol step to completion; returns results and per-controller virtual times [ms]."""
        payload = codec.encode(states_msg)
        clock = [0] * len(self.controllers)
        queue: list[tuple[int, bytes]] = []  # (virtual send time [ns], encoded message)
        for k, c in enumerate(self.controllers):
            t0 = time.perf_counter_ns()
            out = c.begin_step(codec.decode(payload, VehicleStates))
            clock[k] += time.perf_counter_ns() - t0
            queue += [(clock[k], codec.encode(m)) for m in out]
        while any(c.result is None for c in self.controllers):
            if not queue:
                waiting = {str(c.node): c.status().waiting_for for c in self.controllers if c.result is None}
                raise ProtocolError(f"step {states_msg.step}: protocol stalled, agents waiting for {waiting}")
            batch, queue = queue, []
            arrival = self._deliver(batch)
            for k in sorted(arrival):
                c = self.controllers[k]
                if c.result is not None:
                    continue
                clock[k] = max(clock[k], arrival[k])
                t0 = time.perf_counter_ns()
                out = c.advance()
                clock[k] += time.perf_counter_ns() - t0
                queue += [(clock[k], codec.encode(m)) for m in out]
        self._deliver(queue)  # the last round's messages (e.g. commits the next step needs)
        return [c.result for c in self.controllers], [t * 1e-6 for t in clock]  # type: ignore[misc]


def build_controllers(kind: str, scenario: Scenario, cfg: Config,
                      solve_log: dict[int, list[float]] | None = None) -> list[Controller]:
    """Every controller of a run: the central one (CMPC) or one agent per vehicle sharing one solver bank."""
    paths = scenario.paths(cfg)
    if kind == "cmpc":
        return [make_controller(kind, CENTRAL, paths, cfg, solve_log=solve_log)]
    bank = SolverBank.for_fleet(cfg, scenario.n, solve_log)  # same problems for every agent: built once per process
    return [make_controller(kind, Node.agent(i), paths, cfg, bank) for i in range(scenario.n)]


def simulate(scenario: Scenario, cfg: Config, controller: str, progress: Callable[[int, int], None] | None = None,
             solve_log: dict[int, list[float]] | None = None,
             inspect: Callable[[int, list[Controller]], None] | None = None) -> SimOutcome:
    """Closed-loop run of ``controller`` ("scdmpc" or "cmpc") on ``scenario``; see module docstring.

    progress(done_steps, total_steps) is called after every step; solve_log, if given, collects
    every OCP solve time [s] by number of vehicles in the OCP; inspect(step, controllers), if given,
    sees every controller once its step is decided (tests check invariants on their results).
    """
    if controller not in ("scdmpc", "cmpc"):
        raise ValueError(f"unknown controller {controller!r}")
    core = LabCore(cfg, scenario, controller)
    bus = InProcessBus(build_controllers(controller, scenario, cfg, solve_log))
    for c in bus.controllers:
        core.agent_up(c.node)
    trajectory = [core.plant.states.copy()]
    for step in range(core.n_steps):
        states_msg = core.begin_step(step)
        results, clocks = bus.run_step(states_msg)
        for c, r in zip(bus.controllers, results):
            for cmd in r.commands:
                core.apply_command(cmd, states_msg.sim_time_ns)
            core.add_metrics(c.node, r.metrics)
        if inspect:
            inspect(step, bus.controllers)
        done = core.finish_step(core.advance_plant(), step_compute_ms=max(clocks))
        trajectory.append(core.plant.states.copy())
        if progress:
            progress(step + 1, core.n_steps)
        if done.over:
            break
    return SimOutcome(summary=core.metrics.summary(scenario.seed), metrics=core.metrics, trajectory=np.array(trajectory),
                      messages=bus.messages)
