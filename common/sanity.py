"""Message sanity: whether a decoded message is plausible where it is accepted (issue 15, item 3).

The codec checks types and shapes; these check what a well-formed but forged or corrupted message
could still get wrong: the sender against the key it came on, the step against the receiver's
current step, values against physical bounds. Each check returns why the message is refused, or
None; :class:`Limits` holds what a message of one run may hold. The receivers (the lab for commands, plans and metrics; the agents for state lists and
plans) record or count a refused message and let it have no effect.

Bounds are generous on purpose: a real message is never near them (a plan stays in the area and
within the vehicle's limits up to the solver's tolerance), a forged one with absurd values is.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from common.config import Config
from common.messages import RESEND_PHASES, AgentMetrics, Command, PlanMessage, VehicleStates
from common.scenario import Scenario

AREA_SLACK_M = 1.0  # a state or plan this far outside the area is not a vehicle of the lab
SPEED_SLACK = 1.5  # |speed| up to this times the vehicle's limit (the µCar overshoots a little)
STEERING_SLACK_RAD = 0.2
MAX_POSE_AGE_NS = 1_000_000_000
MAX_COMPUTE_NS = 3_600 * 10**9  # an hour per step: the lab's step timeout ends a step long before
MAX_COUNT = 100_000  # rounds, iterations, failures in one step (the protocol's limits are far below)


@dataclass(frozen=True)
class Limits:
    """What a message of one run may hold: the scenario's area, the vehicles' limits, the controller's timing."""

    n: int  # vehicles
    area_m: tuple[float, float]
    max_speed_mps: float  # |speed|, the slack included
    max_steering_rad: float  # |steering|, the slack included
    dt_ns: int
    horizon_steps: int
    steps: int  # of the run

    @staticmethod
    def of(cfg: Config, scenario: Scenario) -> Limits:
        v = cfg.vehicle
        return Limits(n=scenario.n, area_m=tuple(scenario.area_m), dt_ns=int(round(cfg.controller.dt_s * 1e9)),  # type: ignore[arg-type]
                      max_speed_mps=SPEED_SLACK * max(v.max_speed_mps, abs(v.min_speed_mps)),
                      max_steering_rad=v.max_steering_rad + STEERING_SLACK_RAD, horizon_steps=cfg.controller.horizon_steps,
                      steps=int(round(cfg.sim.duration_s / cfg.controller.dt_s)))


def _bounded(values: np.ndarray, lim: Limits, what: str) -> str | None:
    """Why states (..., 5) [x, y, yaw, speed, steering] are outside the physical bounds, or None."""
    if values.size == 0:
        return None
    if not np.isfinite(values).all():
        return f"{what}: not finite"
    flat = values.reshape(-1, values.shape[-1])
    lo, hi = flat.min(axis=0), flat.max(axis=0)  # two reductions for every column (each costs microseconds)
    w, h = lim.area_m
    if lo[0] < -AREA_SLACK_M or hi[0] > w + AREA_SLACK_M or lo[1] < -AREA_SLACK_M or hi[1] > h + AREA_SLACK_M:
        return f"{what}: a position outside the area ({w:g} x {h:g} m, +-{AREA_SLACK_M:g} m)"
    return _limits_exceeded(max(-lo[3], hi[3]), max(-lo[4], hi[4]), lim, what)


def _inputs_bounded(speed: np.ndarray, steer: np.ndarray, lim: Limits, what: str) -> str | None:
    """Why speeds and steering angles (finite) exceed the vehicles' limits, or None."""
    return _limits_exceeded(np.abs(speed).max(), np.abs(steer).max(), lim, what)


def _limits_exceeded(speed: float, steer: float, lim: Limits, what: str) -> str | None:
    """Why the largest |speed| and |steering angle| exceed the vehicles' limits, or None."""
    if speed > lim.max_speed_mps:
        return f"{what}: a speed of {speed:.3g} m/s (at most {lim.max_speed_mps:.3g})"
    if steer > lim.max_steering_rad:
        return f"{what}: a steering angle of {steer:.3g} rad (at most {lim.max_steering_rad:.3g})"
    return None


def _plausible_step(step: int, now: int, before: int, after: int) -> str | None:
    if not now - before <= step <= now + after:
        return f"step {step} at step {now} (expected {max(now - before, 0)}..{now + after})"
    return None


def command_problem(cmd: Command, key_vehicle: int | None, lab_step: int, lim: Limits) -> str | None:
    """A command on vehicle ``key_vehicle``'s key while the lab is at ``lab_step``. It belongs to a step whose
    state list went out (none later), not older than a horizon (a plant keeps the newest); its timing is the
    controller's; its inputs and plan are within the vehicle's bounds."""
    if key_vehicle is None or cmd.vehicle_id != key_vehicle or not 0 <= key_vehicle < lim.n or cmd.inputs.ndim != 2:
        return f"command for vehicle {cmd.vehicle_id} on the key of {key_vehicle}"
    problem = _plausible_step(cmd.step, lab_step, lim.horizon_steps, 0)
    if problem:
        return f"command of {problem}"
    if cmd.dt_ns != lim.dt_ns or cmd.start_time_ns != cmd.step * lim.dt_ns:
        return f"command timing {cmd.start_time_ns} + k {cmd.dt_ns} ns (expected step x {lim.dt_ns} ns)"
    if cmd.inputs.shape[1] != 2 or not 0 < len(cmd.inputs) <= lim.horizon_steps + 1:
        return f"command inputs of shape {cmd.inputs.shape}"
    if not np.isfinite(cmd.inputs).all():
        return "command inputs: not finite"
    return _inputs_bounded(cmd.inputs[:, 0], cmd.inputs[:, 1], lim, "command inputs") \
        or _bounded(cmd.plan, lim, "command plan")


def plan_problem(msg: PlanMessage, key_sender: int | None, step: int, lim: Limits) -> str | None:
    """A protocol message on ``key_sender``'s egress or link key while the receiver is at ``step``: a round of
    the previous, the current or the next step (an agent that got its state list first; a request for a lost
    commit or its answer: up to a horizon old), of a sub-graph the sender is in, with plans within bounds."""
    if msg.sender != key_sender:
        return f"sender {msg.sender} on the key of {key_sender}"
    # a request for a lost commit, and its answer, concern an earlier step and can be late (answered by an agent
    # that got it late): up to a horizon old, as a commit can still be the plan a vehicle follows
    problem = _plausible_step(msg.step, step, lim.horizon_steps if msg.phase in RESEND_PHASES else 1, 1)
    if problem:
        return f"plan message of {problem}"
    ids = msg.vehicle_ids.tolist()  # a short list: Python is faster here than numpy's reductions
    if len(ids) > lim.n or (ids and (min(ids) < 0 or max(ids) >= lim.n)) or len(set(ids)) != len(ids):
        return f"vehicle ids {ids[:8]} (expected distinct ids 0..{lim.n - 1})"
    if not 0 <= msg.outer <= MAX_COUNT or not 0 <= msg.round <= MAX_COUNT:
        return f"outer iteration {msg.outer}, round {msg.round} (expected 0..{MAX_COUNT})"
    return _bounded(msg.plans, lim, "plans")


def metrics_problem(m: AgentMetrics, lab_step: int) -> str | None:
    """An agent's metrics while the lab is at ``lab_step``: of a step that began, with counts within the
    protocol's limits and times within an hour."""
    problem = _plausible_step(m.step, lab_step, lab_step, 0)
    if problem:
        return f"metrics of {problem}"
    if not (0 <= m.computation_time_ns <= MAX_COMPUTE_NS and 0 <= m.solver_time_ns <= MAX_COMPUTE_NS):
        return f"computation time {m.computation_time_ns} ns, solver time {m.solver_time_ns} ns (expected 0..1 h)"
    if not all(0 <= v <= MAX_COUNT for v in (m.sync_rounds, m.outer_iterations, m.solver_failures, m.round)):
        return (f"sync rounds {m.sync_rounds}, outer iterations {m.outer_iterations}, solver failures "
                f"{m.solver_failures}, round {m.round} (expected 0..{MAX_COUNT})")
    if not (math.isfinite(m.inconsistency_m) and 0 <= m.inconsistency_m <= 100.0):
        return f"inconsistency {m.inconsistency_m} m"
    return None


def states_problem(msg: VehicleStates, last_step: int, lim: Limits) -> str | None:
    """A state list for an agent that answered up to ``last_step``: from the lab, newer, of a step of the run
    (its simulated time the step's), poses within the area and at most a second old."""
    if msg.sender != "lab":
        return f"state list from {msg.sender!r} (expected the lab)"
    if msg.states.shape != (lim.n, 5):
        return f"state list of shape {msg.states.shape}, expected ({lim.n}, 5)"
    if msg.step <= last_step or msg.step > lim.steps:
        return f"state list of step {msg.step} (at step {last_step}; the run has {lim.steps})"
    if msg.sim_time_ns != msg.step * lim.dt_ns:
        return f"state list of step {msg.step} at simulated time {msg.sim_time_ns} ns"
    if not 0 <= msg.pose_age_ns <= MAX_POSE_AGE_NS:
        return f"poses {msg.pose_age_ns} ns old (expected 0..1 s)"
    return _bounded(msg.states, lim, "states")
