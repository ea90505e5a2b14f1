"""Message sanity on hand-built messages: the real ones pass, each forgery of issue 15 is refused with a reason."""

from dataclasses import replace

import numpy as np
import pytest

from common import sanity
from common.config import build_config
from common.messages import PHASE_SYNC, RESEND_PHASES, AgentMetrics, Command, PlanMessage, VehicleStates
from common.scenario import Scenario, formation

CFG = build_config({}, [])
N, HORIZON, DT_NS = 4, CFG.controller.horizon_steps, int(CFG.controller.dt_s * 1e9)
LIM = sanity.Limits.of(CFG, formation(N, 1, CFG))


def _plan(x0: float = 1.0) -> np.ndarray:
    p = np.zeros((HORIZON + 1, 5))
    p[:, 0] = x0 + 0.1 * np.arange(HORIZON + 1)
    p[:, 1] = 2.0
    p[:, 3] = 0.5
    return p


def _command(step: int = 5) -> Command:
    plan = _plan()
    return Command(sender=1, step=step, vehicle_id=1, start_time_ns=step * DT_NS, dt_ns=DT_NS, inputs=plan[1:, 3:].copy(),
                   plan=plan)


def _plan_message(step: int = 5) -> PlanMessage:
    return PlanMessage(sender=1, step=step, outer=0, round=1, phase=PHASE_SYNC, vehicle_ids=np.array([0, 1, 3]),
                       plans=np.stack([_plan(0.5), _plan(1.0), _plan(2.0)]))


def _metrics(step: int = 5) -> AgentMetrics:
    return AgentMetrics(sender=1, step=step, computation_time_ns=80_000_000, solver_time_ns=60_000_000, sync_rounds=2,
                        outer_iterations=1, solver_failures=0, fallback=False, deadline_missed=False, inconsistency_m=0.0)


def _states(step: int = 6) -> VehicleStates:
    states = np.array([[0.5 + j, 1.0, 0.0, 0.3, 0.1] for j in range(N)])
    return VehicleStates(sender="lab", step=step, sim_time_ns=step * DT_NS, states=states, pose_age_ns=20_000_000)


def test_real_messages_pass():
    assert sanity.command_problem(_command(), 1, 5, LIM) is None
    assert sanity.command_problem(_command(3), 1, 5, LIM) is None  # late, but a plant keeps the newest
    assert sanity.plan_problem(_plan_message(), 1, 5, LIM) is None
    assert sanity.plan_problem(_plan_message(6), 1, 5, LIM) is None  # a neighbour that is a step ahead
    # a commit sent again on request, and a request, come late (answered by an agent that got it late)
    for phase in RESEND_PHASES:
        assert sanity.plan_problem(replace(_plan_message(3), phase=phase), 1, 5, LIM) is None
        old = replace(_plan_message(5 - LIM.horizon_steps - 1), phase=phase)
        assert "step" in (sanity.plan_problem(old, 1, 5, LIM) or "")  # older than a horizon: refused
    assert sanity.metrics_problem(_metrics(), 5) is None
    assert sanity.states_problem(_states(), 5, LIM) is None
    assert sanity.states_problem(_states(0), -1, LIM) is None  # the first one


@pytest.mark.parametrize("cmd, why", [
    (_command(10**12), "step"),  # the huge step: it would lock the plant
    (_command(6), "step"),  # a step whose state list has not gone out
    (replace(_command(), vehicle_id=2), "key of 1"),
    (replace(_command(), start_time_ns=0), "timing"),
    (replace(_command(), dt_ns=1), "timing"),
    (replace(_command(), inputs=np.full((HORIZON, 2), 0.8) * [10, 1]), "speed"),  # 8 m/s
    (replace(_command(), inputs=np.full((HORIZON, 2), np.nan)), "finite"),
    (replace(_command(), plan=_plan(50.0)), "outside the area"),
])
def test_forged_commands_are_refused(cmd, why):
    problem = sanity.command_problem(cmd, 1, 5, LIM)
    assert problem is not None and why in problem, problem


@pytest.mark.parametrize("msg, why", [
    (replace(_plan_message(), sender=2), "key of 1"),
    (_plan_message(10**9), "step"),  # the fake abort notices for future steps
    (_plan_message(7), "step"),
    (_plan_message(3), "step"),
    (replace(_plan_message(), vehicle_ids=np.array([0, 1, 9])), "ids"),
    (replace(_plan_message(), vehicle_ids=np.array([1, 1, 3])), "ids"),
    (replace(_plan_message(), round=10**9), "round"),
    (replace(_plan_message(), plans=np.stack([_plan(0.5), _plan(1e6), _plan(2.0)])), "outside the area"),
])
def test_forged_plans_are_refused(msg, why):
    problem = sanity.plan_problem(msg, 1, 5, LIM)
    assert problem is not None and why in problem, problem


@pytest.mark.parametrize("m, why", [
    (replace(_metrics(), computation_time_ns=int(4.6e12 * 1e6)), "computation time"),  # the 4.6e12 ms
    (replace(_metrics(), sync_rounds=10**9), "sync rounds"),
    (replace(_metrics(), solver_time_ns=-1), "solver time"),
    (replace(_metrics(), inconsistency_m=float("inf")), "inconsistency"),
    (_metrics(6), "step"),
])
def test_forged_metrics_are_refused(m, why):
    problem = sanity.metrics_problem(m, 5)
    assert problem is not None and why in problem, problem


@pytest.mark.parametrize("msg, why", [
    (_states(10**12), "step"),  # the huge step: it made the agent ignore every real state list
    (_states(5), "step"),  # repeated
    (replace(_states(), sender="agent/2"), "expected the lab"),
    (replace(_states(), sim_time_ns=0), "simulated time"),
    (replace(_states(), pose_age_ns=10**15), "old"),
    (replace(_states(), states=np.ones((N, 5)) * [1e3, 1, 1, 1, 1]), "outside the area"),
    (replace(_states(), states=np.ones((3, 5))), "shape"),
])
def test_forged_state_lists_are_refused(msg, why):
    problem = sanity.states_problem(msg, 5, LIM)
    assert problem is not None and why in problem, problem


def test_the_bounds_are_the_scenarios_area_not_the_configs():
    big = Scenario((10.0, 6.0), ((1.0, 1.0, 0.0),) * N, ((9.0, 5.0, 0.0),) * N, 0.0, 1, "test")
    far = replace(_states(), states=np.tile([9.5, 5.5, 0.0, 0.3, 0.0], (N, 1)))
    assert sanity.states_problem(far, 5, sanity.Limits.of(CFG, big)) is None
    assert "outside the area" in sanity.states_problem(far, 5, LIM)  # the 4 x 4 m formation
