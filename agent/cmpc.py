"""Centralized MPC (CMPC) baseline: one OCP over all vehicles, same model, costs and constraints.

Every pair of vehicles is coupled (safety distance at every prediction step), every weight is 1.
:meth:`CentralController.step` takes the state list and returns one command per vehicle.
"""

from __future__ import annotations

import time

import numpy as np

from agent.feasibility import check_plans
from agent.ocp import MultiVehicleOcp
from agent.protocol import StepResult, braking_plan, shifted_plan
from common.config import Config
from common.messages import AgentMetrics, Command, VehicleStates
from common.model import SPEED, STEER, VehicleModel
from common.scenario import FleetReferences, ReferencePath

CENTRAL_ID = -1


class CentralController:
    """The CMPC controller for all vehicles of a scenario."""

    def __init__(self, paths: list[ReferencePath], cfg: Config, solve_log: dict[int, list[float]] | None = None):
        self.cfg = cfg
        self.n = len(paths)
        self.model = VehicleModel(cfg.vehicle)
        self.refs = FleetReferences(paths, cfg.vehicle.max_speed_mps)
        self.ocp = MultiVehicleOcp(self.model, cfg.controller, self.n, None, 0)
        if solve_log is not None:
            self.ocp.solve_times_s = solve_log.setdefault(self.n, [])
        self.n_p, self.dt_s = cfg.controller.horizon_steps, cfg.controller.dt_s
        self._prev: np.ndarray | None = None  # (N, N_p + 1, 5) last applied plans

    def step(self, states_msg: VehicleStates) -> list[StepResult]:
        """One CMPC step; result k is vehicle k's command, all with the same (central) metrics."""
        t0 = time.perf_counter_ns()
        states = np.asarray(states_msg.states, dtype=float)
        self.refs.update(states, states_msg.sim_time_ns * 1e-9)
        refs = np.array([self.refs.trajectory(j, self.n_p, self.dt_s) for j in range(self.n)])
        if self._prev is None:
            warm = None  # the OCP's default guess: along the references
        else:
            warm = []
            for j in range(self.n):
                prev = self._prev[j]
                inputs = np.clip(np.vstack([prev[2:, SPEED:STEER + 1], prev[-1:, SPEED:STEER + 1]]),
                                 self.model.input_lower, self.model.input_upper)
                warm.append(self.model.rollout(states[j], inputs, self.dt_s))
            warm = np.array(warm)
        res = self.ocp.solve(states, refs, np.ones(self.n), None, warm)
        feasible = res.success or self._plans_safe(res.states)
        if feasible:
            plans = res.states
        elif self._prev is not None:
            plans = np.array([shifted_plan(p, self.model, self.dt_s) for p in self._prev])
            plans[:, 0] = states
        else:
            plans = np.array([braking_plan(states[j], self.model, self.n_p, self.dt_s) for j in range(self.n)])
        self._prev = plans
        compute_ns = time.perf_counter_ns() - t0
        dt_ns = int(round(self.dt_s * 1e9))
        metrics = AgentMetrics(sender=CENTRAL_ID, step=states_msg.step, computation_time_ns=compute_ns,
                               solver_time_ns=int(res.solve_time_s * 1e9), sync_rounds=0, outer_iterations=1,
                               solver_failures=0 if res.success else 1, fallback=not feasible, deadline_missed=False,
                               inconsistency_m=0.0, neighbours=(), status="ok" if feasible else "infeasible")
        out = []
        for j in range(self.n):
            cmd = Command(sender=CENTRAL_ID, step=states_msg.step, vehicle_id=j, start_time_ns=states_msg.sim_time_ns,
                          dt_ns=dt_ns, inputs=plans[j, 1:, SPEED:STEER + 1].copy(), plan=plans[j].copy(),
                          fallback=not feasible)
            out.append(StepResult(command=cmd, metrics=metrics, plan=plans[j], copies={}))
        return out

    def _plans_safe(self, plans: np.ndarray) -> bool:
        """An unconverged solution is still used if it passes the same check as synchronized plans."""
        pairs = [(a, b) for a in range(self.n) for b in range(a + 1, self.n)]
        return check_plans(dict(enumerate(plans)), pairs, self.model, self.cfg.controller).ok
