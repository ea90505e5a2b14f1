"""Run metrics (DESIGN.md §6) and the run summary: one implementation for sim, fleet and report.

:class:`RunMetrics` is fed, step by step, the ground-truth states, the sub-step states, the
applied plans and the agents' :class:`AgentMetrics`; :meth:`RunMetrics.summary` gives the
``summary.json`` dictionary (keys documented in docs/summary.md).
"""

from __future__ import annotations

import math
from array import array
from dataclasses import dataclass, field

import numpy as np

from common.config import Config
from common.geometry import colliding_pairs, pairwise_distances
from common.messages import AgentMetrics, StepRecord
from common.model import SPEED
from common.scenario import FleetReferences, ReferencePath, Scenario

NO_AGENT_STATUS = "no agent"  # the status of a step in which no agent's metrics counted


@dataclass
class RunMetrics:
    """Accumulates the per-step figures of one run."""

    cfg: Config
    scenario: Scenario
    paths: list[ReferencePath]
    controller: str
    refs: FleetReferences = field(init=False)
    steps: int = 0
    path_dev: np.ndarray = field(init=False)
    speed_dev: np.ndarray = field(init=False)
    min_distance_m: float = math.inf
    collision_steps: int = 0
    safety_violations: int = 0
    uncoupled_plan_conflicts: int = 0
    reached_at_s: float | None = None
    keep_steps: bool = True  # keep every step's figures in per_step (False: only the last one; a long-running lab)
    # per-step series the summary's maxima and percentiles need: packed arrays (8 bytes a value), so a
    # long run's lab stays small
    step_compute_ms: array = field(default_factory=lambda: array("d"))
    step_solver_ms: array = field(default_factory=lambda: array("d"))
    inconsistency: array = field(default_factory=lambda: array("d"))
    sync_rounds: array = field(default_factory=lambda: array("q"))
    outer_iterations: array = field(default_factory=lambda: array("q"))
    deadline_misses: int = 0
    fallbacks: int = 0
    solver_failures: int = 0
    per_step: list[dict] = field(default_factory=list)
    _recent: list[np.ndarray] = field(default_factory=list)  # positions (N, 2) of the last deadlock window
    stuck: np.ndarray = field(init=False)  # (N,) bool: in a deadlock now
    ever_stuck: np.ndarray = field(init=False)  # (N,) bool
    deadlock_time_s: float = 0.0
    agent_rejoins: int = 0  # agents re-admitted after they were lost (step records' ``lost`` shrank)
    tracking_max_m: float = 0.0  # largest distance of a vehicle from its command's trajectory (StepRecord.tracking_m)
    tracking_sum_m: float = 0.0  # ... summed over the vehicle-steps with a positive one
    tracking_count: int = 0
    _lost_before: set[int] = field(default_factory=set)
    last_states: np.ndarray | None = None  # (N, 5) after the last step (the formation check's states)

    def __post_init__(self) -> None:
        self.refs = FleetReferences(self.paths, self.cfg.vehicle.max_speed_mps)
        self.path_dev = np.zeros(self.scenario.n)
        self.speed_dev = np.zeros(self.scenario.n)
        self.stuck = np.zeros(self.scenario.n, dtype=bool)
        self.ever_stuck = np.zeros(self.scenario.n, dtype=bool)

    def at_goal(self, states: np.ndarray) -> np.ndarray:
        sc = self.cfg.scenario
        goals = np.array(self.scenario.goals)
        dist = np.hypot(states[:, 0] - goals[:, 0], states[:, 1] - goals[:, 1])
        yaw_err = np.abs((states[:, 2] - goals[:, 2] + np.pi) % (2 * np.pi) - np.pi)
        return (dist <= sc.goal_tolerance_m) & (yaw_err <= sc.goal_tolerance_rad)

    def record(self, rec: StepRecord, counted: list[AgentMetrics], step_compute_ms: float | None = None) -> bool:
        """Account one step from the lab's record of it and the metrics that counted in it (the lab, the
        in-process simulation and the report all go through here); True when in formation after the step."""
        dt_s = self.cfg.controller.dt_s
        self.record_step(rec.step, rec.step * dt_s, rec.states, list(rec.substates), list(rec.plans), counted,
                         step_compute_ms, deadline_missed=rec.deadline_missed)
        tracked = np.asarray(rec.tracking_m, dtype=float)
        if len(tracked):
            self.tracking_max_m = max(self.tracking_max_m, float(tracked.max()))
            self.tracking_sum_m += float(tracked[tracked > 0].sum())
            self.tracking_count += int((tracked > 0).sum())
        self.agent_rejoins += len(self._lost_before - set(rec.lost))
        self._lost_before = set(rec.lost)
        lost = set(range(self.scenario.n)) if -1 in rec.lost else set(rec.lost)
        self.check_deadlocks(rec.states, controlled=np.array([j not in lost for j in range(self.scenario.n)]))
        return self.check_formation((rec.step + 1) * dt_s, rec.end_states)

    def check_deadlocks(self, states: np.ndarray, controlled: np.ndarray | None = None) -> None:
        """A controlled vehicle off its goal that stayed within ``deadlock_motion_m`` of where it stands for
        the last ``deadlock_window_s`` is in a deadlock; its time counts from the start of that window."""
        sc, dt_s = self.cfg.scenario, self.cfg.controller.dt_s
        window = max(int(round(sc.deadlock_window_s / dt_s)), 1)
        self._recent = (self._recent + [states[:, :2].copy()])[-(window + 1):]
        if len(self._recent) <= window:
            return
        moved = np.max([np.hypot(*(p - states[:, :2]).T) for p in self._recent], axis=0)
        stuck = (moved <= sc.deadlock_motion_m) & ~self.at_goal(states)
        if controlled is not None:
            stuck &= controlled
        self.deadlock_time_s += float(np.sum(stuck & ~self.stuck)) * window * dt_s + float(np.sum(stuck & self.stuck)) * dt_s
        self.stuck = stuck
        self.ever_stuck |= stuck

    def record_step(self, step: int, t_s: float, states: np.ndarray, substates: list[np.ndarray],
                    plans: list[np.ndarray], agent_metrics: list[AgentMetrics], step_compute_ms: float | None = None,
                    deadline_missed: bool = False) -> None:
        """One control step: states (N, 5) at its start, plant sub-step states after it, applied plans.

        agent_metrics may be empty (no agent answered in time): the step then counts as a deadline
        miss and as nothing else. deadline_missed: the lab saw an answer come late.
        """
        self.steps += 1
        progress = self.refs.update(states, t_s)
        path_dev = [path.distance_to(states[j, :2]) for j, path in enumerate(self.paths)]
        speed_dev = [abs(states[j, SPEED] - float(path.speed_at(progress[j]))) for j, path in enumerate(self.paths)]
        for j in range(len(self.paths)):
            self.path_dev[j] += path_dev[j]
            self.speed_dev[j] += speed_dev[j]
        vcfg = self.cfg.vehicle
        offset = self.cfg.lab.footprint_offset_m if self.cfg.lab.plant == "cpm" else 0.0
        collided = False
        for sub in [states, *substates]:  # the step's start too: the first step's is the initial configuration
            if len(sub) > 1:
                d = pairwise_distances(sub[:, :2])
                np.fill_diagonal(d, np.inf)
                self.min_distance_m = min(self.min_distance_m, float(d.min()))
                if float(d.min()) < math.hypot(vcfg.length_m, vcfg.width_m) + 2 * abs(offset) and \
                        colliding_pairs(sub, vcfg.length_m, vcfg.width_m, offset):
                    collided = True
        self.collision_steps += collided
        d_safe = self.cfg.controller.safety_distance_m
        if self.controller == "cmpc":  # the central controller couples every pair
            coupled = {(a, b) for a in range(len(plans)) for b in range(a + 1, len(plans))}
        else:
            coupled = {(min(m.sender, q), max(m.sender, q)) for m in agent_metrics for q in m.neighbours}
        conflicts = {(a, b) for a in range(len(plans)) for b in range(a + 1, len(plans))
                     if np.hypot(*(plans[a][1:, :2] - plans[b][1:, :2]).T).min() < d_safe - 1e-3}
        self.safety_violations += bool(conflicts & coupled)
        self.uncoupled_plan_conflicts += bool(conflicts - coupled)
        comp = max((m.computation_time_ns for m in agent_metrics), default=0) * 1e-6
        self.step_compute_ms.append(step_compute_ms if step_compute_ms is not None else comp)
        self.step_solver_ms.append(max((m.solver_time_ns for m in agent_metrics), default=0) * 1e-6)
        self.inconsistency.append(max((m.inconsistency_m for m in agent_metrics), default=0.0))
        self.sync_rounds.append(max((m.sync_rounds for m in agent_metrics), default=0))
        self.outer_iterations.append(max((m.outer_iterations for m in agent_metrics), default=0))
        self.deadline_misses += deadline_missed or not agent_metrics or any(m.deadline_missed for m in agent_metrics)
        self.fallbacks += sum(m.fallback for m in agent_metrics)
        self.solver_failures += sum(m.solver_failures for m in agent_metrics)
        if not self.keep_steps:
            self.per_step.clear()
        self.per_step.append({"step": step, "t_s": t_s, "compute_ms": self.step_compute_ms[-1],
                              "path_dev_m": [round(float(d), 6) for d in path_dev],
                              "speed_dev_mps": [round(float(d), 6) for d in speed_dev],
                              "sync_rounds": self.sync_rounds[-1], "outer": self.outer_iterations[-1],
                              "inconsistency_m": self.inconsistency[-1],
                              "fallbacks": int(sum(m.fallback for m in agent_metrics)),
                              "statuses": sorted({m.status for m in agent_metrics}) or [NO_AGENT_STATUS]})

    def check_formation(self, t_s: float, states: np.ndarray) -> bool:
        self.last_states = np.array(states, dtype=float)
        reached = bool(self.at_goal(states).all())
        if reached and self.reached_at_s is None:
            self.reached_at_s = t_s
        return reached

    def how_far(self) -> dict:
        """Where the run ended: vehicles at their goals, and the share of the fleet's start-to-goal distance (straight
        lines, summed over vehicles) still left (0: every vehicle arrived, 1: the fleet stands where it started)."""
        starts, goals = np.array(self.scenario.starts)[:, :2], np.array(self.scenario.goals)[:, :2]
        end = self.last_states[:, :2] if self.last_states is not None else starts
        total = float(np.hypot(*(goals - starts).T).sum())
        left = float(np.hypot(*(goals - end).T).sum())
        at_goal = self.at_goal(self.last_states) if self.last_states is not None else np.zeros(len(starts), dtype=bool)
        return {"vehicles_at_goal": int(at_goal.sum()), "goal_distance_left": round(left / total, 6) if total > 0 else 0.0}

    def summary(self, seed: int | None) -> dict:
        comp = np.array(self.step_compute_ms) if self.step_compute_ms else np.zeros(1)
        return {
            "controller": self.controller,
            "vehicles": self.scenario.n,
            "seed": seed,
            "steps": self.steps,
            "sim_time_s": round(self.steps * self.cfg.controller.dt_s, 9),
            "reached_formation": self.reached_at_s is not None,
            "time_to_formation_s": self.reached_at_s,
            **self.how_far(),
            "collisions": self.collision_steps,
            "min_distance_m": self.min_distance_m if math.isfinite(self.min_distance_m) else None,
            "safety_distance_m": self.cfg.controller.safety_distance_m,
            "safety_violations": self.safety_violations,
            "uncoupled_plan_conflicts": self.uncoupled_plan_conflicts,
            "path_deviation_m": float(self.path_dev.mean()),
            "speed_deviation_mps": float(self.speed_dev.mean()),
            "max_computation_time_ms": float(comp.max()),
            "p50_computation_time_ms": float(np.percentile(comp, 50)),
            "p99_computation_time_ms": float(np.percentile(comp, 99)),
            "max_solver_time_ms": float(max(self.step_solver_ms, default=0.0)),
            "max_inconsistency_m": float(max(self.inconsistency, default=0.0)),
            "sync_rounds_mean": float(np.mean(self.sync_rounds)) if self.sync_rounds else 0.0,
            "sync_rounds_max": int(max(self.sync_rounds, default=0)),
            "outer_iterations_max": int(max(self.outer_iterations, default=0)),
            "deadline_misses": self.deadline_misses,
            "fallbacks": self.fallbacks,
            "solver_failures": self.solver_failures,
            "deadlocks": int(self.ever_stuck.sum()),
            "deadlock_time_s": round(self.deadlock_time_s, 9),
            "agent_rejoins": self.agent_rejoins,
            "max_tracking_error_m": self.tracking_max_m,
            "mean_tracking_error_m": self.tracking_sum_m / self.tracking_count if self.tracking_count else 0.0,
        }
