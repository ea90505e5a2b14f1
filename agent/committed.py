"""The committed-plan variant of SCDMPC (the default, ``controller.variant = "committed"``), as a pure state machine.

Every vehicle always has a *committed plan*: a trajectory over the horizon that ends at a standstill
and that it follows unless it commits a new one. The invariant is that all committed plans keep the
safety distance pairwise (at the samples and between them). A step keeps it, for agent i:

1. A vehicle's committed plan C_q is the plan of the command it follows (the state list's
   ``command_steps``: normally the previous step's), shifted to now (a plan ends at rest, so each
   shift appends a standing state); i knows it from q's commit of that step. At step 0, and for a
   vehicle that follows no command, it is the braking plan of the vehicle's state (all agents derive
   the same from the state list). A new plan's first period is C_q's (the period under way); it starts
   where C_q has the vehicle now if the vehicle is within ``controller.plan_anchor_m`` of there (unless it
   arrives at its goal, moving), else where the state list says it is.
2. Two vehicles *conflict* when their committed plans come closer than ``d_safe + 2 rho`` (rho =
   ``controller.committed_tube_m``): a new plan keeps within rho of its committed plan at every
   sample (the tube), so two vehicles that do not conflict may re-plan at the same time and still
   keep d_safe. Conflicting vehicles form *clusters* (:func:`clusters`: a component of the conflict
   graph with at most ``controller.committed_component_max`` vehicles is one cluster, a larger one is
   split greedily in id order into clusters of at most ``controller.committed_cluster_max``), the
   same in every agent. The cluster's *leader* (its smallest id) solves one cooperative OCP for the whole
   cluster (the paper's local cooperative problem, with all weights 1), with every member inside its
   tube and at rest at the end, and the plans of the conflicting vehicles outside the cluster as hard
   constraints: the new plans of the clusters ranked before it in this step, which it waits for, and the
   committed plans of the others. The rank (:func:`cluster_schedule`) is the leader order (smaller leader
   id first); with ``controller.committed_wait_depth`` D > 0 it is the cluster's colour in the graph of
   conflicting clusters, no chain of clusters that wait for each other is longer than D, and a cluster
   whose colour's turn it is not keeps its committed plans for the step (status ``turn``). Its plans are
   synchronized by construction: every member of a cluster of up to ``controller.committed_alike_max`` vehicles
   whose members hold the same data (:meth:`CommittedAgent._alike`) solves the same OCP and gets the same solution;
   otherwise one agent, the leader, computes them and sends them to the members (``PHASE_CLUSTER``). Either way
   every copy is exact.
3. The feasibility check (:meth:`CommittedAgent._verify`): each member's plan is the rollout of its
   inputs, ends at rest, keeps within its tube and keeps the safety distance (or, to a vehicle already
   closer, does not come closer) to every other member's plan and to every plan outside, at the
   samples, and less ``BETWEEN_SLACK_M`` (5 mm) on the straight lines between them. If it fails,
   the whole cluster keeps its committed plans (status ``hold``), which are safe against everyone: the
   clusters before it checked against them, the clusters after it check against whatever it commits,
   and the others stay within their tubes.
4. Every member commits the plan it applies (one ``PHASE_COMMIT`` message, to every vehicle within
   the sending radius) and the step is decided.

So no step of any agent can break the invariant, whatever the solver does: collisions are excluded
by construction (at the 0.2 s samples, and within 5 mm on the straight lines between them, with the
model as the plant), and a decision persists: a vehicle that committed to pass first stays in the others'
constraints at the next step. An agent waits for at most the clusters it conflicts with, and those for
theirs: a chain as long as the conflicts are dense (up to 3 clusters, 6 rounds, in the formation of 16),
or at most ``controller.committed_wait_depth`` clusters if that is set; nothing is flooded through the
graph.

A vehicle at rest at its goal is *parked*: it keeps standing (status ``at goal``) and is no
cluster's member, so no cooperative plan pushes it past its goal, which forward driving could not
undo; the others plan around it.

Late and lost messages (docs/controller.md item 8): new plans also keep d_safe to the committed plans
of the other members (and of the clusters before) over ``controller.committed_robust_steps`` periods,
so any vehicle may end up on its committed plan; after a message waited for in vain, or a command that
did not take effect, the conflict component *takes turns* (``turns_until`` in the commits): one colour
class of its conflict graph re-plans per step, each vehicle alone against every plan in force. A commit of the
previous step that has not come when a step begins is asked for again (``PHASE_RESEND``) and answered at once
(``PHASE_RESENT``): a lost commit costs a round trip, not the step. The commit of the previous step of a vehicle that
follows an older command is waited for as well (:meth:`CommittedAgent._unsettled`; an agent that skipped the step says it
has none), and an agent asked again for its commit keeps its own new plan clear of the asker's committed plan
(:meth:`CommittedAgent._heard`): the asker may not hear it, and then keeps that plan.

Expected outcomes are status values: ``ok`` (a new plan), ``at goal``, ``turn`` (taking turns, not mine),
``hold`` (the cluster kept its
committed plans: its plan failed the check), ``hold void`` (a vehicle in range, or mine, is farther than
``controller.plan_tolerance_m`` from where its committed plan says: that plan is void), ``deadline``
(a message it waited for did not come in time; a late commit of the previous step is waited for
like one of the step) or an abort reason: all keep the committed plan.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from functools import lru_cache
from typing import NamedTuple

import numpy as np

from agent.controller import Status, StepResult, plan_command, states_at_step
from agent.ocp import FAR_AWAY_M, MultiVehicleOcp
from agent.protocol import SingleVehicleAgent, SolverBank, braking_plan
from common.config import Config
from common.geometry import min_distances_between_samples, polyline_lengths
from common.messages import (
    PHASE_ASK_PLANS,
    PHASE_CLUSTER,
    PHASE_COMMIT,
    PHASE_PLANS_RESENT,
    PHASE_RESEND,
    PHASE_RESENT,
    AgentMetrics,
    PlanMessage,
    VehicleStates,
)
from common.model import SPEED, STEER, YAW
from common.scenario import ReferencePath

TUBE_SLACK_M = 1e-3  # a verified plan keeps within rho + this of its committed plan
SIDE_RAMP_SAMPLES = 5  # a sideways start reaches the tube's radius at this sample (1 s)
SIDE_START_MPS = 0.3  # ... and drives at least this fast from sample 1 on
SIDE_STALL_FRACTION = 0.5  # a plan that drives less than this of its reference's way brakes (_side_starts)
HEAD_ON_RAD = 2 * np.pi / 3  # two headings more than this apart face each other (head_on)
SAFETY_SLACK_M = 1e-4  # ... and within this of the safety distance at the samples (the solver's tolerance)
PARKED_SPEED_MPS = 0.05  # a vehicle within its goal tolerance, and its committed plan, slower than this is parked
BETWEEN_SLACK_M = 5e-3  # ... and within this between the samples, where the OCP does not look (half the 1 cm that
# the evaluation allows; the plant's arc differs from the straight line between samples by < 3 mm at the limits)


def interaction_radii_m(cfg: Config) -> tuple[float, float]:
    """(hearing, sending) radius: vehicles farther apart than the hearing radius cannot conflict
    within the horizon (both committed plans stay within v_max T of their start), and a vehicle
    within my hearing radius now was within my sending radius one period ago."""
    cc, v = cfg.controller, cfg.vehicle.max_speed_mps
    hearing = 2 * v * cc.horizon_steps * cc.dt_s + cc.safety_distance_m + 2 * cc.committed_tube_m + 0.01
    return hearing, hearing + 2 * v * cc.dt_s


def stands(plans: np.ndarray) -> np.ndarray:
    """(P,) bool for plans (P, K, 5): slower than ``PARKED_SPEED_MPS`` at every sample (a vehicle that creeps the
    last millimetres stands)."""
    return np.abs(plans[..., SPEED]).max(axis=-1) < PARKED_SPEED_MPS


def shifted_committed(plan: np.ndarray, periods: int = 1) -> np.ndarray:
    """A plan (T+1, 5) that ends at rest, ``periods`` periods later: the first states dropped, the last
    repeated at a standstill."""
    n = len(plan)
    k = min(max(periods, 0), n)
    out = np.empty(plan.shape)
    out[:n - k] = plan[k:]
    if k:
        out[n - k:] = plan[-1]
        out[n - k:, SPEED] = 0.0
    return out


def conflict_threshold_m(cfg: Config) -> float:
    """Committed plans closer than this must not be re-planned at the same time (two tubes + d_safe)."""
    cc = cfg.controller
    return cc.safety_distance_m + 2 * (cc.committed_tube_m + TUBE_SLACK_M) + SAFETY_SLACK_M


def head_on(refs: np.ndarray, within_m: float) -> tuple[int, ...]:
    """The indices of the references (M, T, >=3: x, y, yaw at the same samples) that meet another head-on: closer
    than within_m at a sample at which their headings are more than ``HEAD_ON_RAD`` apart."""
    a, b = _pairs(len(refs))
    close = np.hypot(*(refs[a, :, :2] - refs[b, :, :2]).transpose(2, 0, 1)) < within_m
    apart = np.abs(np.angle(np.exp(1j * (refs[a, :, 2] - refs[b, :, 2])))) > HEAD_ON_RAD
    meet = (close & apart).any(axis=1)
    return tuple(sorted({*a[meet].tolist(), *b[meet].tolist()}))


def ahead_of_each_other(poses: np.ndarray, within_m: float) -> tuple[int, ...]:
    """The indices of the poses (M, >=3: x, y, yaw) closer than within_m to another that each lies ahead of the
    other (within 90 degrees of its heading): forward-only vehicles in each other's way."""
    a, b = _pairs(len(poses))
    d = poses[b, :2] - poses[a, :2]
    close = np.hypot(d[:, 0], d[:, 1]) < within_m
    fwd_a = d[:, 0] * np.cos(poses[a, 2]) + d[:, 1] * np.sin(poses[a, 2]) > 0
    fwd_b = -d[:, 0] * np.cos(poses[b, 2]) - d[:, 1] * np.sin(poses[b, 2]) > 0
    meet = close & fwd_a & fwd_b
    return tuple(sorted({*a[meet].tolist(), *b[meet].tolist()}))


def conflict_graph(plans: dict[int, np.ndarray], threshold_m: float) -> dict[int, tuple[int, ...]]:
    """Adjacency {vehicle: conflicting vehicles} of plans {vehicle: (T+1, >=2)} that come closer than
    the threshold (between the samples too)."""
    ids = sorted(plans)
    xy = np.array([plans[j][:, :2] for j in ids]).reshape(len(ids), -1, 2)
    adj: dict[int, list[int]] = {j: [] for j in ids}
    if len(ids) < 2:
        return {j: () for j in ids}
    near_a, near_b = _pairs(len(ids))  # (a, b), a < b, in order
    if len(near_a) > PREFILTER_PAIRS:
        # the sampled distances less the longest step bound the between-sample ones from below: look closer only
        # at the pairs that can come near (for a few pairs, the filter costs more than it saves)
        apart = xy[near_a] - xy[near_b]
        sampled = np.hypot(apart[..., 0], apart[..., 1]).min(axis=1)
        step_m = float(np.hypot(*np.diff(xy, axis=1).transpose(2, 0, 1)).max()) if xy.shape[1] > 1 else 0.0
        near = np.flatnonzero(sampled < threshold_m + step_m)
        near_a, near_b = near_a[near], near_b[near]
    if len(near_a):
        close = min_distances_between_samples(xy[near_a], xy[near_b]) < threshold_m
        for a, b in zip(near_a[close].tolist(), near_b[close].tolist()):
            adj[ids[a]].append(ids[b])
            adj[ids[b]].append(ids[a])
    return {j: tuple(v) for j, v in adj.items()}


PREFILTER_PAIRS = 15  # conflict_graph: more pairs than this (6 or more plans) are filtered by their sampled distances


@lru_cache(maxsize=64)
def _pairs(n: int) -> tuple[np.ndarray, np.ndarray]:
    """The index pairs (a, b) of n things with a < b, in row order (kept: read only)."""
    a, b = np.triu_indices(n, k=1)
    a.setflags(write=False)
    b.setflags(write=False)
    return a, b


@lru_cache(maxsize=256)
def _others(m: int, k: int) -> tuple[np.ndarray, np.ndarray]:
    """Index arrays (rows (m, 1), columns (m, m - 1 + k)) that pick, in row j of an (m, m + k) array, every
    column but j (kept: read only)."""
    columns = np.array([[q for q in range(m + k) if q != j] for j in range(m)], dtype=int).reshape(m, -1)
    rows = np.arange(m)[:, None]
    columns.setflags(write=False)
    rows.setflags(write=False)
    return rows, columns


def clusters(adj: dict[int, tuple[int, ...]], members: list[int], max_size: int,
             whole_up_to: int | None = None) -> list[tuple[int, ...]]:
    """Clusters (sorted, in leader order) of the vehicles ``members``: a connected component of the
    conflict graph with at most ``whole_up_to`` vehicles (default ``max_size``) is one cluster; a larger
    one is split: in id order, each vehicle not yet taken starts a cluster and takes its not yet taken
    conflicting vehicles breadth first, smallest id first, up to ``max_size``. Every agent that knows
    the same plans derives the same clusters."""
    eligible = set(members)
    whole = max(max_size, whole_up_to or max_size)
    out: list[tuple[int, ...]] = []
    seen: set[int] = set()
    for v in sorted(eligible):
        if v in seen:
            continue
        component = _grow({v}, [v], adj, eligible, len(eligible))
        seen |= component
        if len(component) <= whole:
            out.append(tuple(sorted(component)))
            continue
        taken: set[int] = set()
        for u in sorted(component):
            if u not in taken:
                group = _grow({u}, [u], adj, component - taken, max_size)
                taken |= group
                out.append(tuple(sorted(group)))
    return sorted(out)


def greedy_colouring(adj: dict[int, tuple[int, ...]], vertices: list[int]) -> dict[int, int]:
    """Colour of each vertex (0, 1, ...): in id order, the smallest colour no smaller conflicting vertex has;
    vertices of one colour do not conflict. Every agent that knows the same plans derives the same."""
    colour: dict[int, int] = {}
    for v in sorted(vertices):
        used = {colour[q] for q in adj.get(v, ()) if q in colour}
        colour[v] = next(c for c in range(len(vertices) + 1) if c not in used)
    return colour


def cluster_schedule(groups: list[tuple[int, ...]], adj: dict[int, tuple[int, ...]], step: int,
                     depth: int) -> dict[int, int | None]:
    """This step's wait order of the clusters ``groups`` (sorted, in leader order): leader -> rank (a cluster waits
    for the new plans of the conflicting clusters of smaller rank, and plans against the committed plans of the
    others) or None (it keeps its committed plans in this step). With ``depth`` 0, the rank is the leader order.
    Otherwise the clusters that conflict are coloured (greedy, in leader order) and the rank is the colour: a
    component of the cluster graph with at most ``depth`` colours plans every step; one with C > ``depth`` colours
    plans ``depth`` consecutive colours per step, from ``step mod C`` on, and holds the others. So no chain of
    clusters that wait for each other is longer than ``depth`` (the colours along a chain grow), and every cluster
    plans in ``depth`` of every C steps. Every agent that knows the same clusters derives the same."""
    if depth <= 0:
        return {g[0]: rank for rank, g in enumerate(groups)}
    leader_of = {q: g[0] for g in groups for q in g}
    cadj = {g[0]: tuple(sorted({leader_of[q] for j in g for q in adj.get(j, ())
                                if q in leader_of and leader_of[q] != g[0]})) for g in groups}
    colour = greedy_colouring(cadj, list(cadj))
    out: dict[int, int | None] = {}
    for leader in cadj:
        if leader in out:
            continue
        component = _grow({leader}, [leader], cadj, set(cadj), len(cadj))
        colours = 1 + max(colour[c] for c in component)
        for c in component:
            rank = (colour[c] - step) % colours if colours > depth else colour[c]
            out[c] = rank if rank < depth else None
    return out


def _grow(group: set[int], frontier: list[int], adj: dict[int, tuple[int, ...]], allowed: set[int],
          limit: int) -> set[int]:
    """Breadth first from ``frontier`` over ``allowed`` vehicles, smallest id first, up to ``limit``."""
    while frontier and len(group) < limit:
        nxt = []
        for u in frontier:
            for q in sorted(adj.get(u, ())):
                if q in allowed and q not in group and len(group) < limit:
                    group.add(q)
                    nxt.append(q)
        frontier = nxt
    return group


class CommitInfo(NamedTuple):
    """What a vehicle's commit of a step reported besides its plan."""

    turns_until: int  # its conflict component takes turns up to this step (-1: it does not)
    refs_digest: int  # the digest of its references after that step's state list
    alike_ready: bool  # it had the time to solve its cluster alike (PlanMessage.alike_ready)


NO_COMMIT = CommitInfo(-1, 0, False)  # what is known of a commit that has not come


@dataclass
class AlikeGate:
    """Whether a real-time agent has the time to solve its cluster's OCP itself (:attr:`CommittedAgent.alike_ready`), from
    how long its steps take: a step longer than ``budget`` of the period makes it not ready for ``holdoff_steps`` steps;
    then it tries again, and a try that fails makes the next hold-off twice as long. Its process shell feeds it (the real-time
    clock only: the simulated clocks model a compute node per agent, which always has the time)."""

    budget: float  # fraction of the period (controller.committed_alike_budget)
    holdoff_steps: int  # controller.committed_alike_holdoff_steps
    hold: int = 0  # steps left not ready
    next_hold: int = 0  # the hold-off after the next failed try (0: none has failed yet)

    @property
    def ready(self) -> bool:
        return self.hold == 0

    @classmethod
    def held(cls, budget: float, holdoff_steps: int) -> AlikeGate:
        """A gate that starts not ready, as if a try had failed at the start."""
        return cls(budget, holdoff_steps, hold=holdoff_steps, next_hold=holdoff_steps)

    def observe(self, elapsed_ns: int, period_ns: int) -> bool:
        """One step took ``elapsed_ns`` (state list to command) of a ``period_ns`` period: ready for the next commit?"""
        if elapsed_ns > self.budget * period_ns:
            if self.ready:  # a try failed (or the first step over the budget)
                self.next_hold = self.next_hold * 2 if self.next_hold else self.holdoff_steps
            self.hold = self.next_hold
        elif self.hold:
            self.hold -= 1
        return self.ready


@dataclass
class CommitStep:
    """Everything agent i knows and has done in one step; created by :meth:`CommittedAgent.begin_step`."""

    step: int
    sim_time_ns: int
    deadline_ns: int | None
    states: np.ndarray  # (N, 5)
    controlled: np.ndarray  # (N,) bool: an agent controls the vehicle
    in_range: tuple[int, ...]  # vehicles within the hearing radius (whose commits I listen to)
    recipients: tuple[int, ...]  # vehicles within the sending radius (who get my commit)
    refs_digest: int = 0  # my references' digest after this step's state list (sent in my commit)
    alike_ready: bool = True  # I have the time to solve my cluster alike in the next step (sent in my commit)
    command_steps: dict[int, int] = field(default_factory=dict)  # vehicle -> step of the command it follows (lab)
    committed: dict[int, np.ndarray] = field(default_factory=dict)  # vehicle -> committed plan (me, known ones in range)
    missing: tuple[int, ...] = ()  # vehicles in range whose previous commit has not arrived (yet)
    void: tuple[int, ...] = ()  # vehicles (me included) that are not where their committed plan says
    conflicts: dict[int, tuple[int, ...]] = field(default_factory=dict)  # the conflict graph of the known plans
    cluster: tuple[int, ...] = ()  # my cluster; its leader is cluster[0]
    higher: tuple[int, ...] = ()  # leader: vehicles of clusters before mine that conflict with it
    parked: tuple[int, ...] = ()  # vehicles at rest at their goals: they keep standing, the others plan around them
    inbox: dict[int, PlanMessage] = field(default_factory=dict)  # this step's commits by sender
    plans_msg: PlanMessage | None = None  # member: the leader's plans for the cluster
    asked_plans: bool = False  # member: I asked my leader for its plans (PHASE_ASK_PLANS)
    cluster_msg: PlanMessage | None = None  # leader: the plans I sent my members (answered again when asked for)
    plans_answered: set[int] = field(default_factory=set)  # leader: the members whose request I answered
    turns_until: int = -1  # my conflict component takes turns up to this step (the largest its commits report)
    moving: bool | None = None  # taking turns: whether I re-plan in this step (None: not taking turns)
    alike: bool = False  # every member of my cluster solves its OCP alike: nobody waits for a leader's plans
    group_plans: np.ndarray | None = None  # the plans (M, T+1, 5) my cluster's OCP gave me (leader, or solved alike)
    solver_time_ns: int = 0
    solver_failures: int = 0
    solves: int = 0
    compute_ns: int = 0

    @property
    def leader(self) -> int:
        return self.cluster[0]

    def command_step(self, q: int) -> int:
        """The step of the command vehicle q follows: the previous step's, unless the lab says an older one."""
        return self.command_steps.get(q, self.step - 1)


class CommittedAgent(SingleVehicleAgent):
    """Agent ``agent_id`` of the committed-plan variant (implements :class:`agent.controller.Controller`)."""

    def __init__(self, agent_id: int, paths: list[ReferencePath], cfg: Config, solvers: SolverBank | None = None):
        super().__init__(agent_id, paths, cfg, solvers, replan=True)
        self.hearing_m, self.sending_m = interaction_radii_m(cfg)
        self.s: CommitStep | None = None
        # vehicle -> {step: the plan it applied}, me included; a commit of the next step can come before
        # this step's state list (its sender got the state list first), so plans are kept by step
        self._plans: dict[int, dict[int, np.ndarray]] = {}
        # vehicle -> {step: what its commit reported besides the plan}
        self._turns: dict[int, dict[int, CommitInfo]] = {}
        # whether I have the time to solve my cluster alike, in my commits (set by a real-time shell, AlikeGate)
        self.alike_ready = True
        self._early: dict[int, list[PlanMessage]] = {}
        self._resent: set[tuple[int, int]] = set()  # (requester, step) of the commits of mine sent again
        self._asked: dict[int, int] = {}  # requester -> the latest step of mine whose commit it asked for again
        self._no_commit: set[tuple[int, int]] = set()  # (vehicle, step): its agent said it made no commit of that step
        self._unanswered: list[PlanMessage] = []  # requests for a commit of a step of mine not over when they came

    # -- the Controller interface -----------------------------------------------------------
    def neighbours_at(self, states_msg: VehicleStates) -> tuple[int, ...]:
        return self._within(np.asarray(states_msg.states, dtype=float), self.hearing_m)[0]

    def begin_step(self, states_msg: VehicleStates, deadline_ns: int | None = None) -> list[PlanMessage]:
        """Start a step: committed plans, conflicts, clusters; plans at once if nothing is to be waited for."""
        t0 = self.solvers.work_clock_ns()
        self.result = None
        states_msg = states_at_step(states_msg, self.model)
        states = np.asarray(states_msg.states, dtype=float)
        self.refs.update(states, states_msg.sim_time_ns * 1e-9)
        in_range, recipients = self._within(states, self.hearing_m, self.sending_m)
        self.s = CommitStep(step=states_msg.step, sim_time_ns=states_msg.sim_time_ns, deadline_ns=deadline_ns,
                            states=states, controlled=states_msg.controlled_mask(), in_range=in_range,
                            recipients=recipients, refs_digest=self.refs.digest(), alike_ready=self.alike_ready,
                            command_steps=self._command_steps(states_msg))
        self._classify()
        for msg in self._early.pop(self.s.step, []):
            self.receive(msg)
        self._early = {k: v for k, v in self._early.items() if k > self.s.step}
        self.s.compute_ns += self.solvers.work_clock_ns() - t0
        due = [ask for ask in self._unanswered if ask.step < self.s.step]  # requests for a step of mine now over
        self._unanswered = [ask for ask in self._unanswered if ask.step >= self.s.step]
        return [m for ask in due for m in self._resend(ask)] + self._requests() + self.advance()

    def receive(self, msg: PlanMessage) -> list[PlanMessage]:
        """Keep a commit (or one sent again) or the leader's plans (any order); messages of later steps wait for
        their step. A request for a commit of mine is answered at once: returns the answer."""
        s = self.s
        if msg.sender == self.id:
            return []
        if msg.phase == PHASE_RESEND:
            return self._resend(msg)
        if msg.phase == PHASE_ASK_PLANS:
            return self._resend_plans(msg)
        plans_phase = msg.phase in (PHASE_CLUSTER, PHASE_PLANS_RESENT)
        if msg.phase not in (PHASE_COMMIT, PHASE_RESENT) and not plans_phase:
            return []
        if s is not None and (msg.step < s.step - self.n_p or (msg.step < s.step and plans_phase)):
            return []  # too old (an earlier step's commit can still be the plan a vehicle follows)
        if s is None or msg.step > s.step:
            self._early.setdefault(msg.step, []).append(msg)
        if plans_phase:
            if s is not None and msg.step == s.step and self.id in msg.vehicle_ids.tolist() \
                    and len(msg.plans) == len(msg.vehicle_ids):
                s.plans_msg = msg
            return []
        if msg.phase == PHASE_RESENT and len(msg.plans) == 0:  # its sender made no commit of that step
            self._no_commit = {k for k in self._no_commit if k[1] >= msg.step - self.n_p} | {(msg.sender, msg.step)}
            if s is not None and msg.sender in s.missing and self.result is None:
                self._classify()
            return []
        if len(msg.plans) != 1:
            return []
        self._keep_plan(msg.sender, msg.step, np.asarray(msg.plans[0], dtype=float),
                        CommitInfo(msg.turns_until, msg.refs_digest, msg.alike_ready))
        if s is None:
            return []
        if msg.step == s.step and msg.phase == PHASE_COMMIT:
            s.inbox[msg.sender] = msg
        elif msg.sender in s.missing and self.result is None:
            self._classify()  # a late (or resent) commit of an earlier step: now I may know the plan it follows
        return []

    def advance(self, now_ns: int | None = None) -> list[PlanMessage]:
        """Plan (leader) or take the leader's plans (member) as soon as what is needed is there."""
        s = self.s
        if self.result is not None or s is None:
            return []
        if s.deadline_ns is not None and now_ns is not None and now_ns >= s.deadline_ns:
            return self._hold("deadline", deadline_missed=True)
        if self._waiting_for():
            return self._ask_plans()
        t0 = self.solvers.work_clock_ns()
        if self.id not in s.committed or s.void:
            out = self._hold("hold void")
        elif self.id in s.parked:
            out = self._decide(s.committed[self.id], "at goal", held=False, depth=0)
        elif s.moving is False:
            out = self._decide(s.committed[self.id], "turn", held=False, depth=0)
        elif s.leader == self.id or s.alike:
            out = self._lead()
        else:
            msg = s.plans_msg
            plan, held = self._heard(msg.vehicle_ids.tolist(), np.asarray(msg.plans, dtype=float), msg.infeasible)
            out = self._decide(plan, "hold" if held else "ok", held=held, depth=msg.round + 1)
        s.compute_ns += self.solvers.work_clock_ns() - t0
        self._stamp_time()
        return out

    def abort_step(self, reason: str) -> list[PlanMessage]:
        """Give the step up: keep the committed plan and commit it."""
        if self.result is not None or self.s is None:
            return []
        return self._hold(reason)

    def status(self) -> Status:
        s = self.s
        if s is None:
            return Status(-1, False, "idle", 0, 0, (), ())
        if self.result is not None:
            return Status(s.step, True, "decided", 0, 0, s.in_range, ())
        return Status(s.step, False, "commit", 0, 0, s.in_range, self._waiting_for())

    # -- internals --------------------------------------------------------------------------
    def _command_steps(self, states_msg: VehicleStates) -> dict[int, int]:
        """Vehicle -> the step of the command it follows (at most the previous step), where the lab says."""
        out = {}
        for q in range(len(states_msg.states)):
            c = states_msg.command_step(q)
            if c is not None:
                out[q] = min(c, states_msg.step - 1)
        return out

    def _keep_plan(self, vehicle: int, step: int, plan: np.ndarray, info: CommitInfo) -> None:
        """Keep a vehicle's plan of a step (and what else its commit reported); plans older than one
        horizon are dropped (the plan of a command still followed can be that old, if the later ones did
        not reach the vehicle)."""
        plans, turns = self._plans.setdefault(vehicle, {}), self._turns.setdefault(vehicle, {})
        plans[step], turns[step] = plan, info
        for old in [k for k in plans if k < step - self.n_p]:
            del plans[old]
            turns.pop(old, None)

    def _requests(self) -> list[PlanMessage]:
        """Ask every vehicle whose commit of the previous step I miss to send it again (``PHASE_RESEND``, in
        ``controller.committed_resend_copies`` copies): a lost commit then costs one Ethernet round trip, not the wait
        until the deadline. (A late commit comes anyway; its sender has nothing to answer before it commits.) The
        commit of an older command that a vehicle still follows is not asked for: it is waited for; the commit of the
        previous step of such a vehicle is (:meth:`_unsettled`)."""
        s = self.s
        return [m for q in s.missing if s.command_step(q) == s.step - 1 or s.command_step(q) in self._plans.get(q, {})
                for m in self._ask(PHASE_RESEND, s.step - 1, q)]

    def _ask(self, phase: int, step: int, other: int) -> list[PlanMessage]:
        """A request (no plans) of ``phase`` about ``step`` to ``other`` alone, in ``committed_resend_copies`` copies."""
        ask = PlanMessage(sender=self.id, step=step, outer=0, round=0, phase=phase,
                          vehicle_ids=np.array(sorted((self.id, other)), dtype=np.int64),
                          plans=np.zeros((0, self.n_p + 1, 5)), final=True)
        return [ask] * self.cfg.controller.committed_resend_copies

    def _resend(self, msg: PlanMessage) -> list[PlanMessage]:
        """Answer a request for my commit of ``msg.step`` (``PHASE_RESENT``, to the requester, in copies): once per
        requester and step (the request comes in copies too), with the commit I made, or, for a step of mine that is
        over and that I made none of, with no plan (it was skipped); a request for a step not over yet is answered
        when my next step begins. Every request also marks its sender as one that may not hear me (:meth:`_heard`)."""
        plan = self._plans.get(self.id, {}).get(msg.step)
        asked = (msg.sender, msg.step)
        if self.id not in msg.vehicle_ids.tolist():
            return []
        if self.s is not None and msg.step <= self.s.step:  # a commit I can have made: the asker lacks it
            self._asked[msg.sender] = max(self._asked.get(msg.sender, msg.step), msg.step)
        if asked in self._resent:
            return []
        if plan is None and (self.s is None or msg.step >= self.s.step):
            # a commit of my step under way, or of one to come: it comes when I decide; or, if I skip that step, the
            # answer that there is none, when my next step begins
            self._unanswered = [m for m in self._unanswered if (m.sender, m.step) != asked] + [msg]
            return []
        self._resent = {a for a in self._resent if a[1] > msg.step - self.n_p} | {asked}
        # a step of mine that is over and that I made no commit of (its state list did not come): no plan
        plans = np.zeros((0, self.n_p + 1, 5)) if plan is None else plan[None].copy()
        info = NO_COMMIT if plan is None else self._turns[self.id][msg.step]
        answer = PlanMessage(sender=self.id, step=msg.step, outer=0, round=0, phase=PHASE_RESENT,
                             vehicle_ids=np.array(sorted((self.id, msg.sender)), dtype=np.int64),
                             plans=plans, final=True, turns_until=info.turns_until,
                             refs_digest=info.refs_digest, alike_ready=info.alike_ready)
        return [answer] * self.cfg.controller.committed_resend_copies

    def _ask_plans(self) -> list[PlanMessage]:
        """Member of a led cluster waiting for nothing but its leader's plans: once the leader's commit of this step is
        here (it leaves with the plans, so they were lost in every copy, or are about to come), ask the leader for
        them (``PHASE_ASK_PLANS``, to it alone, in ``controller.committed_resend_copies`` copies), once a step; a lost
        cluster message then costs one Ethernet round trip, not the wait until the deadline and the turns after it."""
        s = self.s
        if s.leader == self.id or s.alike or s.asked_plans or s.missing or s.plans_msg is not None \
                or s.leader not in s.inbox or not self.cfg.controller.committed_ask_plans:
            return []
        s.asked_plans = True
        return self._ask(PHASE_ASK_PLANS, s.step, s.leader)

    def _resend_plans(self, msg: PlanMessage) -> list[PlanMessage]:
        """Answer a member's request for my plans of this step (``PHASE_PLANS_RESENT``: the plans of that member and
        mine, as I sent them, to it alone, in copies), once per member; not after my step is over."""
        s = self.s
        sent = s.cluster_msg if s is not None and s.step == msg.step else None
        members = sent.vehicle_ids.tolist() if sent is not None else []
        pick = sorted((self.id, msg.sender))
        if msg.sender not in members or msg.vehicle_ids.tolist() != pick or msg.sender in s.plans_answered:
            return []
        s.plans_answered.add(msg.sender)
        answer = PlanMessage(sender=self.id, step=msg.step, outer=0, round=sent.round, phase=PHASE_PLANS_RESENT,
                             vehicle_ids=np.array(pick, dtype=np.int64), plans=sent.plans[[members.index(q) for q in pick]],
                             final=True, infeasible=sent.infeasible)
        return [answer] * self.cfg.controller.committed_resend_copies

    def _waiting_for(self) -> tuple[int, ...]:
        s = self.s
        if s.missing:
            return s.missing
        if self.id not in s.committed or s.void or self.id in s.parked:
            return ()
        if s.leader != self.id and not s.alike:
            return () if s.plans_msg is not None else (s.leader,)
        return tuple(q for q in s.higher if q not in s.inbox)

    def _within(self, states: np.ndarray, *radii_m: float) -> list[tuple[int, ...]]:
        """The other vehicles nearer than each radius."""
        d = np.hypot(*(states[:, :2] - states[self.id, :2]).T).tolist()
        return [tuple(q for q, dq in enumerate(d) if dq < r and q != self.id) for r in radii_m]

    def _classify(self) -> None:
        """Committed plans (missing and void ones), the conflict graph, my cluster and whom it waits for."""
        s = self.s
        tol = self.cfg.controller.plan_tolerance_m
        s.committed, missing, void, unsettled = {}, [], [], []
        for q in (self.id, *s.in_range):
            c = s.command_step(q)
            if not s.controlled[q] and (c < 0 or c not in self._plans.get(q, {})):
                # its agent is gone and it follows no plan I know: the lab brakes it (lab_sim.plant; derived by all
                # alike). One that follows a plan I know is on it to its end (at rest), as any committed plan.
                s.committed[q] = self.model.emergency_braking(s.states[q], self.cfg.sim.stop_deceleration_mps2,
                                                              self.dt_s, self.cfg.sim.plant_substeps, self.n_p)
                continue
            if s.step == 0 or c < 0:
                # nobody has planned yet, or no command reached it: it brakes (derived by all alike)
                s.committed[q] = braking_plan(s.states[q], self.model, self.n_p, self.dt_s)
                continue
            prev = self._plans.get(q, {}).get(c)
            if prev is None:
                missing.append(q)
                continue
            if self._unsettled(q):
                unsettled.append(q)
            plan = shifted_committed(prev, s.step - c)  # the plan of the command it follows, shifted to now
            if np.hypot(*(plan[0, :2] - s.states[q, :2])) > tol:
                void.append(q)  # the vehicle is not where its plan says: that plan is void
            else:
                s.committed[q] = plan
        s.missing, s.void = tuple(missing), tuple(void)
        s.conflicts = conflict_graph(s.committed, conflict_threshold_m(self.cfg))
        s.parked = tuple(q for q in s.committed if self._parked(q))
        planners = [q for q in s.committed if s.controlled[q] and q not in s.parked]
        cc = self.cfg.controller
        groups = clusters(s.conflicts, planners, cc.committed_cluster_max, cc.committed_component_max)
        self._order(groups)
        # taking turns: after a deadline miss in it, a conflict component re-plans one colour class of its
        # conflict graph per step (vehicles that do not conflict may re-plan at once), each vehicle alone
        # against everyone's committed plans; nobody waits for anybody
        component = sorted(_grow({self.id}, [self.id], s.conflicts, set(planners), len(planners))) \
            if self.id in planners else []
        s.missing += tuple(q for q in unsettled if q in component)  # their commits decide the component's mode
        s.turns_until = max((self._turns.get(q, {}).get(s.step - 1, NO_COMMIT).turns_until for q in component), default=-1)
        if any(self._not_taken(q) for q in component):
            # a vehicle is not on the plan it committed (its command came late or was lost): its cluster did
            # not agree, whatever the messages said; the state list shows it to everyone alike
            s.turns_until = max(s.turns_until, s.step - 1 + self.cfg.controller.committed_turns_steps)
        self._take_turns(component)

    def _take_turns(self, component: list[int]) -> None:
        """Taking turns (my component's commits report a ``turns_until`` at or after this step): a broken pair's
        group or my colour class re-plans in this step, each vehicle alone (or the group together)."""
        s = self.s
        if s.turns_until >= s.step and len(component) > 1:
            s.cluster, s.higher, s.alike = (self.id,), (), False
            broken = self._broken(component)
            if broken and (s.step % 2 == 0 or self._urgent(broken)):
                # vehicles whose committed plans break d_safe later in the horizon (one on its new plan, the other's
                # command lost) re-plan every other step (every step once a break is near: _urgent), in turn by id,
                # each with those it is broken with as one cluster (alone, against the other's plan running into it,
                # neither had a feasible plan)
                vehicles = sorted({v for pair in broken for v in pair})
                group = self._broken_group(vehicles[s.step // 2 % len(vehicles)], broken)
                s.moving = self.id in group
                s.cluster = group if s.moving else (self.id,)
                s.alike = len(s.cluster) > 1 and self.cfg.controller.committed_broken_alike \
                    and self._alike(s.cluster)
            else:
                colour = greedy_colouring(s.conflicts, component)
                s.moving = colour[self.id] == s.step % (max(colour.values()) + 1)

    def _order(self, groups: list[tuple[int, ...]]) -> None:
        """My cluster of ``groups`` and the conflicting vehicles of the clusters it waits for in this step
        (:func:`cluster_schedule`), or no cluster (``moving`` False) if it is not its turn to re-plan."""
        s = self.s
        leader_of = {q: g[0] for g in groups for q in g}
        s.cluster = next((g for g in groups if self.id in g), (self.id,))
        rank = cluster_schedule(groups, s.conflicts, s.step, self.cfg.controller.committed_wait_depth)
        mine = rank.get(s.leader, 0)
        if mine is None:  # not my cluster's turn: it keeps its committed plans
            s.cluster, s.higher, s.moving = (self.id,), (), False
            return
        s.alike = 1 < len(s.cluster) <= self.cfg.controller.committed_alike_max and self._alike(s.cluster)
        s.higher = tuple(sorted({q for j in s.cluster for q in s.conflicts.get(j, ()) if q not in s.cluster
                                 and q in leader_of and rank[leader_of[q]] is not None and rank[leader_of[q]] < mine}))

    def _broken_group(self, first: int, broken: list[tuple[int, int]]) -> tuple[int, ...]:
        """``first`` and the vehicles it is broken with (through broken pairs), at most committed_cluster_max."""
        adj: dict[int, tuple[int, ...]] = {}
        for x, y in broken:
            adj[x], adj[y] = (*adj.get(x, ()), y), (*adj.get(y, ()), x)
        return tuple(sorted(_grow({first}, [first], adj, set(adj), self.cfg.controller.committed_cluster_max)))

    def _alike(self, group: tuple[int, ...]) -> bool:
        """Every member of ``group`` hears the same vehicles (its hearing set and itself), from the state list, and had the
        same references at the previous step (the digests in the commits of the commands the members follow): then each
        knows the same committed plans around the group (the vehicles that can conflict with a member are within its
        hearing radius), derives the same references from this state list, and sets up the same OCP, and the group is
        solved by every member alike, with no message within the step (``controller.committed_broken_alike``,
        ``controller.committed_alike_max``). Every agent derives the same."""
        s = self.s
        xy = s.states[:, :2]
        hears = [frozenset(np.flatnonzero(np.hypot(*(xy - xy[j]).T) < self.hearing_m).tolist()) for j in group]
        if not all(h == hears[0] for h in hears):
            return False
        # the same references: every member follows its command of the previous step, and the commit of it (which all
        # members hold, else they wait for it) reports the same digest of its references then, and that it has the time
        infos = [self._turns.get(j, {}).get(s.step - 1, NO_COMMIT) if s.command_step(j) == s.step - 1 else NO_COMMIT
                 for j in group]
        return len({i.refs_digest for i in infos}) == 1 and infos[0].refs_digest != 0 and all(i.alike_ready for i in infos)

    def _broken(self, component: list[int]) -> list[tuple[int, int]]:
        """The pairs of vehicles of ``component`` (sorted) whose committed plans keep d_safe (less the check's
        ``SAFETY_SLACK_M``) from another's now and over the period under way (samples 0-2), and come closer later.
        Where a vehicle is on its new plan and another's command was lost, the two plans keep d_safe over the window
        only (:meth:`_constraints`) and must be re-planned apart before it ends. (A pair that stands closer already
        is not one: counted too, such pairs took every turn, and the others none.) Every agent that knows the same
        committed plans derives the same."""
        s = self.s
        known = [q for q in component if q in s.committed]
        pairs = [(a, b) for i, a in enumerate(known) for b in known[i + 1:] if b in s.conflicts.get(a, ())]
        if not pairs:
            return []
        a, b = self._pair_plans(pairs)
        d = self.cfg.controller.safety_distance_m - SAFETY_SLACK_M
        # apart now and over the period under way, closer later: a pair that already stands closer is not a break
        broken = (min_distances_between_samples(a[:, :3], b[:, :3]) >= d) & \
            (min_distances_between_samples(a[:, 2:], b[:, 2:]) < d)
        return [pair for pair, c in zip(pairs, broken) if c]

    def _pair_plans(self, pairs: list[tuple[int, int]]) -> tuple[np.ndarray, np.ndarray]:
        """The committed plans' positions (P, T+1, 2) of the first and of the second vehicle of each pair."""
        s = self.s
        return np.array([s.committed[x][:, :2] for x, _ in pairs]), np.array([s.committed[y][:, :2] for _, y in pairs])

    def _unsettled(self, q: int) -> bool:
        """Vehicle q (not mine) follows an older command than the previous step's, and its commit of the previous step
        has not come, nor word that it made none: that commit says whether its cluster agreed (:meth:`_not_taken`,
        whether the component takes turns), so where q is in my conflict component it is waited for, and asked for, as
        a missing one: every agent of the component decides on the same data. (Not waited for, a late one split a
        component: the agents without it planned a cluster with that vehicle as a member, which took turns.)"""
        s = self.s
        return q != self.id and bool(s.controlled[q]) and s.command_step(q) < s.step - 1 \
            and s.step - 1 not in self._plans.get(q, {}) and (q, s.step - 1) not in self._no_commit

    def _urgent(self, broken: list[tuple[int, int]]) -> bool:
        """Some broken pair's committed plans come closer than d_safe (at the samples) within
        ``controller.committed_robust_steps`` + 2 periods: a step later the break would be one sample from the window,
        over which every new plan of the pair must keep d_safe from the other's committed plan, which no plan near
        theirs does once the break is inside. Such a pair re-plans now, not only in the broken pairs' turn (every
        other step): left for the next one, its joint plans failed the check in every step after, and the vehicles
        came 0.105 m close (crossing of 8, 20 % loss on both links, seed 4; docs/results.md §31)."""
        d = self.cfg.controller.safety_distance_m - SAFETY_SLACK_M
        a, b = self._pair_plans(broken)
        soon = self.cfg.controller.committed_robust_steps + 3
        return bool((np.hypot(*(a[:, :soon] - b[:, :soon]).transpose(2, 0, 1)) < d).any())

    def _not_taken(self, q: int) -> bool:
        """Vehicle q committed a new plan in the previous step, and the state list says it follows an older
        command whose plan differs (a hold or a turn not taken changes nothing)."""
        s = self.s
        c = s.command_step(q)
        if s.step == 0 or c >= s.step - 1:
            return False
        new, old = self._plans.get(q, {}).get(s.step - 1), self._plans.get(q, {}).get(c)
        if new is None or old is None:
            return False  # not known: q is missing (or skipped the step), which is handled as such
        old = shifted_committed(old, s.step - 1 - c)
        return bool(np.abs(new[:, :2] - old[:, :2]).max() > 1e-9)

    def _parked(self, q: int) -> bool:
        """Within the goal tolerance, slower than ``PARKED_SPEED_MPS`` and on a committed plan that is too: a
        cluster's OCP must not push it on (it cannot back up). A real vehicle creeps the last millimetres to
        where its plan stands (the µCar's speed lag and positioning noise: 1-2 cm/s for a second or two after it
        stopped); a stricter limit let such a vehicle drop out of being parked, and a cluster's plan then pushed
        it past its goal into the row behind it."""
        sc, state = self.cfg.scenario, self.s.states[q]
        goal = self.refs.trackers[q].path.points[-1, :3]
        standing = abs(state[SPEED]) < PARKED_SPEED_MPS and bool(stands(self.s.committed[q]))
        return bool(standing and np.hypot(*(state[:2] - goal[:2])) <= sc.goal_tolerance_m
                    and abs(np.remainder(state[2] - goal[2] + np.pi, 2 * np.pi) - np.pi) <= sc.goal_tolerance_rad)

    def _constraints(self) -> list[tuple[int, np.ndarray]]:
        """(vehicle, plan) pairs that my cluster's new plans must keep away from, each for every member but
        the vehicle itself: the committed plans of everyone outside my cluster, the new plans of the
        conflicting vehicles of clusters before mine (which it waits for) and, over the first
        ``controller.committed_robust_steps`` periods only, the committed plans of my members and of those
        vehicles. A vehicle can end up on its committed plan instead of its new one (its cluster's message
        or its command did not arrive in time); the step after, everyone knows (the state list says which
        command each vehicle follows) and re-plans from there, but the periods up to then are fixed: the
        short window keeps them safe whichever of its two plans each vehicle is on. A plan cut to the window
        ends there (``len(plan) < T + 1``)."""
        s = self.s
        k = self.cfg.controller.committed_robust_steps + 1
        out = [(q, c) for q, c in s.committed.items() if q not in s.cluster]
        out += [(q, np.asarray(s.inbox[q].plans[0], dtype=float)) for q in s.higher]
        out += [(q, s.committed[q][:k]) for q in (*s.cluster, *s.higher) if k > 1]
        return out

    def _lead(self) -> list[PlanMessage]:
        """Solve the cluster's OCP, check it, send the members their plans and commit mine."""
        s = self.s
        members = list(s.cluster)
        plans, held = self._solve(members, self._constraints())
        s.group_plans = plans
        depth = 1 + max((s.inbox[q].round for q in s.higher), default=-1)
        out = self._cluster_message(members, plans, held, depth) if len(members) > 1 and not s.alike else []
        own, held = self._heard(members, plans, held)
        return out + self._decide(own, "hold" if held else "ok", held=held, depth=depth)

    def _solve(self, members: list[int], others: list[tuple[int, np.ndarray]]) -> tuple[np.ndarray, bool]:
        """The OCP of ``members`` (my cluster, or me alone) against the plans ``others`` ((vehicle, plan) pairs, each
        for every member but the vehicle itself): the checked plans (M, T+1, 5) of least cost, or the committed ones
        and True (held) if none passed the check."""
        s, cc = self.s, self.cfg.controller
        mine = np.array([s.committed[j] for j in members])  # (M, T+1, 5)

        def relevant(q: int) -> bool:  # the plan can come near a member's new plan
            return any(q in s.conflicts.get(j, ()) for j in members)

        # the nearest constraining plans are the OCP's hard obstacles; the check covers all of them
        def nearest(q: int, p: np.ndarray) -> float:  # how close plan p of vehicle q comes to another member's plan
            rows = [a for a, j in enumerate(members) if j != q]
            k = min(len(p), mine.shape[1])
            return float(min_distances_between_samples(mine[rows, :k, :2], np.repeat(p[None, :k, :2], len(rows), 0)).min())

        # my members' committed plans over the window are the OCP's own window constraints, not slots
        near = sorted((nearest(q, p), e) for e, (q, p) in enumerate(others)
                      if relevant(q) and q not in members)[:cc.committed_slots]
        slots = [others[e] for _, e in near]
        hard = np.full((len(slots), self.n_p, 2), FAR_AWAY_M)  # a plan cut to a window: far away after it
        for o, (_, p) in enumerate(slots):
            hard[o, :len(p) - 1] = p[1:, :2]

        ocp = self.solvers.get(len(members), len(hard), tube=True)
        a, b = [x for x, _ in ocp.pairs], [y for _, y in ocp.pairs]
        pair_margins = self._margins(mine[a], mine[b]) if ocp.pairs else np.zeros(0)
        window = self._margins(mine[a, :ocp.window + 1], mine[b, :ocp.window + 1]) if ocp.window else None
        obstacle_margins = np.zeros((len(members), len(slots)))  # no slot holds a member's plan
        for o, (_, p) in enumerate(slots):
            obstacle_margins[:, o] = self._margins(mine, np.repeat(p[None], len(members), 0))
        refs, weights = np.array([self.refs.trajectory(j, self.n_p, self.dt_s) for j in members]), self._weights(members)
        start = self._plan_start(members, mine)
        fronts = self._front_distances(members, mine, slots, ocp) if ocp.front_m else None
        plans, held, cost = mine, True, np.inf  # the checked plans of least cost so far (none: hold)

        def solve_from(warm: np.ndarray) -> bool:  # whether the solver converged
            nonlocal plans, held, cost
            res = ocp.solve(start, refs, weights, hard, warm,
                            tube=(mine[:, 1:, :2], cc.committed_tube_m), stop_at_end=True, pair_margins_m=pair_margins,
                            obstacle_margins_m=obstacle_margins.reshape(len(members), len(slots)),
                            first_inputs=mine[:, 1, SPEED:STEER + 1], window_margins_m=window,
                            front_distances_m=fronts)
            s.solver_time_ns += int(res.solve_time_s * 1e9)
            s.solves += 1
            self.solver_effort += res.work
            if res.cost < (cost * (1.0 - cc.committed_side_start_gain) if np.isfinite(cost) else np.inf):
                new = self.model.rollout_many(start, res.states[:, 1:, SPEED:STEER + 1], self.dt_s)
                if self._verify(members, mine, new, others):
                    plans, held, cost = new, False, res.cost
            return res.success

        s.solver_failures += not solve_from(mine)
        for warm in self._side_starts(mine, refs, start, None if held else plans):
            solve_from(warm)
        return plans, held

    def _unheard_by(self) -> set[int]:
        """The vehicles that asked me for my commit of the previous step or the one before (``PHASE_RESEND``): my
        messages may not reach them, and one that lacks my commit keeps its committed plan (it waits for mine in vain)."""
        return {q for q, step in self._asked.items() if step >= self.s.step - 2}

    def _heard(self, members: list[int], plans: np.ndarray, held: bool) -> tuple[np.ndarray, bool]:
        """My plan of my cluster's plans (M, T+1, 5) (``held``: they are the committed ones), and whether it is held,
        where members may not have heard me (:meth:`_unheard_by`). Such a member keeps its committed plan, as far as I
        can tell: my plan must keep the safety distance from that over the whole horizon, not only over the window
        (and from its new plan over the window, in case it heard me after all). If mine does not, I plan alone, with
        every other member's plan of the cluster and committed plan the other way round, and hold if that fails too:
        the members that heard me follow their plans of the cluster, which my plan then keeps clear of."""
        s = self.s
        me, asked = members.index(self.id), self._unheard_by()
        unheard = [a for a, q in enumerate(members) if q in asked and q in s.committed and a != me]
        if not unheard or self._keep_apart(np.repeat(plans[me:me + 1], len(unheard), 0),
                                           np.array([s.committed[members[a]] for a in unheard])):
            return plans[me], held
        k = self.cfg.controller.committed_robust_steps + 1
        others = [(q, p) for q, p in self._constraints() if q not in members]  # outside the cluster, as for it
        for a, q in enumerate(members):
            if a != me:
                committed = s.committed.get(q, plans[a])  # a member I know no committed plan of: it follows the cluster's
                expected, alternative = (committed, plans[a]) if a in unheard else (plans[a], committed)
                others += [(q, expected), (q, alternative[:k])]
        alone, held_alone = self._solve([self.id], others)
        return alone[0], held_alone

    def _side_starts(self, mine: np.ndarray, refs: np.ndarray, start: np.ndarray,
                     plans: np.ndarray | None) -> list[np.ndarray]:
        """More initial guesses for a cluster's OCP after the one from its committed plans mine (M, T+1, 5), whose
        checked plans are ``plans`` (None: they failed the check), for a cluster of 2 up to
        ``controller.committed_side_starts_max`` vehicles where they brake a member whose reference (M, T, >=3) meets
        another's head-on (:func:`head_on`), or that starts in another's way (:func:`ahead_of_each_other`; it drives
        less than ``SIDE_STALL_FRACTION`` of its reference's way, from where it starts): every committed plan shifted
        sideways by the tube's radius (ramped in over the first ``SIDE_RAMP_SAMPLES`` samples), all to the left and all
        to the right, driven at ``SIDE_START_MPS`` at least.
        The OCP is not convex, and its solution from the committed plans is the optimum nearest to them: where two
        vehicles drive at each other, both brake, step after step, and stop nose to nose (a forward-only vehicle
        cannot leave that). From a start to one side the solver finds the plans in which they pass each other on
        that side, if there are such plans within the tubes."""
        cc = self.cfg.controller
        if not 2 <= len(mine) <= cc.committed_side_starts_max:
            return []
        near_m = conflict_threshold_m(self.cfg)
        facing = sorted({*head_on(refs, near_m), *ahead_of_each_other(start, near_m)})
        if not facing:
            return []
        if plans is not None:
            way = polyline_lengths(np.concatenate([start[facing, None, :2], refs[facing, :, :2]], axis=1))
            driven = polyline_lengths(plans[facing, :, :2])
            if not (driven < SIDE_STALL_FRACTION * way).any():
                return []
        ramp = np.minimum(np.arange(mine.shape[1]) / SIDE_RAMP_SAMPLES, 1.0) * cc.committed_tube_m
        right = np.stack([np.sin(mine[:, :, YAW]), -np.cos(mine[:, :, YAW])], axis=-1) * ramp[None, :, None]
        starts = []
        for side in (-1.0, 1.0):  # left, right
            warm = mine.copy()
            warm[:, :, :2] += side * right
            warm[:, 1:, SPEED] = np.maximum(warm[:, 1:, SPEED], SIDE_START_MPS)
            starts.append(warm)
        return starts

    def _margins(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """Each pair's margin (P,) for plans a (P, T+1, 5) and b (P, k, 5): the full safety margin, or what the
        committed plans leave of it (so that the committed plans stay feasible, and a tight pair cannot make the
        whole problem infeasible), over the samples the OCP constrains (2 on), less the check's ``SAFETY_SLACK_M``,
        unless both plans stand (slower than ``PARKED_SPEED_MPS``): with it, every new plan of a standing pair that
        its references pull together (two vehicles stuck nose to nose) came 0.1 mm closer, step after step, down to
        d_safe, and µCars a few millimetres off their plans overlapped."""
        cc = self.cfg.controller
        k = min(a.shape[1], b.shape[1])
        if k <= 2:
            return np.zeros(len(a))
        gap = np.hypot(*(a[:, 2:k, :2] - b[:, 2:k, :2]).transpose(2, 0, 1)).min(axis=1)
        standing = stands(a[:, :k]) & stands(b[:, :k])
        return np.minimum(np.maximum(gap - cc.safety_distance_m - np.where(standing, 0.0, SAFETY_SLACK_M), 0.0),
                          cc.safety_margin_m)  # np.clip's call costs ten times as much

    def _front_distances(self, members: list[int], mine: np.ndarray, slots: list[tuple[int, np.ndarray]],
                         ocp: MultiVehicleOcp) -> np.ndarray:
        """The tube OCP's front distances (``front_distances_m``, (M, M - 1 + K)): at the end of its plan, each
        member's front point, ``controller.committed_front_clearance_m`` ahead, keeps the safety distance (or what its
        committed plan leaves of it, so that it stays feasible) from each vehicle that stands (its committed plan, or
        its plan in the slot, at rest), where that plan has it: one that stops with its nose against a standing
        vehicle leaves one of them nowhere to go forward. None for a member that arrives (closer to its goal than
        ``controller.committed_arrival_m``: it stops there for good), nor from a plan cut to the window."""
        cc = self.cfg.controller
        m = len(members)
        ends = mine[:, -1]
        tips = ends[:, :2] + ocp.front_m * np.column_stack([np.cos(ends[:, YAW]), np.sin(ends[:, YAW])])
        # every other vehicle's end (the members, then the slots) and whether it stands (a cut plan ends far away)
        there = np.array([*ends[:, :2], *(p[-1, :2] for _, p in slots)]).reshape(-1, 2)
        still = np.array([*stands(mine), *(len(p) == mine.shape[1] and bool(stands(p)) for _, p in slots)])
        need = np.minimum(cc.safety_distance_m, np.hypot(*(tips[:, None] - there[None]).transpose(2, 0, 1)))
        need = np.where(still[None] & (self._left_m(members) >= cc.committed_arrival_m)[:, None], need, 0.0)
        rows, columns = _others(m, len(slots))
        out = np.zeros((m, m - 1 + ocp.k_obs))
        out[:, :columns.shape[1]] = need[rows, columns]
        return out

    def _plan_start(self, members: list[int], mine: np.ndarray) -> np.ndarray:
        """Where the members' new plans start (M, 5): where their committed plans have them now, for a vehicle
        within ``controller.plan_anchor_m`` of it, so that the committed plan is a feasible point of the OCP and
        a standing vehicle does not creep (re-planned from the measured pose, a standing vehicle whose plans only
        drive forward creeps forward with the positioning's noise, step by step); where the state list says, for
        one farther off, and for one that arrives (closer to its goal than ``controller.committed_arrival_m``
        along its path) and moves (at ``PARKED_SPEED_MPS`` or faster), so that its last approach takes out its
        tracking error."""
        cc = self.cfg.controller
        measured = self.s.states[members]
        off = np.hypot(*(measured[:, :2] - mine[:, 0, :2]).T)
        # standing: slower than PARKED_SPEED_MPS now and over the next period (an arriving vehicle that creeps the
        # last millimetres, planned from its measured poses, crept on with the positioning noise, into a vehicle
        # standing nose to nose with it: formation of 8, seed 5, 50 ms Ethernet, 30 ms WiFi)
        standing = stands(mine[:, :2])
        anchored = (off <= cc.plan_anchor_m) & (standing | (self._left_m(members) >= cc.committed_arrival_m))
        return np.where(anchored[:, None], mine[:, 0], measured)

    def _weights(self, members: list[int]) -> np.ndarray:
        """Cost weights of the cluster's vehicles: 1, and ``controller.committed_arrival_weight`` for one
        whose goal is closer along its path than ``controller.committed_arrival_m``: the cluster's common
        optimum must not buy the others' progress by pushing an arriving vehicle past its goal, which
        forward driving cannot undo."""
        cc = self.cfg.controller
        return np.where(self._left_m(members) < cc.committed_arrival_m, cc.committed_arrival_weight, 1.0)

    def _left_m(self, members: list[int]) -> np.ndarray:
        """(M,) how far each member still has to go along its reference path to its goal [m]."""
        return np.array([self.refs.trackers[j].path.length_m - (self.refs.trackers[j].s or 0.0) for j in members])

    def _verify(self, members: list[int], mine: np.ndarray, plans: np.ndarray,
                others: list[tuple[int, np.ndarray]]) -> bool:
        """The feasibility check: every member's plan starts with its committed plan's first period, ends
        at rest, keeps within its tube, and keeps the safety distance to every other member's new plan and to
        every plan of :meth:`_constraints` (over its length)."""
        cc = self.cfg.controller
        if not np.isfinite(plans).all() or np.abs(plans[:, -1, SPEED]).max() > 1e-9:
            return False
        if np.abs(plans[:, 1, SPEED:STEER + 1] - mine[:, 1, SPEED:STEER + 1]).max() > 1e-9:
            return False
        if np.hypot(*(plans[:, 1:, :2] - mine[:, 1:, :2]).transpose(2, 0, 1)).max() > cc.committed_tube_m + TUBE_SLACK_M:
            return False

        # the first period is the committed plan's (checked when it was committed): from sample 2 on, and between
        # the samples from 1 on; a plan cut to a window: over the window only. Checked at once by length (<= the
        # members'): the members' pairs and the outside plans
        full = plans.shape[1]
        by_length: dict[int, list[tuple[int, np.ndarray]]] = {full: [(a, plans[b]) for a in range(len(members))
                                                                     for b in range(a + 1, len(members))]}
        for a, j in enumerate(members):
            for q, p in others:
                if q != j:
                    by_length.setdefault(min(len(p), full), []).append((a, p))
        return all(self._keep_apart(plans[[a for a, _ in group], :k], np.array([p[:k] for _, p in group]))
                   for k, group in by_length.items() if group)

    def _keep_apart(self, new: np.ndarray, other: np.ndarray) -> bool:
        """Plans new (P, k, >=2) keep the safety distance to plans other (P, k, >=2) of the same length k, at the
        samples from 2 on (less ``SAFETY_SLACK_M``) and between them from 1 on (less ``BETWEEN_SLACK_M``)."""
        d_safe = self.cfg.controller.safety_distance_m
        if new.shape[1] <= 2:
            return True
        a, b = new[:, :, :2], other[:, :, :2]
        sampled = np.hypot(*(a[:, 2:] - b[:, 2:]).transpose(2, 0, 1)).min()
        return bool(sampled >= d_safe - SAFETY_SLACK_M
                    and min_distances_between_samples(a[:, 1:], b[:, 1:]).min() >= d_safe - BETWEEN_SLACK_M)

    def _hold(self, status: str, deadline_missed: bool = False) -> list[PlanMessage]:
        """Keep my committed plan (brake if it is void); a leader tells its members to keep theirs."""
        s = self.s
        plan = s.committed.get(self.id)
        if plan is None or self.id in s.void:
            plan = braking_plan(s.states[self.id], self.model, self.n_p, self.dt_s)
        out = []
        if s.leader == self.id and len(s.cluster) > 1:
            held = np.array([s.committed[j] if j in s.committed else
                             braking_plan(s.states[j], self.model, self.n_p, self.dt_s) for j in s.cluster])
            out += self._cluster_message(list(s.cluster), held, held=True, depth=0)
        out += self._decide(plan, status, held=True, deadline_missed=deadline_missed, depth=0)
        self._stamp_time()
        return out

    def _cluster_message(self, members: list[int], plans: np.ndarray, held: bool, depth: int) -> list[PlanMessage]:
        """The leader's plans (M, T+1, 5) for its members (``held``: they are the committed plans), in
        ``controller.committed_copies`` copies."""
        msg = PlanMessage(sender=self.id, step=self.s.step, outer=0, round=depth, phase=PHASE_CLUSTER,
                          vehicle_ids=np.array(members, dtype=np.int64), plans=plans.copy(), final=True, infeasible=held)
        self.s.cluster_msg = msg
        return [msg] * self.cfg.controller.committed_copies

    def _decide(self, plan: np.ndarray, status: str, held: bool, depth: int,
                deadline_missed: bool = False) -> list[PlanMessage]:
        s = self.s
        turns = s.turns_until
        if deadline_missed:
            # a message waited for in vain (late or lost): my cluster may not have agreed (its other members
            # may follow plans made with mine); my component takes turns for a while, which needs no
            # agreement within a step
            turns = max(turns, s.step + self.cfg.controller.committed_turns_steps)
        self._keep_plan(self.id, s.step, plan, CommitInfo(turns, s.refs_digest, s.alike_ready))
        command = plan_command(self.node, s.step, self.id, s.sim_time_ns, self.dt_s, plan, held)
        metrics = AgentMetrics(sender=self.id, step=s.step, computation_time_ns=0, solver_time_ns=s.solver_time_ns,
                               sync_rounds=depth + 1, outer_iterations=max(s.solves, 1),
                               solver_failures=s.solver_failures, fallback=held, deadline_missed=deadline_missed,
                               inconsistency_m=0.0, neighbours=s.conflicts.get(self.id, ()), status=status)
        self.result = StepResult(commands=(command,), metrics=metrics, plans={self.id: plan}, copies={self.id: plan})
        ids = np.array(sorted((self.id, *s.recipients)), dtype=np.int64)
        commit = PlanMessage(sender=self.id, step=s.step, outer=0, round=depth, phase=PHASE_COMMIT, vehicle_ids=ids,
                             plans=plan[None].copy(), final=True, infeasible=held, turns_until=turns,
                             refs_digest=s.refs_digest, alike_ready=s.alike_ready)
        return [commit] * self.cfg.controller.committed_copies

    def _stamp_time(self) -> None:
        if self.result is not None and self.s is not None:
            self.result.metrics = replace(self.result.metrics, computation_time_ns=self.s.compute_ns)
