"""The central controller through the controller interface: one command per vehicle, fallbacks by rule."""

import numpy as np
import pytest

from agent.cmpc import CentralController
from agent.factory import make_controller
from agent.ocp import OcpResult
from common.config import build_config
from common.geometry import min_distance_between_samples
from common.messages import VehicleStates
from common.nodes import CENTRAL, Node
from common.scenario import Scenario

CFG = build_config({}, ["controller.horizon_steps=8"])


def _scenario(starts, goals):
    return Scenario((4.0, 4.0), tuple(starts), tuple(goals), 0.0, 1, "test")


def _states(sc):
    s = np.zeros((sc.n, 5))
    s[:, :3] = np.array(sc.starts)
    return VehicleStates(sender="lab", step=0, sim_time_ns=0, states=s)


def test_one_step_gives_every_vehicle_a_command_and_is_decided_at_once():
    sc = _scenario([(0.5, 1.0, 0.0), (0.5, 2.0, 0.0)], [(3.5, 1.0, 0.0), (3.5, 2.0, 0.0)])
    ctrl = make_controller("cmpc", CENTRAL, sc.paths(CFG), CFG)
    assert ctrl.status().phase == "idle"
    assert ctrl.begin_step(_states(sc)) == [] and ctrl.advance() == [] and ctrl.abort_step("x") == []
    r = ctrl.result
    assert [c.vehicle_id for c in r.commands] == [0, 1] and {c.sender for c in r.commands} == {CENTRAL.wire}
    assert r.metrics.sender == CENTRAL.wire and r.metrics.status == "ok" and not r.metrics.fallback
    assert ctrl.status().decided and ctrl.neighbours_at(_states(sc)) == ()
    for c in r.commands:  # both drive off along +x within the limits
        assert np.all(c.inputs[:, 0] >= 0) and np.all(c.inputs[:, 0] <= CFG.vehicle.max_speed_mps + 1e-9)
        assert c.plan[-1, 0] > c.plan[0, 0]


def test_head_on_pair_keeps_the_safety_distance_in_its_plans():
    sc = _scenario([(1.2, 2.0, 0.0), (2.8, 2.0, np.pi)], [(3.5, 2.0, 0.0), (0.5, 2.0, np.pi)])
    ctrl = CentralController(sc.paths(CFG), CFG)
    msg = _states(sc)
    for step in range(4):
        ctrl.begin_step(VehicleStates(sender="lab", step=step, sim_time_ns=step * 200_000_000, states=msg.states))
        plans = ctrl.result.plans
        assert min_distance_between_samples(plans[0][:, :2], plans[1][:, :2]) >= CFG.controller.safety_distance_m - 1e-3
        msg = VehicleStates(sender="lab", step=step + 1, sim_time_ns=0, states=np.array([plans[0][1], plans[1][1]]))


def _failed(states):
    """A solver result that did not converge and whose plans collide (both at the origin)."""
    return OcpResult(states=np.zeros((2, CFG.controller.horizon_steps + 1, 5)), success=False, status="fail",
                     iterations=100, solve_time_s=0.0, cost=0.0)


def test_an_unusable_solution_falls_back_to_braking_then_to_the_shifted_previous_plans():
    sc = _scenario([(0.5, 1.0, 0.0), (0.5, 2.0, 0.0)], [(3.5, 1.0, 0.0), (3.5, 2.0, 0.0)])
    ctrl = CentralController(sc.paths(CFG), CFG)
    good = ctrl.ocp.solve
    ctrl.ocp.solve = lambda *a, **k: _failed(a[0])
    moving = _states(sc).states.copy()
    moving[:, 3] = 0.4
    ctrl.begin_step(VehicleStates(sender="lab", step=0, sim_time_ns=0, states=moving))
    r = ctrl.result
    assert r.metrics.fallback and r.metrics.status == "infeasible" and r.metrics.solver_failures == 1
    speeds = r.plans[0][:, 3]
    assert np.all(np.diff(speeds) < 0) or speeds[-1] == 0.0  # braking from 0.4 m/s
    ctrl.ocp.solve = good
    ctrl.begin_step(VehicleStates(sender="lab", step=1, sim_time_ns=200_000_000, states=moving))
    prev = ctrl.result.plans
    ctrl.ocp.solve = lambda *a, **k: _failed(a[0])
    ctrl.begin_step(VehicleStates(sender="lab", step=2, sim_time_ns=400_000_000, states=moving))
    shifted = ctrl.result.plans
    for j in (0, 1):  # the previous plan one period on, starting from the measured state
        assert np.array_equal(shifted[j][0], moving[j])
        assert np.array_equal(shifted[j][1:-1], prev[j][2:])


def test_the_factory_refuses_a_controller_on_the_wrong_node():
    sc = _scenario([(0.5, 1.0, 0.0)], [(3.5, 1.0, 0.0)])
    with pytest.raises(ValueError, match="central node"):
        make_controller("cmpc", Node.agent(0), sc.paths(CFG), CFG)
    with pytest.raises(ValueError, match="agent node"):
        make_controller("scdmpc", CENTRAL, sc.paths(CFG), CFG)
    with pytest.raises(ValueError, match="unknown controller"):
        make_controller("dmpc", CENTRAL, sc.paths(CFG), CFG)
