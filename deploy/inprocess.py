"""In-process simulation: N agents (or the central controller) and the plant in one process.

Agents exchange the real message objects, encoded and decoded by the codec, through an in-memory
bus, round by round. Each agent's computation is timed on its own, and a virtual clock per agent
(its own compute time, plus waiting for the messages it needed) gives the time each agent would
have taken on its own compute node with an ideal network: the per-step computation time of the
distributed controller is the slowest agent's. Controller decisions are deterministic for a
given seed; only the measured times vary between runs.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from agent.cmpc import CentralController
from agent.protocol import ScdmpcAgent, SolverBank, StepResult
from common import codec
from common.config import Config
from common.errors import ProtocolError
from common.messages import PlanMessage, VehicleStates
from common.metrics import RunMetrics
from common.model import VehicleModel
from common.scenario import Scenario
from lab_sim.plant import Plant


@dataclass
class SimOutcome:
    summary: dict
    metrics: RunMetrics
    trajectory: np.ndarray  # (steps + 1, N, 5) ground-truth states at the control instants
    messages: int = 0  # protocol messages the agents sent (SCDMPC)


class InProcessBus:
    """Delivers each agent's messages to its current neighbours and keeps the virtual clocks."""

    def __init__(self, agents: list[ScdmpcAgent]):
        self.agents = agents
        self.messages = 0

    def run_step(self, states_msg: VehicleStates) -> tuple[list[StepResult], list[float]]:
        """Run one protocol step to completion; returns results and per-agent virtual times [ms]."""
        payload = codec.encode(states_msg)
        clock = [0] * len(self.agents)
        queue: list[tuple[int, bytes]] = []  # (virtual send time [ns], encoded message)
        for a in self.agents:
            t0 = time.perf_counter_ns()
            out = a.begin_step(codec.decode(payload, VehicleStates))
            clock[a.id] += time.perf_counter_ns() - t0
            queue += [(clock[a.id], codec.encode(m)) for m in out]
        while any(a.result is None for a in self.agents):
            if not queue:
                waiting = {a.id: a.waiting_for for a in self.agents if a.result is None}
                raise ProtocolError(f"step {states_msg.step}: protocol stalled, agents waiting for {waiting}")
            batch, queue = queue, []
            arrival: dict[int, int] = {}
            for stamp, raw in batch:
                msg = codec.decode(raw, PlanMessage)
                self.messages += 1
                for dst in self.agents[msg.sender].neighbours:
                    self.agents[dst].receive(msg)
                    arrival[dst] = max(arrival.get(dst, 0), stamp)
            for dst in sorted(arrival):
                a = self.agents[dst]
                if a.result is not None:
                    continue
                clock[dst] = max(clock[dst], arrival[dst])
                t0 = time.perf_counter_ns()
                out = a.advance()
                clock[dst] += time.perf_counter_ns() - t0
                queue += [(clock[dst], codec.encode(m)) for m in out]
        return [a.result for a in self.agents], [c * 1e-6 for c in clock]  # type: ignore[misc]


def simulate(scenario: Scenario, cfg: Config, controller: str, progress: Callable[[int, int], None] | None = None,
             solve_log: dict[int, list[float]] | None = None) -> SimOutcome:
    """Closed-loop run of ``controller`` ("scdmpc" or "cmpc") on ``scenario``; see module docstring.

    progress(done_steps, total_steps) is called after every step; solve_log, if given, collects
    every OCP solve time [s] by number of vehicles in the OCP.
    """
    paths = scenario.paths(cfg)
    model = VehicleModel(cfg.vehicle)
    dt_s = cfg.controller.dt_s
    dt_ns = int(round(dt_s * 1e9))
    plant = Plant(model, np.array(scenario.starts), dt_s / cfg.sim.plant_substeps, cfg.sim.command_timeout_s)
    metrics = RunMetrics(cfg, scenario, paths, controller)
    n_steps = int(round(cfg.sim.duration_s / dt_s))
    if controller == "scdmpc":
        bank = SolverBank(model, cfg, solve_log)  # agents share built solvers: same problems, built once per process
        bank.prebuild(min(scenario.n, cfg.coupling.max_degree + 1))
        agents = [ScdmpcAgent(i, paths, cfg, bank) for i in range(scenario.n)]
        bus = InProcessBus(agents)
    elif controller == "cmpc":
        central = CentralController(paths, cfg, solve_log)
    else:
        raise ValueError(f"unknown controller {controller!r}")
    trajectory = [plant.states.copy()]
    for step in range(n_steps):
        t_ns = step * dt_ns
        states_msg = VehicleStates(sender="lab", step=step, sim_time_ns=t_ns, states=plant.states.copy())
        if controller == "scdmpc":
            results, clocks = bus.run_step(states_msg)
            step_ms = max(clocks)
        else:
            results = central.step(states_msg)
            step_ms = None
        for r in results:
            plant.apply(r.command, t_ns)
        states_before = plant.states.copy()
        substates = plant.advance(t_ns, dt_ns)
        step_metrics = [r.metrics for r in results] if controller == "scdmpc" else [results[0].metrics]
        metrics.record_step(step, step * dt_s, states_before, substates, [r.plan for r in results], step_metrics, step_ms)
        trajectory.append(plant.states.copy())
        if progress:
            progress(step + 1, n_steps)
        if metrics.check_formation((step + 1) * dt_s, plant.states) and cfg.sim.stop_at_formation:
            break
    return SimOutcome(summary=metrics.summary(scenario.seed), metrics=metrics, trajectory=np.array(trajectory),
                      messages=bus.messages if controller == "scdmpc" else 0)
