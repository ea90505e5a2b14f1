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
from collections.abc import Callable
from dataclasses import dataclass, field, replace

import numpy as np

from agent.controller import Status, StepResult, plan_command, states_at_step
from agent.feasibility import Feasibility, check_plans
from agent.ocp import MultiVehicleOcp, SolveLog, reference_guess
from agent.solvers import SolverSource, problem_descriptor
from agent.sync import average, metropolis_weights, owner_weights, spread, unwrap_like
from common.config import Config
from common.graph import CouplingGraph, coupling_graph
from common.messages import (
    PHASE_ABORT,
    PHASE_DECISION,
    PHASE_SYNC,
    AgentMetrics,
    PlanMessage,
    VehicleStates,
)
from common.model import SPEED, STEER, VehicleModel, brake_speed
from common.nodes import Node
from common.scenario import FleetReferences, ReferencePath


class SolverBank:
    """One OCP per (number of vehicles, number of obstacle slots), built once and reused.

    A problem without obstacles nearby gets a solver without obstacle slots: parked, unused slots
    cost 25 % of the solve time (measured: 4 vehicles, median 8.1 ms with two slots, 6.1 ms without).
    """

    def __init__(self, model: VehicleModel, cfg: Config, solve_log: SolveLog | None = None):
        self.model, self.cfg = model, cfg
        self.solve_log = solve_log  # if given: vehicles -> every solve (benchmarks)
        self._ocps: dict[tuple[int, int, bool], MultiVehicleOcp] = {}
        self.source = SolverSource.from_config(cfg.controller)  # interpreted or compiled (agent/solvers.py)
        self.build_ns = 0  # wall time spent building solvers so far (see work_clock_ns)
        self.shared = False  # several agents use it (one process): its OCPs give a problem solved just before again

    def share(self) -> SolverBank:
        """Mark the bank as used by several agents of one process (the in-process simulation): the members of a cluster
        solved alike then get the one solve of their identical problem (:meth:`MultiVehicleOcp._run`); an agent process's
        own bank never sees a problem twice, and does not look for one."""
        self.shared = True
        for ocp in self._ocps.values():
            ocp.remember_solves = True
        return self

    def slots(self, m: int, tube: bool = False) -> int:
        """Obstacle slots of an m-vehicle problem (the committed variant's tube OCP: its hard slots)."""
        cc = self.cfg.controller
        return cc.committed_slots if tube else cc.obstacle_slots

    def get(self, m: int, n_obstacles: int = 0, tube: bool = False) -> MultiVehicleOcp:
        """The m-vehicle OCP with room for ``n_obstacles`` (at most its slots); tube: the committed
        variant's single-vehicle OCP with a tube and hard obstacles."""
        slots = min(n_obstacles, self.slots(m, tube))
        if tube and slots:  # the committed variant's OCPs come with no or all slots (unused ones parked): half
            slots = self.slots(m, tube)  # as many solvers to build at start-up (agents are ready sooner)
        key = (m, slots, tube)
        if key not in self._ocps:
            t0 = time.perf_counter_ns()
            descriptor = self.descriptor(*key) if self.source.mode != "off" else None
            ocp = MultiVehicleOcp(self.model, self.cfg.controller, m, None, key[1], tube=tube, source=self.source,
                                  descriptor=descriptor)
            if self.solve_log is not None:
                ocp.solve_log = self.solve_log.setdefault(m, [])
            ocp.remember_solves = self.shared
            self._ocps[key] = ocp
            self.build_ns += time.perf_counter_ns() - t0
        return self._ocps[key]

    def serves(self, cfg: Config) -> bool:
        """Whether this bank's solvers are those of ``cfg`` (every setting that enters a problem, and how solvers are
        built, in its controller and vehicle sections), so that a run of ``cfg`` may use them."""
        return cfg.controller == self.cfg.controller and cfg.vehicle == self.cfg.vehicle

    def work_clock_ns(self) -> int:
        """``time.perf_counter_ns()`` less the time spent building solvers, plus the solve time of the results its
        solvers gave again (:meth:`MultiVehicleOcp._run`): what an agent's computation is timed with, so that a step
        that builds a solver on first use (the in-process simulation's bank is built lazily) is not charged for the
        build, and an agent that gets the result another agent of the process solved (a cluster solved alike by its
        members) is charged for the solve it stands for."""
        return time.perf_counter_ns() - self.build_ns + sum(o.replayed_ns for o in self._ocps.values())

    def descriptor(self, m: int, slots: int, tube: bool) -> str:
        """The cheap name of problem (m, slots, tube) in the solver cache (:func:`agent.solvers.problem_descriptor`)."""
        controller = {k: v for k, v in self.cfg.controller.__dict__.items()
                      if k not in ("compiled_solvers", "solver_cache_dir", "solver_jit_flags")}
        return problem_descriptor({"m": m, "slots": slots, "tube": tube, "controller": controller,
                                   "vehicle": self.cfg.vehicle.__dict__}, self.source.flags)

    def cached(self, m: int, n_obstacles: int = 0, tube: bool = False) -> bool:
        """Whether the solver cache holds this problem's compiled solver (nothing built)."""
        slots = min(n_obstacles, self.slots(m, tube))
        if tube and slots:
            slots = self.slots(m, tube)
        return self.source.holds(self.descriptor(m, slots, tube))

    @staticmethod
    def for_fleet(cfg: Config, n_vehicles: int, solve_log: SolveLog | None = None,
                  on_built: Callable[[int, int], None] | None = None) -> SolverBank:
        """A bank with every solver an agent of an ``n_vehicles`` fleet can need, built now; ``on_built(done, total)``
        after each one (an agent's start-up progress)."""
        bank = SolverBank(VehicleModel(cfg.vehicle), cfg, solve_log)
        problems = SolverBank.fleet_problems(cfg, n_vehicles)
        for i, (m, k, tube) in enumerate(problems):
            bank.get(m, k, tube)
            if on_built is not None:
                on_built(i + 1, len(problems))
        return bank

    @staticmethod
    def fleet_problems(cfg: Config, n_vehicles: int) -> list[tuple[int, int, bool]]:
        """(vehicles, obstacle slots, tube) of every OCP an agent of an ``n_vehicles`` fleet can need."""
        cc = cfg.controller
        if cc.variant == "committed":
            top = min(n_vehicles, max(cc.committed_cluster_max, cc.committed_component_max))
            return [(m, k, True) for m in range(1, top + 1) for k in sorted({0, cc.committed_slots})]
        top = min(n_vehicles, cfg.coupling.max_degree + 1)
        return [(m, k, False) for m in range(1, top + 1) for k in range(cc.obstacle_slots + 1)]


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


def shifted_warm_start(model: VehicleModel, state: np.ndarray, prev: np.ndarray, dt_s: float) -> np.ndarray:
    """Warm start from the previous plan (T+1, 5): its inputs shifted by one period (the last one
    repeated), clipped to the limits, rolled out from the current state (both controllers use it)."""
    inputs = np.vstack([prev[2:, SPEED:STEER + 1], prev[-1:, SPEED:STEER + 1]])
    return model.rollout(state, np.clip(inputs, model.input_lower, model.input_upper), dt_s)


def braking_plan(state: np.ndarray, model: VehicleModel, steps: int, dt_s: float) -> np.ndarray:
    """Plan (steps+1, 5) that brakes from the current state at the acceleration limit, steering held."""
    rate = model.input_rate_limit(dt_s)
    inputs = np.empty((steps, 2))
    v = state[SPEED]
    for k in range(steps):
        v = brake_speed(v, rate[0])
        inputs[k] = (v, state[STEER])
    return model.rollout(state, inputs, dt_s)


class SingleVehicleAgent:
    """What every single-vehicle SCDMPC agent has (both variants): identity, model, solvers, references,
    horizon, and no result yet; ``replan``: its references re-plan a vehicle resting beside its goal."""

    def __init__(self, agent_id: int, paths: list[ReferencePath], cfg: Config, solvers: SolverBank | None,
                 replan: bool):
        self.id = agent_id
        self.node = Node.agent(agent_id)
        self.vehicles = (agent_id,)
        self.cfg = cfg
        self.model = VehicleModel(cfg.vehicle)
        self.solvers = solvers or SolverBank(self.model, cfg)
        self.refs = FleetReferences(paths, cfg.vehicle.max_speed_mps, replan=cfg if replan else None)
        self.n_p, self.dt_s = cfg.controller.horizon_steps, cfg.controller.dt_s
        self.result: StepResult | None = None
        self.solver_effort = 0.0  # the solver work (OcpResult.work) of every solve so far (the modelled time)


@dataclass
class _Phase:
    """Bookkeeping of one phase (sync or decision) of one outer iteration."""

    round: int = 0
    done: bool = False
    final_from: dict[int, PlanMessage] = field(default_factory=dict)


@dataclass
class StepState:
    """Everything agent i knows and has done in one step; created by :meth:`ScdmpcAgent.begin_step`."""

    step: int
    sim_time_ns: int
    deadline_ns: int | None
    states: np.ndarray  # (N, 5) the state list
    graph: CouplingGraph
    nodes: tuple[int, ...]  # V_i, sorted
    neighbours: tuple[int, ...]
    # E_i, on which the synchronized plans are checked. The OCP enforces the safety distance between
    # every two vehicles of V_i (a superset of E_i: my neighbours are near me, and one solver per |V_i|
    # then serves every sub-graph shape); a pair of my neighbours that is not coupled is not checked
    # here, because neither of the two plans it (each sees the other as an obstacle instead).
    edges: tuple[tuple[int, int], ...]
    diameter: int  # of my component: the rounds of the decision flood
    weights: dict[int, dict[int, float]]  # Metropolis coefficients per vehicle of V_i (empty for the owner rule)
    obstacles: np.ndarray  # (K', N_p, 2) non-neighbours predicted at their current input
    references: dict[int, np.ndarray]  # vehicle -> (N_p, 4) tracked in the current outer iteration
    outer: int = 0
    solver_time_ns: int = 0
    solver_failures: int = 0
    sync_rounds: int = 0
    compute_ns: int = 0
    warm: dict[int, np.ndarray] = field(default_factory=dict)
    copies: dict[int, np.ndarray] = field(default_factory=dict)  # my copies x_{i->j}, j in V_i
    sync: _Phase = field(default_factory=_Phase)
    decision: _Phase = field(default_factory=_Phase)
    consistent_own: bool = False  # my own vehicle's copies agree (Metropolis termination flag)
    sync_converged: bool = False
    feasibility: Feasibility | None = None
    flag: bool = False  # infeasible or inconsistent (the OR flooded in the decision phase)
    path_references: dict[int, np.ndarray] = field(default_factory=dict)  # the outer-0 references (paths)
    first_warm: dict[int, np.ndarray] = field(default_factory=dict)  # the outer-0 warm starts
    inbox: dict[tuple[int, int], dict[tuple[int, int], PlanMessage]] = field(default_factory=dict)  # (outer, phase) ->


class ScdmpcAgent(SingleVehicleAgent):
    """Agent ``agent_id`` of the SCDMPC protocol (implements :class:`agent.controller.Controller`)."""

    def __init__(self, agent_id: int, paths: list[ReferencePath], cfg: Config, solvers: SolverBank | None = None):
        super().__init__(agent_id, paths, cfg, solvers, replan=False)
        self._prev_copies: dict[int, np.ndarray] = {}
        self.s: StepState | None = None  # the current step
        self._early: dict[int, list[PlanMessage]] = {}  # messages of steps not begun yet
        self._aborts: set[int] = set()  # steps for which a neighbour sent an abort notice
        self._graph_cache: tuple[tuple, CouplingGraph] | None = None

    @property
    def step(self) -> int:
        return self.s.step if self.s is not None else -1

    @property
    def neighbours(self) -> tuple[int, ...]:
        return self.s.neighbours if self.s is not None else ()

    def _graph(self, states_msg: VehicleStates) -> CouplingGraph:
        """The coupling graph of a state list, built once (the shell asks for the neighbours first)."""
        key = (states_msg.step, np.asarray(states_msg.states, dtype=float).tobytes(), states_msg.controlled_mask().tobytes())
        if self._graph_cache is None or self._graph_cache[0] != key:
            cc = self.cfg.coupling
            graph = coupling_graph(np.asarray(states_msg.states, dtype=float)[:, :2], cc.radius_m, cc.max_degree,
                                   states_msg.controlled_mask())
            self._graph_cache = (key, graph)
        return self._graph_cache[1]

    def neighbours_at(self, states_msg: VehicleStates) -> tuple[int, ...]:
        return self._graph(states_msg).neighbours(self.id)

    # -- public API ------------------------------------------------------------------------
    def begin_step(self, states_msg: VehicleStates, deadline_ns: int | None = None) -> list[PlanMessage]:
        """Start step ``states_msg.step``: graph, references, first solve; returns round-0 messages."""
        t0 = self.solvers.work_clock_ns()
        self.result = None
        states_msg = states_at_step(states_msg, self.model)
        states = np.asarray(states_msg.states, dtype=float)
        self.refs.update(states, states_msg.sim_time_ns * 1e-9)
        graph = self._graph(states_msg)
        nodes = graph.subgraph_nodes(self.id)
        weights = {j: metropolis_weights(graph, self.id, j) for j in nodes} \
            if self.cfg.controller.sync_rule == "metropolis" else {}
        s = self.s = StepState(
            step=states_msg.step, sim_time_ns=states_msg.sim_time_ns, deadline_ns=deadline_ns, states=states,
            graph=graph, nodes=nodes, neighbours=graph.neighbours(self.id), edges=graph.subgraph_edges(self.id),
            diameter=graph.component_diameter(self.id), weights=weights, obstacles=self._obstacles(states, nodes),
            references={j: self.refs.trajectory(j, self.n_p, self.dt_s) for j in nodes})
        for msg in self._early.pop(s.step, []):
            self.receive(msg)
        self._early = {k: v for k, v in self._early.items() if k > s.step}
        self._aborts = {k for k in self._aborts if k >= s.step}
        out = self._start_outer()
        s.compute_ns += self.solvers.work_clock_ns() - t0
        if self.result is not None:
            self._stamp_time()
            return out
        return out + self.advance()

    def receive(self, msg: PlanMessage) -> list[PlanMessage]:
        """Buffer a neighbour's message (any round, any order); messages of other steps are ignored. Nothing is
        answered at once."""
        s = self.s
        if msg.step < self.step or (s is not None and msg.step == s.step and msg.sender not in s.neighbours):
            return []
        if msg.phase == PHASE_ABORT:
            self._aborts.add(msg.step)
        elif s is None or msg.step > s.step:
            self._early.setdefault(msg.step, []).append(msg)
        else:
            s.inbox.setdefault((msg.outer, msg.phase), {})[(msg.sender, msg.round)] = msg
        return []

    def advance(self, now_ns: int | None = None) -> list[PlanMessage]:
        """Do everything the received messages allow; returns the messages to send now."""
        s = self.s
        if self.result is not None or s is None:
            return []
        t0 = self.solvers.work_clock_ns()
        out: list[PlanMessage] = []
        if s.step in self._aborts:
            out += self.abort_step("neighbour aborted")
        progressed = True
        while progressed and self.result is None:
            progressed = False
            if not s.sync.done:
                msgs = self._round_messages(PHASE_SYNC, s.sync)
                if msgs is not None:
                    out += self._sync_round(msgs)
                    progressed = True
            elif not s.decision.done:
                msgs = self._round_messages(PHASE_DECISION, s.decision)
                if msgs is not None:
                    out += self._decision_round(msgs)
                    progressed = True
        if self.result is None and now_ns is not None and s.deadline_ns is not None and now_ns > s.deadline_ns:
            self._finish(apply=False, deadline_missed=True)
            out.append(self._message(PHASE_ABORT, 0))  # neighbours still waiting for me stop waiting
        s.compute_ns += self.solvers.work_clock_ns() - t0
        if self.result is not None:
            self._stamp_time()
        return out

    def status(self) -> Status:
        s = self.s
        if s is None:
            return Status(-1, False, "idle", 0, 0, (), ())
        if self.result is not None:
            return Status(s.step, True, "decided", 0, s.outer, s.neighbours, ())
        phase, code, ph = ("sync", PHASE_SYNC, s.sync) if not s.sync.done else ("decision", PHASE_DECISION, s.decision)
        have = s.inbox.get((s.outer, code), {})
        waiting = tuple(q for q in s.neighbours if (q, ph.round) not in have and q not in ph.final_from)
        return Status(s.step, False, phase, ph.round, s.outer, s.neighbours, waiting)

    def abort_step(self, reason: str) -> list[PlanMessage]:
        """Give up the current step (a neighbour is gone or aborted): fall back now, report ``reason``.

        Returns the abort notice for the neighbours, who then abort too: the component's plans are
        void once one member is missing, and nobody waits for a message that will not come.
        """
        if self.result is not None or self.s is None:
            return []
        self._finish(apply=False, status=reason)
        self._stamp_time()
        return [self._message(PHASE_ABORT, 0)]

    # -- internals --------------------------------------------------------------------------
    def _obstacles(self, states: np.ndarray, nodes: tuple[int, ...]) -> np.ndarray:
        slots = self.cfg.controller.obstacle_slots
        if slots == 0:
            return np.zeros((0, self.n_p, 2))
        me = states[self.id, :2]
        others = [(float(np.hypot(*(states[j, :2] - me))), j) for j in range(len(states)) if j not in nodes]
        near = sorted((d, j) for d, j in others if d < self.cfg.coupling.obstacle_radius_m)[:slots]
        return np.array([predict_constant_input(self.model, states[j], self.n_p, self.dt_s) for _, j in near]).reshape(
            -1, self.n_p, 2)

    def _warm_start(self, j: int) -> np.ndarray:
        """Previous synchronized copy of j shifted by one step (neighbours that were coupled share it),
        else a guess along j's reference (the same for every agent)."""
        s = self.s
        z0 = s.states[j]  # type: ignore[union-attr]
        prev = self._prev_copies.get(j)
        if prev is None:
            return reference_guess(z0[None], s.references[j][None])[0]  # type: ignore[union-attr]
        return shifted_warm_start(self.model, z0, prev, self.dt_s)

    def _solve(self) -> None:
        s = self.s
        own_first = [self.id] + [j for j in s.nodes if j != self.id]  # slot 0 is the own vehicle (obstacles)
        order = {j: k for k, j in enumerate(own_first)}
        ocp = self.solvers.get(len(s.nodes), len(s.obstacles))
        z0 = np.array([s.states[j] for j in own_first])
        refs = np.array([s.references[j] for j in own_first])
        w = np.array([1.0 if j == self.id else self.cfg.controller.neighbour_weight for j in own_first])
        warm = np.array([s.warm[j] for j in own_first])
        # constraint tightening: averaging two safe plans can lose part of the margin, so every outer
        # iteration adds one more margin; the synchronized plans are checked against d_safe itself
        margin = self.cfg.controller.safety_margin_m * (1 + s.outer)
        res = ocp.solve(z0, refs, w, s.obstacles, warm, margin_m=margin)
        s.solver_time_ns += int(res.solve_time_s * 1e9)
        self.solver_effort += res.work
        if not res.success:
            s.solver_failures += 1
        s.copies = {j: res.states[order[j]] for j in s.nodes}

    def _start_outer(self) -> list[PlanMessage]:
        s = self.s
        if s.outer == 0:
            s.warm = {j: self._warm_start(j) for j in s.nodes}
            s.path_references, s.first_warm = dict(s.references), dict(s.warm)
        else:  # warm-start from, and track, the synchronized plans
            s.warm = dict(s.copies)
            s.references = {j: np.column_stack([c[1:, :3], c[1:, SPEED]]) for j, c in s.copies.items()}
        self._solve()
        s.sync, s.decision = _Phase(), _Phase()
        s.consistent_own = False
        if not s.neighbours:
            s.sync.done = True
            s.consistent_own = True
            return self._after_sync()
        return [self._message(PHASE_SYNC, 0, consistent=False)]

    def _message(self, phase: int, rnd: int, *, consistent: bool = False, infeasible: bool = False,
                 final: bool = False) -> PlanMessage:
        s = self.s
        ids = np.array(s.nodes, dtype=np.int64)  # also the recipients (all but me), in every phase
        if phase == PHASE_SYNC:
            plans = np.array([s.copies[j] for j in s.nodes])
        else:
            plans = np.zeros((0, self.n_p + 1, 5))
        return PlanMessage(sender=self.id, step=s.step, outer=s.outer, round=rnd, phase=phase, vehicle_ids=ids,
                           plans=plans, final=final, consistent=consistent, infeasible=infeasible)

    def _round_messages(self, phase: int, ph: _Phase) -> dict[int, PlanMessage] | None:
        """Messages of the current round from every neighbour (final ones stand in), or None."""
        s = self.s
        box = s.inbox.get((s.outer, phase), {})
        got: dict[int, PlanMessage] = {}
        for q in s.neighbours:
            if q in ph.final_from:
                got[q] = ph.final_from[q]
                continue
            msg = box.get((q, ph.round))
            if msg is None:
                return None
            if msg.final:
                ph.final_from[q] = msg
            got[q] = msg
        return got

    def _sync_round(self, msgs: dict[int, PlanMessage]) -> list[PlanMessage]:
        s = self.s
        heard: dict[int, dict[int, np.ndarray]] = {j: {self.id: s.copies[j]} for j in s.nodes}
        for q, msg in msgs.items():
            for j, plan in zip(msg.vehicle_ids.tolist(), msg.plans):
                if j in heard:
                    heard[j][q] = plan
        s.sync_rounds += 1
        if self.cfg.controller.sync_rule == "owner":
            return self._owner_round(heard)
        # own vehicle: every holder of a copy of me is my neighbour, so I see the true spread
        s.consistent_own = spread([heard[self.id][q] for q in sorted(heard[self.id])]) <= self.cfg.controller.sync_tolerance
        flagged = all(msgs[q].consistent for q in s.neighbours) and s.consistent_own
        s.sync.round += 1
        if flagged or s.sync.round > self.cfg.controller.max_sync_rounds:
            s.sync.done = True
            s.sync_converged = flagged
            return [self._message(PHASE_SYNC, s.sync.round, consistent=s.consistent_own, final=True)] + self._after_sync()
        for j in s.nodes:  # every holder in S_ij is a neighbour of mine, so every weight has its copy
            s.copies[j] = average(heard[j], s.weights[j], self.id)
        return [self._message(PHASE_SYNC, s.sync.round, consistent=s.consistent_own)]

    def _owner_round(self, heard: dict[int, dict[int, np.ndarray]]) -> list[PlanMessage]:
        """Owner rule in two message rounds, exact: no tolerance and no termination flags needed.

        After round 0 every agent has every copy of its own vehicle (all holders are neighbours): it
        sets its own copy to their mean and sends round 1, marked final. After round 1 every agent
        adopts each neighbour's own copy. Every copy of a vehicle then *is* its owner's plan. Both
        updates are :func:`agent.sync.owner_weights` applied to every copy.
        """
        s = self.s
        new_round = s.sync.round + 1
        for j in s.nodes:
            s.copies[j] = average(heard[j], owner_weights(s.graph, self.id, j, new_round), self.id)
        if new_round == 1:
            s.sync.round = 1
            return [self._message(PHASE_SYNC, 1, consistent=True, final=True)]
        s.sync.done = True
        s.sync_converged = True
        s.consistent_own = True
        return self._after_sync()

    def _after_sync(self) -> list[PlanMessage]:
        s = self.s
        if not s.neighbours:
            s.sync_converged = True
        s.feasibility = check_plans(s.copies, list(s.edges), self.model, self.cfg.controller)
        s.flag = (not s.feasibility.ok) or (not s.sync_converged)
        if s.diameter == 0:
            s.decision.done = True
            return self._decide()
        return [self._message(PHASE_DECISION, 0, infeasible=s.flag)]

    def _decision_round(self, msgs: dict[int, PlanMessage]) -> list[PlanMessage]:
        s = self.s
        s.flag = s.flag or any(m.infeasible for m in msgs.values())
        s.decision.round += 1
        if s.decision.round >= s.diameter:
            s.decision.done = True
            return self._decide()
        return [self._message(PHASE_DECISION, s.decision.round, infeasible=s.flag)]

    def _decide(self) -> list[PlanMessage]:
        s = self.s
        if not s.flag:
            self._finish(apply=True)
            return []
        if s.outer + 1 < self.cfg.controller.max_outer_iterations:
            s.outer += 1
            return self._start_outer()
        self._finish(apply=False)
        return []

    def _inconsistency(self) -> float:
        """Largest position gap between my copy of a neighbour and the neighbour's own latest copy."""
        s = self.s
        worst = 0.0
        for q in s.neighbours:
            msg = s.sync.final_from.get(q)
            if msg is None:
                rounds = [m for (sender, _r), m in s.inbox.get((s.outer, PHASE_SYNC), {}).items() if sender == q]
                msg = max(rounds, key=lambda m: m.round) if rounds else None
            if msg is None:
                continue
            ids = msg.vehicle_ids.tolist()
            if q in ids:
                theirs = msg.plans[ids.index(q)]
                worst = max(worst, float(np.hypot(*(theirs[:, :2] - s.copies[q][:, :2]).T).max()))
        return worst

    def _finish(self, apply: bool, deadline_missed: bool = False, status: str | None = None,
                braking: bool = False) -> None:
        """Decide the step: apply my (synchronized or committed) copy, or brake; ``braking``: the applied
        copy is itself a braking plan (a fallback)."""
        s = self.s
        if apply:
            plan = unwrap_like(s.copies[self.id], s.copies[self.id])
            self._prev_copies = {j: c.copy() for j, c in s.copies.items()}
        else:
            # Every agent of the component falls back together. The previous plans were coordinated
            # only with the previous neighbours, and the graph may have changed since (measured: shifted
            # previous plans of newly coupled pairs came within 0.14 m), so the fallback brakes.
            # The last synchronized copies stay the warm start: a cold start after a fallback costs
            # outer iterations, and in real time that makes the next deadline harder to meet.
            plan = braking_plan(s.states[self.id], self.model, self.n_p, self.dt_s)
        fallback = braking or not apply
        inconsistency = self._inconsistency() if apply and s.neighbours else 0.0
        command = plan_command(self.node, s.step, self.id, s.sim_time_ns, self.dt_s, plan, fallback)
        status = status or ("ok" if apply else ("deadline" if deadline_missed else "infeasible"))
        metrics = AgentMetrics(sender=self.id, step=s.step, computation_time_ns=0, solver_time_ns=s.solver_time_ns,
                               sync_rounds=s.sync_rounds, outer_iterations=s.outer + 1,
                               solver_failures=s.solver_failures, fallback=fallback, deadline_missed=deadline_missed,
                               inconsistency_m=inconsistency, neighbours=tuple(s.neighbours), status=status)
        self.result = StepResult(commands=(command,), metrics=metrics, plans={self.id: plan},
                                 copies={j: c.copy() for j, c in s.copies.items()})

    def _stamp_time(self) -> None:
        if self.result is not None and self.s is not None:
            self.result.metrics = replace(self.result.metrics, computation_time_ns=self.s.compute_ns)
