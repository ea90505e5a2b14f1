"""The OCP on hand-built cases: straight tracking, limits, and a crossing with the safety distance."""

import casadi as ca
import numpy as np
import pytest

from agent.ocp import BufferedSolver, MultiVehicleOcp, align_reference_yaw
from common.config import Config
from common.model import VehicleModel

CFG = Config()
MODEL = VehicleModel(CFG.vehicle)


def _line_ref(x0, y0, yaw, v, steps=15, dt=0.2):
    t = dt * np.arange(1, steps + 1)
    return np.column_stack([x0 + v * t * np.cos(yaw), y0 + v * t * np.sin(yaw), np.full(steps, yaw), np.full(steps, v)])


@pytest.mark.parametrize("solver", ["fatrop", "ipopt"])
def test_single_vehicle_tracks_a_straight_reference_within_limits(solver):
    ocp = MultiVehicleOcp(MODEL, CFG.controller, 1, [], 0, solver=solver)
    z0 = np.array([[0.5, 0.5, 0.0, 0.5, 0.0]])
    res = ocp.solve(z0, _line_ref(0.5, 0.5, 0.0, 0.5)[None], np.ones(1))
    assert res.success
    plan = res.states[0]
    assert plan[-1, 0] == pytest.approx(0.5 + 0.5 * 3.0, abs=0.02)
    assert np.abs(plan[:, 1] - 0.5).max() < 1e-3
    # dynamics: the plan is a rollout of its own inputs
    assert MODEL.rollout(plan[0], plan[1:, 3:5], 0.2) == pytest.approx(plan, abs=1e-6)


def test_the_buffered_solver_gives_the_functions_solution_and_its_own_calls_statistics():
    # a buffer evaluates in memory of its own: its statistics must be its last call's, not the function's
    x, p = ca.SX.sym("x", 2), ca.SX.sym("p")
    solver = ca.nlpsol("s", "ipopt", {"x": x, "p": p, "f": ca.sumsqr(x - p) ** 2, "g": x[0] + x[1]},
                       {"print_time": False, "ipopt": {"print_level": 0, "sb": "yes"}})
    buffered = BufferedSolver(solver, 2, np.array([-10.0]), np.array([10.0]))
    bounds = (np.full(2, -1e3), np.full(2, 1e3))
    for target in (3.0, 300.0, 3.0):
        xs, f = buffered(np.ones(2), np.array([target]), *bounds)
        stats = buffered.stats()
        ref = solver(x0=np.ones(2), p=target, lbx=bounds[0], ubx=bounds[1], lbg=-10.0, ubg=10.0)
        assert np.array_equal(xs, np.asarray(ref["x"]).ravel()) and f == float(ref["f"])
        assert stats["iter_count"] == solver.stats()["iter_count"] and stats["success"] == solver.stats()["success"]
    solver(x0=np.ones(2), p=300.0, lbx=bounds[0], ubx=bounds[1], lbg=-10.0, ubg=10.0)  # the function's own call ...
    assert buffered.stats()["iter_count"] != solver.stats()["iter_count"]  # ... is not the buffer's last one


def test_a_problem_solved_just_before_is_given_again_only_where_the_ocp_remembers_its_solves():
    """A bank shared by the agents of one process (the members of a cluster solved alike set up the same problem) gives
    the one solve to each, and charges its time (replayed_ns); an agent process's own OCP solves every call."""
    z0 = np.array([[0.5, 0.5, 0.0, 0.5, 0.0]])
    refs = _line_ref(0.5, 0.5, 0.0, 0.5)[None]
    for remember in (False, True):
        ocp = MultiVehicleOcp(MODEL, CFG.controller, 1, [], 0)
        ocp.remember_solves, ocp.solve_log = remember, []
        first, again = ocp.solve(z0, refs, np.ones(1)), ocp.solve(z0, refs, np.ones(1))
        assert np.array_equal(first.states, again.states)
        assert len(ocp.solve_log) == (1 if remember else 2)
        assert (ocp.replayed_ns > 0) == remember


def test_a_recorded_solve_says_its_iterations_and_fatrops_share_of_its_time():
    """The benchmarks' record of a solve: the result's iterations, and fatrop's search directions (its own linear
    algebra) as a part of the solve's wall time; Ipopt does not say."""
    z0 = np.array([[0.5, 0.5, 0.0, 0.5, 0.0]])
    refs = _line_ref(0.5, 0.5, 0.0, 0.5)[None]
    for solver in ("fatrop", "ipopt"):
        ocp = MultiVehicleOcp(MODEL, CFG.controller, 1, [], 0, solver=solver)
        ocp.solve_log = []
        result = ocp.solve(z0, refs, np.ones(1))
        (record,) = ocp.solve_log
        assert record.iterations == result.iterations >= 1 and record.solve_time_s == result.solve_time_s
        if solver == "fatrop":
            assert 0 < record.search_direction_s < record.solve_time_s
        else:
            assert np.isnan(record.search_direction_s)


def test_acceleration_limit_binds_from_standstill():
    ocp = MultiVehicleOcp(MODEL, CFG.controller, 1, [], 0)
    z0 = np.array([[0.5, 0.5, 0.0, 0.0, 0.0]])
    res = ocp.solve(z0, _line_ref(0.5, 0.5, 0.0, 0.8)[None], np.ones(1))
    speeds = res.states[0, :, 3]
    assert np.diff(speeds).max() <= CFG.vehicle.max_acceleration_mps2 * 0.2 + 1e-6
    assert speeds.max() <= CFG.vehicle.max_speed_mps + 1e-6


@pytest.mark.parametrize("solver", ["fatrop", "ipopt"])
def test_crossing_vehicles_keep_the_safety_distance(solver):
    # both references reach (2, 2) at about the same time (5 cm apart: an exactly symmetric
    # crossing is a saddle point on which fatrop stalls; ipopt solves it, see DESIGN notes)
    ocp = MultiVehicleOcp(MODEL, CFG.controller, 2, None, 0, solver=solver)
    z0 = np.array([[1.05, 2.0, 0.0, 0.5, 0.0], [2.0, 1.0, np.pi / 2, 0.5, 0.0]])
    refs = np.array([_line_ref(1.05, 2.0, 0.0, 0.5), _line_ref(2.0, 1.0, np.pi / 2, 0.5)])
    res = ocp.solve(z0, refs, np.ones(2))
    assert res.success
    d = np.hypot(*(res.states[0, 1:, :2] - res.states[1, 1:, :2]).T)
    assert d.min() >= CFG.controller.safety_distance_m + CFG.controller.safety_margin_m - 1e-4


def test_reference_yaw_is_aligned_to_the_vehicle_not_wrapped():
    refs = np.zeros((1, 3, 4))
    refs[0, :, 2] = [3.0, 3.1, 3.2]
    out = align_reference_yaw(refs, np.array([-3.1]))
    assert out[0, :, 2] == pytest.approx(np.array([3.0, 3.1, 3.2]) - 2 * np.pi)


def _platoon(robust_steps: int, solver: str | None = None, full: bool = False):
    """Vehicle 1 drives 0.35 m ahead of vehicle 0, both committed to 0.5 m/s; both are asked to stop at once."""
    from dataclasses import replace

    cc = replace(CFG.controller, committed_robust_steps=robust_steps)
    ocp = MultiVehicleOcp(MODEL, cc, 2, None, 0, tube=True, solver=solver)
    z0 = np.array([[1.0, 2.0, 0.0, 0.5, 0.0], [1.35, 2.0, 0.0, 0.5, 0.0]])
    committed = np.array([np.vstack([z0[j], np.column_stack([_line_ref(z0[j, 0], 2.0, 0.0, 0.5), np.zeros(15)])])
                          for j in range(2)])
    refs = np.array([_line_ref(1.0, 2.0, 0.0, 0.0), _line_ref(1.35, 2.0, 0.0, 0.0)])
    res = ocp.solve(z0, refs, np.ones(2), tube=(committed[:, 1:, :2], 5.0), pair_margins_m=np.zeros(1),
                    window_margins_m=np.zeros(1), first_inputs=committed[:, 1, 3:5])
    assert res.success
    if full:
        return ocp, res
    # vehicle 1's new plan against vehicle 0's committed plan (which vehicle 0 may still be on)
    return ocp, np.hypot(*(res.states[1, :, :2] - committed[0, :, :2]).T)


def test_fatrop_solves_a_tube_ocp_as_ipopt_does():
    fatrop, a = _platoon(4, full=True)
    ipopt, b = _platoon(4, solver="ipopt", full=True)
    assert (fatrop.solver_name, ipopt.solver_name) == ("fatrop", "ipopt")  # auto: fatrop
    assert np.abs(a.states - b.states).max() < 1e-3  # the same optimum (both at tolerance 1e-5)


def _nose_to_side(front_m: float, solver: str | None = None):
    """A vehicle drives straight (in a tube up to 0.2 m beyond x = 1.6) towards another that stands across its way
    (a hard obstacle), and its reference runs on through it; its front point (``front_m`` ahead) must keep the safety
    distance from the other at the end of its plan."""
    from dataclasses import replace

    cc = replace(CFG.controller, committed_front_clearance_m=front_m)
    ocp = MultiVehicleOcp(MODEL, cc, 1, None, 1, tube=True, solver=solver)
    z0 = np.array([[1.0, 2.0, 0.0, 0.5, 0.0]])
    ref = _line_ref(1.0, 2.0, 0.0, 0.5)
    centres = np.column_stack([np.minimum(ref[:, 0], 1.6), ref[:, 1]])
    standing = np.tile([2.0, 2.03], (15, 1))  # 3 cm aside: straight at it is a saddle point
    d = CFG.controller.safety_distance_m
    res = ocp.solve(z0, ref[None], np.ones(1), standing[None], hard=1, tube=(centres[None], 0.2), stop_at_end=True,
                    obstacle_margins_m=np.zeros((1, 1)), first_inputs=np.array([[0.5, 0.0]]),
                    front_distances_m=np.array([[d]]) if front_m else None)
    assert res.success
    end = res.states[0, -1]
    tip = end[:2] + 0.15 * np.array([np.cos(end[2]), np.sin(end[2])])
    return ocp, float(np.hypot(*(tip - standing[-1]))), res


def test_a_tube_ocps_obstacles_are_hard_without_slack_variables_and_both_solvers_agree():
    ocp, gap, a = _nose_to_side(0.15)
    ipopt, _, b = _nose_to_side(0.15, solver="ipopt")
    # no slack variables (fixed at 0 as bounds, they made fatrop's restoration run away): states and inputs only
    assert ocp.n_slack == 0 and ocp.n_w == ocp.m * (5 * (ocp.np_ + 1) + 2 * ocp.np_)
    assert (ocp.solver_name, ipopt.solver_name) == ("fatrop", "ipopt")
    assert np.abs(a.states - b.states).max() < 1e-3
    # the paper variant's local OCP keeps its soft obstacles: one slack per slot and stage
    paper = MultiVehicleOcp(MODEL, CFG.controller, 1, None, 2)
    assert paper.n_slack == 2 and paper.n_w == 5 * (paper.np_ + 1) + (2 + 2) * paper.np_


def test_a_tube_ocp_keeps_a_vehicle_from_ending_its_plan_with_its_nose_against_another():
    d = CFG.controller.safety_distance_m
    ocp, tip_gap, _ = _nose_to_side(0.15)
    assert ocp.front_m == 0.15
    assert tip_gap >= d - 1e-4
    # without the front clearance it drives on until the centres are d_safe apart: its nose 0.1 m from the other
    ocp, tip_gap, _ = _nose_to_side(0.0)
    assert ocp.front_m == 0.0
    assert tip_gap < d - 0.05
