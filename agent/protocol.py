"""The SCDMPC protocol of one agent (paper Alg. 3 with Alg. 1 and 2), as a pure state machine.

No transport, clock or file inside: :meth:`ScdmpcAgent.begin_step` takes the lab's state list,
:meth:`ScdmpcAgent.receive` takes neighbours' :class:`PlanMessage` s, :meth:`ScdmpcAgent.advance`
does all the work that the messages received so far allow and returns the messages to send. When
the step is decided, :attr:`ScdmpcAgent.result` holds the command and the metrics. The in-process
simulation and the networked agent process drive the same object.

One step, for agent i (DESIGN.md §3.3-3.5):

1. derive the coupling graph from the state list (every agent derives the same graph), V_i, E_i,
   and the obstacles (non-neighbours within reach, predicted at their current input);
2. solve the local OCP for V_i (outer iteration 0: path references);
3. SYNC phase, rounds r = 0, 1, ...: send the copies, receive the neighbours' copies of round r,
   average (:mod:`agent.sync`; ``owner`` rule: exact agreement after two rounds, ``metropolis``:
   geometric convergence). Each message carries ``consistent``: the sender's own vehicle's
   copies (all of which the sender hears) agreed within tolerance. Agent i stops when every
   vehicle of V_i is flagged consistent and sends a last message marked ``final``; a neighbour
   that is still iterating keeps using the final values. Averaging is a convex combination, so
   copies that agree stay in agreement: early stopping cannot break consistency. After
   ``max_sync_rounds`` an agent stops anyway (not consistent).
4. check feasibility of the synchronized plans (safety on E_i, limits, dynamics);
5. DECISION phase: flood the OR of "infeasible or inconsistent" for D rounds, D the diameter of
   the agent's component of the graph (known to all), so that every agent of a component takes
   the same decision;
6. if all is well, apply the synchronized own plan; else, if outer iterations remain, solve again
   with the synchronized plans as references and a safety margin grown by one ``safety_margin_m``
   (averaging safe plans loses part of the margin; tightening absorbs it) and go to 3; else every
   agent of the component falls back to braking at the acceleration limit, steering held (the
   previous plans were coordinated with the previous neighbours only).

A deadline (real time) is checked with the ``now_ns`` given to :meth:`advance`: past it, the agent
stops waiting and falls back. Missing messages are therefore never fatal. An agent that gives up a
step (deadline, a neighbour gone) sends an abort notice; its neighbours fall back too and pass the
notice on, so no agent of the component waits for a message that will not come.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace

import numpy as np

from agent.feasibility import check_plans
from agent.ocp import MultiVehicleOcp, reference_guess
from agent.sync import average, metropolis_weights, owner_weights, spread, unwrap_like
from common.config import Config
from common.graph import CouplingGraph, coupling_graph
from common.messages import PHASE_ABORT, PHASE_DECISION, PHASE_SYNC, AgentMetrics, Command, PlanMessage, VehicleStates
from common.model import SPEED, STEER, VehicleModel, brake_speed
from common.scenario import FleetReferences, ReferencePath


@dataclass
class StepResult:
    """What one step produced: the command for the own vehicle and the metrics."""

    command: Command
    metrics: AgentMetrics
    plan: np.ndarray  # (N_p + 1, 5) the own plan that is applied
    copies: dict[int, np.ndarray]  # final synchronized copies of every vehicle of V_i


class SolverBank:
    """One OCP per (number of vehicles, number of obstacle slots), built once and reused.

    A problem without obstacles nearby gets a solver without obstacle slots: parked, unused slots
    cost 25 % of the solve time (measured: 4 vehicles, median 8.1 ms with two slots, 6.1 ms without).
    """

    def __init__(self, model: VehicleModel, cfg: Config, solve_log: dict[int, list[float]] | None = None):
        self.model, self.cfg = model, cfg
        self.solve_log = solve_log  # if given: vehicles -> every solve time [s] (benchmarks)
        self._ocps: dict[tuple[int, int], MultiVehicleOcp] = {}

    def get(self, m: int, n_obstacles: int = 0) -> MultiVehicleOcp:
        key = (m, min(n_obstacles, self.cfg.controller.obstacle_slots))
        if key not in self._ocps:
            ocp = MultiVehicleOcp(self.model, self.cfg.controller, m, None, key[1])
            if self.solve_log is not None:
                ocp.solve_times_s = self.solve_log.setdefault(m, [])
            self._ocps[key] = ocp
        return self._ocps[key]

    def prebuild(self, max_vehicles: int) -> float:
        """Build every solver for 1..max_vehicles vehicles now (start-up); returns the seconds it took."""
        t0 = time.perf_counter()
        for m in range(1, max_vehicles + 1):
            for k in range(self.cfg.controller.obstacle_slots + 1):
                self.get(m, k)
        return time.perf_counter() - t0


def predict_constant_input(model: VehicleModel, state: np.ndarray, steps: int, dt_s: float) -> np.ndarray:
    """Positions (steps, 2) of a vehicle that keeps its current input, for k = 1..steps."""
    inputs = np.repeat(state[None, SPEED:STEER + 1], steps, axis=0)
    return model.rollout(state, inputs, dt_s)[1:, :2]


def shifted_plan(plan: np.ndarray, model: VehicleModel, dt_s: float) -> np.ndarray:
    """The plan (T+1, 5) advanced by one period: drop the first state, extend by braking."""
    rate = model.input_rate_limit(dt_s)
    last = plan[-1]
    u = np.array([max(last[SPEED] - rate[0], min(0.0, last[SPEED])), last[STEER]])
    extra = model.step(last, u, dt_s)
    return np.vstack([plan[1:], extra[None, :]])


def braking_plan(state: np.ndarray, model: VehicleModel, steps: int, dt_s: float) -> np.ndarray:
    """Plan (steps+1, 5) that brakes from the current state at the acceleration limit, steering held."""
    rate = model.input_rate_limit(dt_s)
    inputs = np.empty((steps, 2))
    v = state[SPEED]
    for k in range(steps):
        v = brake_speed(v, rate[0])
        inputs[k] = (v, state[STEER])
    return model.rollout(state, inputs, dt_s)


@dataclass
class _Phase:
    """Bookkeeping of one phase (sync or decision) of one outer iteration."""

    round: int = 0
    done: bool = False
    final_from: dict[int, PlanMessage] = field(default_factory=dict)


class ScdmpcAgent:
    """Agent ``agent_id`` of the SCDMPC protocol; see the module docstring."""

    def __init__(self, agent_id: int, paths: list[ReferencePath], cfg: Config, solvers: SolverBank | None = None):
        self.id = agent_id
        self.cfg = cfg
        self.model = VehicleModel(cfg.vehicle)
        self.solvers = solvers or SolverBank(self.model, cfg)
        self.refs = FleetReferences(paths, cfg.vehicle.max_speed_mps)
        self.n_p = cfg.controller.horizon_steps
        self.dt_s = cfg.controller.dt_s
        self._prev_copies: dict[int, np.ndarray] = {}
        self.result: StepResult | None = None
        self._inbox: dict[tuple[int, int, int], dict[int, PlanMessage]] = {}
        self._aborts: set[int] = set()  # steps for which a neighbour sent an abort notice
        self.step = -1

    # -- public API ------------------------------------------------------------------------
    def begin_step(self, states_msg: VehicleStates, deadline_ns: int | None = None) -> list[PlanMessage]:
        """Start step ``states_msg.step``: graph, references, first solve; returns round-0 messages."""
        t0 = time.perf_counter_ns()
        self.step = states_msg.step
        self.result = None
        self.deadline_ns = deadline_ns
        self._inbox = {k: v for k, v in self._inbox.items() if k[0] == self.step}
        self._aborts = {k for k in self._aborts if k >= self.step}
        states = np.asarray(states_msg.states, dtype=float)
        self.states = states
        self.refs.update(states, states_msg.sim_time_ns * 1e-9)
        cc = self.cfg.coupling
        self.graph: CouplingGraph = coupling_graph(states[:, :2], cc.radius_m, cc.max_degree,
                                                   states_msg.controlled_mask())
        self.nodes = self.graph.subgraph_nodes(self.id)  # V_i, sorted
        self.neighbours = self.graph.neighbours(self.id)
        # E_i, on which the synchronized plans are checked. The OCP enforces the safety distance between
        # every two vehicles of V_i (a superset of E_i: my neighbours are near me, and one solver per |V_i|
        # then serves every sub-graph shape); a pair of my neighbours that is not coupled is not checked
        # here, because neither of the two plans it (each sees the other as an obstacle instead).
        self.edges = self.graph.subgraph_edges(self.id)
        self.diameter = self.graph.component_diameter(self.id)
        if self.cfg.controller.sync_rule == "metropolis":
            self.weights = {j: metropolis_weights(self.graph, self.id, j) for j in self.nodes}
        self.obstacles = self._obstacles(states)
        self.outer = 0
        self.solver_time_ns = 0
        self.solver_failures = 0
        self.sync_rounds = 0
        self.compute_ns = 0
        self.references = {j: self.refs.trajectory(j, self.n_p, self.dt_s) for j in self.nodes}
        self.sim_time_ns = states_msg.sim_time_ns
        out = self._start_outer()
        self.compute_ns += time.perf_counter_ns() - t0
        if self.result is not None:
            self._stamp_time()
            return out
        return out + self.advance()

    def receive(self, msg: PlanMessage) -> None:
        """Buffer a neighbour's message (any round, any order); messages of other steps are ignored."""
        if msg.step < self.step or msg.sender not in self.neighbours and msg.step == self.step:
            return
        if msg.phase == PHASE_ABORT:
            self._aborts.add(msg.step)
            return
        self._inbox.setdefault((msg.step, msg.outer, msg.phase), {})
        key = (msg.step, msg.outer, msg.phase)
        # keep every round: store by (sender, round) in a nested dict
        self._inbox[key][(msg.sender, msg.round)] = msg  # type: ignore[index]

    def advance(self, now_ns: int | None = None) -> list[PlanMessage]:
        """Do everything the received messages allow; returns the messages to send now."""
        if self.result is not None:
            return []
        t0 = time.perf_counter_ns()
        out: list[PlanMessage] = []
        if self.step in self._aborts:
            out += self.abort_step("neighbour aborted")
        progressed = True
        while progressed and self.result is None:
            progressed = False
            if not self.sync.done:
                msgs = self._round_messages(PHASE_SYNC, self.sync)
                if msgs is not None:
                    out += self._sync_round(msgs)
                    progressed = True
            elif not self.decision.done:
                msgs = self._round_messages(PHASE_DECISION, self.decision)
                if msgs is not None:
                    out += self._decision_round(msgs)
                    progressed = True
        if self.result is None and now_ns is not None and self.deadline_ns is not None and now_ns > self.deadline_ns:
            self._finish(apply=False, deadline_missed=True)
            out.append(self._message(PHASE_ABORT, 0))  # neighbours still waiting for me stop waiting
        self.compute_ns += time.perf_counter_ns() - t0
        if self.result is not None:
            self._stamp_time()
        return out

    @property
    def waiting_for(self) -> list[int]:
        """Neighbours whose message of the current round has not arrived (for diagnostics)."""
        if self.result is not None:
            return []
        phase, ph = (PHASE_SYNC, self.sync) if not self.sync.done else (PHASE_DECISION, self.decision)
        have = self._inbox.get((self.step, self.outer, phase), {})
        return [q for q in self.neighbours if (q, ph.round) not in have and q not in ph.final_from]

    # -- internals --------------------------------------------------------------------------
    def _obstacles(self, states: np.ndarray) -> np.ndarray:
        slots = self.cfg.controller.obstacle_slots
        if slots == 0:
            return np.zeros((0, self.n_p, 2))
        me = states[self.id, :2]
        others = [(float(np.hypot(*(states[j, :2] - me))), j) for j in range(len(states)) if j not in self.nodes]
        near = sorted((d, j) for d, j in others if d < self.cfg.coupling.obstacle_radius_m)[:slots]
        return np.array([predict_constant_input(self.model, states[j], self.n_p, self.dt_s) for _, j in near]).reshape(
            -1, self.n_p, 2)

    def _warm_start(self, j: int) -> np.ndarray:
        """Previous synchronized copy of j shifted by one step (neighbours that were coupled share it),
        else a guess along j's reference (the same for every agent)."""
        z0 = self.states[j]
        prev = self._prev_copies.get(j)
        if prev is None:
            return reference_guess(z0[None], self.references[j][None])[0]
        inputs = np.vstack([prev[2:, SPEED:STEER + 1], prev[-1:, SPEED:STEER + 1]])
        lo, hi = self.model.input_lower, self.model.input_upper
        return self.model.rollout(z0, np.clip(inputs, lo, hi), self.dt_s)

    def _solve(self) -> None:
        nodes = self.nodes
        own_first = [self.id] + [j for j in nodes if j != self.id]  # slot 0 is the own vehicle (obstacles)
        order = {j: k for k, j in enumerate(own_first)}
        ocp = self.solvers.get(len(nodes), len(self.obstacles))
        z0 = np.array([self.states[j] for j in own_first])
        refs = np.array([self.references[j] for j in own_first])
        w = np.array([1.0 if j == self.id else self.cfg.controller.neighbour_weight for j in own_first])
        warm = np.array([self._warm[j] for j in own_first])
        # constraint tightening: averaging two safe plans can lose part of the margin, so every outer
        # iteration adds one more margin; the synchronized plans are checked against d_safe itself
        margin = self.cfg.controller.safety_margin_m * (1 + self.outer)
        res = ocp.solve(z0, refs, w, self.obstacles, warm, margin_m=margin)
        self.solver_time_ns += int(res.solve_time_s * 1e9)
        if not res.success:
            self.solver_failures += 1
        self.solve_ok = res.success
        self.copies = {j: res.states[order[j]] for j in nodes}

    def _start_outer(self) -> list[PlanMessage]:
        if self.outer == 0:
            self._warm = {j: self._warm_start(j) for j in self.nodes}
        else:  # warm-start from, and track, the synchronized plans
            self._warm = dict(self.copies)
            self.references = {j: np.column_stack([c[1:, :3], c[1:, SPEED]]) for j, c in self.copies.items()}
        self._solve()
        self.sync = _Phase()
        self.decision = _Phase()
        self.consistent_own = False
        if not self.neighbours:
            self.sync.done = True
            self.consistent_own = True
            return self._after_sync()
        return [self._message(PHASE_SYNC, 0, consistent=False)]

    def _message(self, phase: int, rnd: int, *, consistent: bool = False, infeasible: bool = False,
                 final: bool = False) -> PlanMessage:
        ids = np.array(self.nodes, dtype=np.int64)  # also the recipients (all but me), in both phases
        plans = np.array([self.copies[j] for j in self.nodes]) if phase == PHASE_SYNC and hasattr(self, "copies") \
            else np.zeros((0, self.n_p + 1, 5))
        return PlanMessage(sender=self.id, step=self.step, outer=self.outer, round=rnd, phase=phase, vehicle_ids=ids,
                           plans=plans, final=final, consistent=consistent, infeasible=infeasible)

    def _round_messages(self, phase: int, ph: _Phase) -> dict[int, PlanMessage] | None:
        """Messages of the current round from every neighbour (final ones stand in), or None."""
        box = self._inbox.get((self.step, self.outer, phase), {})
        got: dict[int, PlanMessage] = {}
        for q in self.neighbours:
            if q in ph.final_from:
                got[q] = ph.final_from[q]
                continue
            msg = box.get((q, ph.round))  # type: ignore[call-overload]
            if msg is None:
                return None
            if msg.final:
                ph.final_from[q] = msg
            got[q] = msg
        return got

    def _sync_round(self, msgs: dict[int, PlanMessage]) -> list[PlanMessage]:
        ph = self.sync
        heard: dict[int, dict[int, np.ndarray]] = {j: {self.id: self.copies[j]} for j in self.nodes}
        for q, msg in msgs.items():
            for j, plan in zip(msg.vehicle_ids.tolist(), msg.plans):
                if j in heard:
                    heard[j][q] = plan
        if self.cfg.controller.sync_rule == "owner":
            return self._owner_round(heard)
        # own vehicle: every holder of a copy of me is my neighbour, so I see the true spread
        self.consistent_own = spread([heard[self.id][q] for q in sorted(heard[self.id])]) <= self.cfg.controller.sync_tolerance
        flagged = all(msgs[q].consistent for q in self.neighbours) and self.consistent_own
        ph.round += 1
        self.sync_rounds += 1
        if flagged or ph.round > self.cfg.controller.max_sync_rounds:
            ph.done = True
            self.sync_converged = flagged
            if flagged and self.cfg.controller.sync_rule == "owner":
                # agreement within tolerance may come before the owner's mean was adopted (round 2); take
                # each neighbour's own copy now so that every copy equals the plan its owner applies
                for q in self.neighbours:
                    self.copies[q] = heard[q][q]
            return [self._message(PHASE_SYNC, ph.round, consistent=self.consistent_own, final=True)] + self._after_sync()
        for j in self.nodes:  # every holder in S_ij is a neighbour of mine, so every weight has its copy
            self.copies[j] = average(heard[j], self.weights[j], self.id)
        return [self._message(PHASE_SYNC, ph.round, consistent=self.consistent_own)]

    def _owner_round(self, heard: dict[int, dict[int, np.ndarray]]) -> list[PlanMessage]:
        """Owner rule in two message rounds, exact: no tolerance and no termination flags needed.

        After round 0 every agent has every copy of its own vehicle (all holders are neighbours): it
        sets its own copy to their mean and sends round 1, marked final. After round 1 every agent
        adopts each neighbour's own copy. Every copy of a vehicle then *is* its owner's plan.
        """
        ph = self.sync
        self.sync_rounds += 1
        if ph.round == 0:
            self.copies[self.id] = average(heard[self.id], owner_weights(self.graph, self.id, self.id, 1), self.id)
            ph.round = 1
            return [self._message(PHASE_SYNC, 1, consistent=True, final=True)]
        for q in self.neighbours:
            self.copies[q] = heard[q][q]
        ph.done = True
        self.sync_converged = True
        self.consistent_own = True
        return self._after_sync()

    def _after_sync(self) -> list[PlanMessage]:
        if not self.neighbours:
            self.sync_converged = True
        feas = check_plans(self.copies, list(self.edges), self.model, self.cfg.controller)
        self.feasibility = feas
        self.flag = (not feas.ok) or (not self.sync_converged)
        if self.diameter == 0:
            self.decision.done = True
            return self._decide()
        return [self._message(PHASE_DECISION, 0, infeasible=self.flag)]

    def _decision_round(self, msgs: dict[int, PlanMessage]) -> list[PlanMessage]:
        ph = self.decision
        self.flag = self.flag or any(m.infeasible for m in msgs.values())
        ph.round += 1
        if ph.round >= self.diameter:
            ph.done = True
            return self._decide()
        return [self._message(PHASE_DECISION, ph.round, infeasible=self.flag)]

    def _decide(self) -> list[PlanMessage]:
        if not self.flag:
            self._finish(apply=True)
            return []
        if self.outer + 1 < self.cfg.controller.max_outer_iterations:
            self.outer += 1
            return self._start_outer()
        self._finish(apply=False)
        return []

    def _inconsistency(self) -> float:
        """Largest position gap between my copy of a neighbour and the neighbour's own latest copy."""
        worst = 0.0
        for q in self.neighbours:
            msg = self.sync.final_from.get(q)
            if msg is None:
                box = self._inbox.get((self.step, self.outer, PHASE_SYNC), {})
                rounds = [m for (s, r), m in box.items() if s == q]  # type: ignore[misc]
                msg = max(rounds, key=lambda m: m.round) if rounds else None
            if msg is None:
                continue
            ids = msg.vehicle_ids.tolist()
            if q in ids:
                theirs = msg.plans[ids.index(q)]
                worst = max(worst, float(np.hypot(*(theirs[:, :2] - self.copies[q][:, :2]).T).max()))
        return worst

    def abort_step(self, reason: str) -> list[PlanMessage]:
        """Give up the current step (a neighbour is gone or aborted): fall back now, report ``reason``.

        Returns the abort notice for the neighbours, who then abort too: the component's plans are
        void once one member is missing, and nobody waits for a message that will not come.
        """
        if self.result is not None or self.step < 0:
            return []
        self._finish(apply=False, status=reason)
        self._stamp_time()
        return [self._message(PHASE_ABORT, 0)]

    def _finish(self, apply: bool, deadline_missed: bool = False, status: str | None = None) -> None:
        if apply:
            plan = unwrap_like(self.copies[self.id], self.copies[self.id])
            self._prev_copies = {j: c.copy() for j, c in self.copies.items()}
            fallback = False
        else:
            # Every agent of the component falls back together. The previous plans were coordinated
            # only with the previous neighbours, and the graph may have changed since (measured: shifted
            # previous plans of newly coupled pairs came within 0.14 m), so the fallback brakes.
            plan = braking_plan(self.states[self.id], self.model, self.n_p, self.dt_s)
            # keep the last synchronized copies as warm start: a cold start after a fallback costs
            # outer iterations, and in real time that makes the next deadline harder to meet
            fallback = True
        inconsistency = self._inconsistency() if apply and self.neighbours else 0.0
        dt_ns = int(round(self.dt_s * 1e9))
        command = Command(sender=self.id, step=self.step, vehicle_id=self.id, start_time_ns=self.sim_time_ns,
                          dt_ns=dt_ns, inputs=plan[1:, SPEED:STEER + 1].copy(), plan=plan.copy(), fallback=fallback)
        status = status or ("ok" if apply else ("deadline" if deadline_missed else "infeasible"))
        metrics = AgentMetrics(sender=self.id, step=self.step, computation_time_ns=0, solver_time_ns=self.solver_time_ns,
                               sync_rounds=self.sync_rounds, outer_iterations=self.outer + 1,
                               solver_failures=self.solver_failures, fallback=fallback, deadline_missed=deadline_missed,
                               inconsistency_m=inconsistency, neighbours=tuple(self.neighbours), status=status)
        self.result = StepResult(command=command, metrics=metrics, plan=plan,
                                 copies={j: c.copy() for j, c in self.copies.items()})

    def _stamp_time(self) -> None:
        if self.result is not None:
            self.result.metrics = replace(self.result.metrics, computation_time_ns=self.compute_ns)
