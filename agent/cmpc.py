"""Centralized MPC (CMPC) baseline: one OCP over all vehicles, same model, costs and constraints.

Every pair of vehicles is coupled (safety distance at every prediction step), every weight is 1.
It implements :class:`agent.controller.Controller` as the central node: :meth:`begin_step` decides
the step at once (one command per vehicle), no protocol message is ever sent or received.
"""

from __future__ import annotations

import time

import numpy as np

from agent.controller import Status, StepResult, plan_command, states_at_step
from agent.feasibility import check_plans
from agent.ocp import MultiVehicleOcp, SolveLog
from agent.protocol import braking_plan, shifted_plan, shifted_warm_start
from agent.solvers import SolverSource
from common.config import Config
from common.messages import AgentMetrics, PlanMessage, VehicleStates
from common.model import VehicleModel
from common.nodes import CENTRAL
from common.scenario import FleetReferences, ReferencePath


class CentralController:
    """The CMPC controller for all vehicles of a scenario."""

    def __init__(self, paths: list[ReferencePath], cfg: Config, solve_log: SolveLog | None = None):
        self.node = CENTRAL
        self.cfg = cfg
        self.n = len(paths)
        self.vehicles = tuple(range(self.n))
        self.model = VehicleModel(cfg.vehicle)
        self.refs = FleetReferences(paths, cfg.vehicle.max_speed_mps)
        self.ocp = MultiVehicleOcp(self.model, cfg.controller, self.n, None, 0,
                                   source=SolverSource.from_config(cfg.controller))
        self.solver_effort = 0.0  # the solver work (OcpResult.work) of every solve so far (the modelled time)
        if solve_log is not None:
            self.ocp.solve_log = solve_log.setdefault(self.n, [])
        self.n_p, self.dt_s = cfg.controller.horizon_steps, cfg.controller.dt_s
        self._prev: np.ndarray | None = None  # (N, N_p + 1, 5) last applied plans
        self.result: StepResult | None = None
        self.step = -1

    def begin_step(self, states_msg: VehicleStates, deadline_ns: int | None = None) -> list[PlanMessage]:
        """One CMPC step, decided at once (no deadline applies: nothing is waited for)."""
        self.step = states_msg.step
        self.result = self._solve_step(states_msg)
        return []

    def receive(self, msg: PlanMessage) -> list[PlanMessage]:
        """CMPC has no neighbours: protocol messages are ignored."""
        return []

    def advance(self, now_ns: int | None = None) -> list[PlanMessage]:
        return []

    def abort_step(self, reason: str) -> list[PlanMessage]:
        return []  # the step is decided within begin_step

    def status(self) -> Status:
        decided = self.result is not None
        return Status(self.step, decided, "decided" if decided else "idle", 0, 0, (), ())

    def neighbours_at(self, states: VehicleStates) -> tuple[int, ...]:
        return ()

    def _solve_step(self, states_msg: VehicleStates) -> StepResult:
        t0 = time.perf_counter_ns()
        states_msg = states_at_step(states_msg, self.model)
        states = np.asarray(states_msg.states, dtype=float)
        self.refs.update(states, states_msg.sim_time_ns * 1e-9)
        refs = np.array([self.refs.trajectory(j, self.n_p, self.dt_s) for j in range(self.n)])
        warm = None if self._prev is None else np.array(  # None: the OCP's default guess, along the references
            [shifted_warm_start(self.model, states[j], self._prev[j], self.dt_s) for j in range(self.n)])
        res = self.ocp.solve(states, refs, np.ones(self.n), None, warm)
        self.solver_effort += res.work
        feasible = res.success or self._plans_safe(res.states)
        if feasible:
            plans = res.states
        elif self._prev is not None:
            plans = np.array([shifted_plan(p, self.model, self.dt_s) for p in self._prev])
            plans[:, 0] = states
        else:
            plans = np.array([braking_plan(states[j], self.model, self.n_p, self.dt_s) for j in range(self.n)])
        self._prev = plans
        metrics = AgentMetrics(sender=int(CENTRAL.wire), step=states_msg.step, computation_time_ns=time.perf_counter_ns() - t0,
                               solver_time_ns=int(res.solve_time_s * 1e9), sync_rounds=0, outer_iterations=1,
                               solver_failures=0 if res.success else 1, fallback=not feasible, deadline_missed=False,
                               inconsistency_m=0.0, neighbours=(), status="ok" if feasible else "infeasible")
        commands = tuple(plan_command(CENTRAL, states_msg.step, j, states_msg.sim_time_ns, self.dt_s, plans[j],
                                      not feasible) for j in range(self.n))
        return StepResult(commands=commands, metrics=metrics, plans={j: plans[j] for j in range(self.n)}, copies={})

    def _plans_safe(self, plans: np.ndarray) -> bool:
        """An unconverged solution is still used if it passes the same check as synchronized plans."""
        pairs = [(a, b) for a in range(self.n) for b in range(a + 1, self.n)]
        return check_plans(dict(enumerate(plans)), pairs, self.model, self.cfg.controller).ok
