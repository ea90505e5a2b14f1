"""One frozen dataclass per message type (DESIGN.md §4, Messages).

Every message carries the schema version, the sender, the step and the protocol round it belongs
to. Arrays are numpy arrays (float64 unless noted); :mod:`common.codec` turns them into bytes.
Times are integer nanoseconds; ``sim_time_ns`` is simulation time, other stamps wall clock.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

SCHEMA_VERSION = 1

PHASE_SYNC = 0
PHASE_DECISION = 1
PHASE_ABORT = 2  # the sender gave up this step; receivers fall back too
PHASE_CLUSTER = 4  # committed variant: a cluster leader's plans (aligned with vehicle_ids, its members) for this step
PHASE_COMMIT = 3  # committed variant: the plan the sender applies this step (plans[0]); round: its depth in the priority order
PHASE_RESEND = 5  # committed variant: the sender did not get the other vehicle of vehicle_ids' commit of ``step``; no plans
PHASE_RESENT = 6  # committed variant: a commit of ``step`` sent again, to the agent that asked for it (PHASE_RESEND); no plans:
#   the sender made no commit of that step (it skipped it: its state list did not come)
PHASE_ASK_PLANS = 7  # committed variant: the sender, a member, got its leader's (the other of vehicle_ids) commit of ``step`` and not its plans
PHASE_PLANS_RESENT = 8  # committed variant: a leader's plans of ``step`` sent again to a member that asked (PHASE_ASK_PLANS):
#   vehicle_ids the leader and that member, plans theirs (aligned)
# requests for lost messages and their answers: not part of a step's rounds
RESEND_PHASES = (PHASE_RESEND, PHASE_RESENT, PHASE_ASK_PLANS, PHASE_PLANS_RESENT)


def _all_controlled() -> np.ndarray:
    return np.zeros(0, dtype=np.uint8)


def _no_command_steps() -> np.ndarray:
    return np.zeros(0, dtype=np.int64)


@dataclass(frozen=True)
class VehicleStates:
    """Step trigger and state list from the lab: states (N, 5) [x, y, yaw, speed, steering] by vehicle id.

    controlled: (N,) uint8, 1 where an agent controls the vehicle (0: its agent is gone, the vehicle
    stops by itself); empty means all are controlled. command_steps: (N,) int64, the step of the
    command each vehicle follows from now on (-1: none yet); empty means not known (logs written
    before the field existed). pose_age_ns: the poses were measured this long before sim_time_ns (the
    lab's positioning latency); speed and steering are the inputs in force at sim_time_ns.
    """

    sender: str
    step: int
    sim_time_ns: int
    states: np.ndarray
    controlled: np.ndarray = field(default_factory=_all_controlled)
    command_steps: np.ndarray = field(default_factory=_no_command_steps)
    pose_age_ns: int = 0
    round: int = 0
    schema: int = SCHEMA_VERSION

    def controlled_mask(self) -> np.ndarray:
        n = len(self.states)
        if len(self.controlled) != n:
            return np.ones(n, dtype=bool)
        return np.asarray(self.controlled, dtype=bool)

    def command_step(self, vehicle: int) -> int | None:
        """The step of the command vehicle ``vehicle`` follows (-1: none), or None if not known."""
        return int(self.command_steps[vehicle]) if len(self.command_steps) == len(self.states) else None


@dataclass(frozen=True)
class PlanMessage:
    """One protocol round of agent ``sender``: its copies of the plans of ``vehicle_ids``.

    vehicle_ids: V_sender (sorted); the message is for every agent of it but the sender.
    plans: (M, N_p + 1, 5) predicted states (empty in the decision phase, the sender's own plan only
    in a commit); phase: PHASE_SYNC, PHASE_DECISION, PHASE_ABORT, PHASE_COMMIT, PHASE_CLUSTER, PHASE_RESEND,
    PHASE_RESENT, PHASE_ASK_PLANS or PHASE_PLANS_RESENT; final: the
    sender stopped this phase, these values stay; consistent: the sender's own vehicle's copies
    agreed within tolerance in the previous round; infeasible: decision phase, the OR of the
    infeasibility flags the sender has seen (committed variant: the plan is a kept committed one).
    turns_until: committed variant, in a commit: the sender's conflict component takes turns instead of
    planning together up to this step (-1: it does not). refs_digest: committed variant, in a commit: the digest of the
    sender's references after this step's state list (:meth:`common.scenario.FleetReferences.digest`; 0: none).
    alike_ready: committed variant, in a commit: the sender has the time to solve its cluster's OCP itself in the next step
    (false: a real-time agent over its budget, ``controller.committed_alike_budget``; its cluster is led).
    """

    sender: int
    step: int
    outer: int
    round: int
    phase: int
    vehicle_ids: np.ndarray
    plans: np.ndarray
    final: bool = False
    consistent: bool = False
    infeasible: bool = False
    turns_until: int = -1
    refs_digest: int = 0
    alike_ready: bool = True
    schema: int = SCHEMA_VERSION


def _no_plan() -> np.ndarray:
    return np.zeros((0, 5))


@dataclass(frozen=True)
class Command:
    """Input sequence for a vehicle: inputs (N_p, 2) [speed, steering], each held for dt_ns from start_time_ns.

    plan: (N_p + 1, 5) the predicted states the inputs belong to (for the log and the metrics).
    """

    sender: int
    step: int
    vehicle_id: int
    start_time_ns: int
    dt_ns: int
    inputs: np.ndarray
    plan: np.ndarray = field(default_factory=_no_plan)
    fallback: bool = False
    round: int = 0
    schema: int = SCHEMA_VERSION


@dataclass(frozen=True)
class AgentMetrics:
    """What an agent (or the central controller, sender -1) did in one step."""

    sender: int
    step: int
    computation_time_ns: int
    solver_time_ns: int
    sync_rounds: int
    outer_iterations: int
    solver_failures: int
    fallback: bool
    deadline_missed: bool
    inconsistency_m: float
    neighbours: tuple[int, ...] = field(default_factory=tuple)
    status: str = "ok"
    round: int = 0
    schema: int = SCHEMA_VERSION


@dataclass(frozen=True)
class StepRecord:
    """The lab's account of one control step, logged on ``P/lab/step`` (never sent to agents).

    ``scdmpc report`` recomputes the run's figures from these and the recorded AgentMetrics alone.
    states (N, 5) at the step's start (what the metrics measure); substates (S, N, 5) the plant at
    its sub-steps during the step; end_states (N, 5) after it; plans (N, N_p + 1, 5) the plans in
    force (a vehicle without one: its start state repeated); counted: the senders whose
    AgentMetrics of this step counted (-1 the central controller); deadline_missed: real time, an
    answer came late; inbox_full: messages the lab could not take so far (cumulative); lost: the
    agents whose liveliness token was gone at any time during the step (-1 the central controller; one
    that came back within the step too); oversized: messages the lab
    dropped unread for their size so far (cumulative); tracking_m (N,): each vehicle's largest distance
    during the step from where the command it followed puts it (the trajectory its mid-level controller
    tracks; 0 on the ideal plant and for a vehicle that follows none; empty in logs before the field).
    """

    sender: str
    step: int
    sim_time_ns: int
    states: np.ndarray
    substates: np.ndarray
    end_states: np.ndarray
    plans: np.ndarray
    counted: tuple[int, ...]
    deadline_missed: bool
    inbox_full: int
    lost: tuple[int, ...] = field(default_factory=tuple)
    oversized: int = 0
    tracking_m: np.ndarray = field(default_factory=lambda: np.zeros(0))
    round: int = 0
    schema: int = SCHEMA_VERSION


def _no_payload() -> np.ndarray:
    return np.zeros(0, dtype=np.uint8)


@dataclass(frozen=True)
class ActivationEvent:
    """Lab -> controller, the simulated clock with modelled timing (``sim.timing``): handle one event of the
    simulated time line (:class:`common.activation.Activation`) and answer with its :class:`ActivationPart` s.

    seq: the lab's number of the activation (the answers name it); kind: "state", "plan" or "tick"; start_ns: the
    simulated time the controller starts on it; deadline_ns: a state list's answer deadline (-1: none); payload:
    (B,) uint8, the encoded state list or protocol message (empty for a tick); step: the lab's step (a tick: the
    step whose deadline it is).
    """

    sender: str
    step: int
    seq: int
    kind: str
    start_ns: int
    deadline_ns: int = -1
    payload: np.ndarray = field(default_factory=_no_payload)
    round: int = 0
    schema: int = SCHEMA_VERSION


@dataclass(frozen=True)
class ActivationPart:
    """Controller -> lab: part ``part`` of activation ``seq`` (:class:`common.activation.Part`), sent after what it
    produced: ``messages`` protocol messages on the egress key and ``commands`` commands and ``metrics`` (0 or 1)
    metrics on theirs. effort: the controller's solver effort after the part; begins_step: the step it began (-1:
    none); last: the activation's last part; empty: the activation changed nothing (its only part, with nothing in
    it)."""

    sender: int
    step: int
    seq: int
    part: int
    last: bool
    empty: bool
    messages: int
    commands: int
    metrics: int
    effort: float
    begins_step: int = -1
    round: int = 0
    schema: int = SCHEMA_VERSION


ARRAY_RANKS: dict[tuple[str, str], int] = {
    ("ActivationEvent", "payload"): 1,
    ("VehicleStates", "states"): 2, ("VehicleStates", "controlled"): 1, ("VehicleStates", "command_steps"): 1,
    ("PlanMessage", "vehicle_ids"): 1, ("PlanMessage", "plans"): 3,
    ("Command", "inputs"): 2, ("Command", "plan"): 2,
    ("StepRecord", "states"): 2, ("StepRecord", "substates"): 3, ("StepRecord", "end_states"): 2,
    ("StepRecord", "plans"): 3, ("StepRecord", "tracking_m"): 1,
}
"""The number of dimensions of each array field (the JSON view writes arrays as nested lists)."""

MESSAGE_TYPES: dict[str, type] = {cls.__name__: cls for cls in (VehicleStates, PlanMessage, Command, AgentMetrics,
                                                                 StepRecord, ActivationEvent, ActivationPart)}
