"""Run metrics against hand-built steps: coupling, conflicts, collisions, deadlines, formation."""

import numpy as np
import pytest

from common.config import build_config
from common.messages import AgentMetrics
from common.metrics import NO_AGENT_STATUS, RunMetrics
from common.scenario import Scenario

CFG = build_config({}, [])


def _scenario(starts, goals):
    return Scenario((4.0, 4.0), tuple(starts), tuple(goals), 0.0, 1, "test")


def _two_apart(controller):
    sc = _scenario([(1.0, 1.0, 0.0), (1.0, 2.0, 0.0)], [(3.0, 1.0, 0.0), (3.0, 2.0, 0.0)])
    return RunMetrics(CFG, sc, sc.paths(CFG), controller), sc


def _states(sc):
    s = np.zeros((sc.n, 5))
    s[:, :3] = np.array(sc.starts)
    return s


def _plans_in_conflict(states):
    """Both vehicles' plans run along the same line 0.1 m apart: closer than the 0.25 m safety distance."""
    t = np.linspace(0, 1, CFG.controller.horizon_steps + 1)
    a = np.zeros((len(t), 5))
    a[:, 0], a[:, 1] = 1.0 + t, 1.5
    b = a.copy()
    b[:, 1] = 1.6
    return [a, b]


def _metrics(sender, neighbours=(), **kw):
    base = dict(sender=sender, step=0, computation_time_ns=5_000_000, solver_time_ns=1_000_000, sync_rounds=2,
                outer_iterations=1, solver_failures=0, fallback=False, deadline_missed=False, inconsistency_m=0.0,
                neighbours=tuple(neighbours), status="ok")
    base.update(kw)
    return AgentMetrics(**base)


def test_a_step_no_agent_answered_counts_conflicts_of_uncoupled_vehicles_as_uncoupled():
    # the bug: a placeholder with a negative sender made an SCDMPC step look central, so every pair
    # counted as coupled and this conflict of two uncoupled vehicles as a safety violation
    m, sc = _two_apart("scdmpc")
    states = _states(sc)
    m.record_step(0, 0.0, states, [states], _plans_in_conflict(states), [])
    assert m.safety_violations == 0
    assert m.uncoupled_plan_conflicts == 1
    assert m.deadline_misses == 1  # nobody answered
    assert m.per_step[-1]["statuses"] == [NO_AGENT_STATUS]
    assert m.summary(1)["max_computation_time_ms"] == 0.0


def test_coupled_conflict_is_a_safety_violation_and_central_couples_every_pair():
    states = None
    for controller, metrics in (("scdmpc", [_metrics(0, (1,)), _metrics(1, (0,))]), ("cmpc", [_metrics(-1)])):
        m, sc = _two_apart(controller)
        states = _states(sc)
        m.record_step(0, 0.0, states, [states], _plans_in_conflict(states), metrics)
        assert (m.safety_violations, m.uncoupled_plan_conflicts) == (1, 0), controller
        assert m.deadline_misses == 0


def test_deadline_flag_and_per_step_figures():
    m, sc = _two_apart("scdmpc")
    states = _states(sc)
    plans = [np.repeat(states[k:k + 1], CFG.controller.horizon_steps + 1, axis=0) for k in range(2)]
    m.record_step(0, 0.0, states, [states], plans, [_metrics(0, fallback=True, sync_rounds=4),
                                                     _metrics(1, computation_time_ns=9_000_000, outer_iterations=3)],
                  deadline_missed=True)
    s = m.summary(1)
    assert s["deadline_misses"] == 1 and s["fallbacks"] == 1
    assert s["max_computation_time_ms"] == pytest.approx(9.0)
    assert s["sync_rounds_max"] == 4 and s["outer_iterations_max"] == 3
    assert s["min_distance_m"] == pytest.approx(1.0)
    assert s["collisions"] == 0 and s["safety_violations"] == 0


def test_collision_and_min_distance_from_the_substates():
    m, sc = _two_apart("scdmpc")
    states = _states(sc)
    overlap = states.copy()
    overlap[1, :2] = overlap[0, :2] + [0.05, 0.0]  # footprints 0.22 x 0.107 m overlap
    plans = [np.repeat(states[k:k + 1], CFG.controller.horizon_steps + 1, axis=0) for k in range(2)]
    m.record_step(0, 0.0, states, [states, overlap], plans, [_metrics(0), _metrics(1)])
    assert m.collision_steps == 1
    assert m.min_distance_m == pytest.approx(0.05)


def test_path_deviation_is_the_distance_to_the_reference_path():
    m, sc = _two_apart("scdmpc")
    states = _states(sc)
    states[1, 1] += 0.1  # vehicle 1 is 0.1 m beside its straight path
    plans = [np.repeat(states[k:k + 1], CFG.controller.horizon_steps + 1, axis=0) for k in range(2)]
    m.record_step(0, 0.0, states, [states], plans, [_metrics(0), _metrics(1)])
    assert m.per_step[-1]["path_dev_m"] == pytest.approx([0.0, 0.1], abs=1e-6)
    assert m.summary(1)["path_deviation_m"] == pytest.approx(0.05, abs=1e-6)


def test_formation_is_reached_within_the_goal_tolerance():
    m, sc = _two_apart("scdmpc")
    goals = np.zeros((2, 5))
    goals[:, :3] = np.array(sc.goals)
    near = goals.copy()
    near[0, 0] += CFG.scenario.goal_tolerance_m * 0.9
    assert m.check_formation(1.0, near) and m.reached_at_s == 1.0
    far = goals.copy()
    far[1, 0] += CFG.scenario.goal_tolerance_m * 1.1
    m2, _ = _two_apart("scdmpc")
    assert not m2.check_formation(1.0, far) and m2.reached_at_s is None


def _still(m, states, steps):
    for _ in range(steps):
        m.check_deadlocks(states)


def test_a_vehicle_standing_off_its_goal_for_the_window_is_a_deadlock():
    m, sc = _two_apart("scdmpc")
    states = _states(sc)
    window = int(round(CFG.scenario.deadlock_window_s / CFG.controller.dt_s))
    _still(m, states, window)  # the window is not full yet: nobody has stood for 5 s
    assert m.summary(1)["deadlocks"] == 0
    _still(m, states, 1)
    _still(m, states, 4)
    s = m.summary(1)
    assert s["deadlocks"] == 2  # both stand off their goals
    assert s["deadlock_time_s"] == pytest.approx(2 * (CFG.scenario.deadlock_window_s + 4 * CFG.controller.dt_s))


def test_moving_vehicles_and_vehicles_at_their_goal_are_not_deadlocked():
    m, sc = _two_apart("scdmpc")
    states = _states(sc)
    at_goal = np.zeros_like(states)
    at_goal[:, :3] = np.array(sc.goals)
    for k in range(60):
        moving = states.copy()
        moving[0, 0] += 0.01 * k  # 5 cm per second: it moves
        moving[1] = at_goal[1]  # parked at its goal
        m.check_deadlocks(moving)
    assert m.summary(1)["deadlocks"] == 0 and m.summary(1)["deadlock_time_s"] == 0.0


def test_a_vehicle_whose_agent_is_lost_is_not_a_deadlock():
    m, sc = _two_apart("scdmpc")
    states = _states(sc)
    for _ in range(40):
        m.check_deadlocks(states, controlled=np.array([True, False]))
    assert m.summary(1)["deadlocks"] == 1


def test_min_distance_counts_the_initial_configuration():
    sc = _scenario([(1.0, 1.0, 0.0), (1.0, 1.26, 0.0)], [(3.0, 1.0, 0.0), (3.0, 2.0, 0.0)])
    m = RunMetrics(CFG, sc, sc.paths(CFG), "scdmpc")
    start = _states(sc)
    apart = start.copy()
    apart[1, 1] = 1.5  # they move apart within the step
    plans = [np.repeat(start[k:k + 1], CFG.controller.horizon_steps + 1, axis=0) for k in range(2)]
    m.record_step(0, 0.0, start, [apart], plans, [_metrics(0), _metrics(1)])
    assert m.min_distance_m == pytest.approx(0.26)


def test_how_far_counts_the_vehicles_at_their_goals_and_the_share_of_the_way_left():
    m, sc = _two_apart("scdmpc")  # each 2 m from its goal
    assert m.summary(1)["vehicles_at_goal"] == 0 and m.summary(1)["goal_distance_left"] == 1.0  # no step yet: at the start
    end = _states(sc)
    end[0, :3] = sc.goals[0]  # arrived
    end[1, 0] = 2.5  # 0.5 m left of 2 m
    assert not m.check_formation(1.0, end)
    s = m.summary(1)
    assert s["vehicles_at_goal"] == 1
    assert s["goal_distance_left"] == pytest.approx(0.5 / 4.0)
    end[1, :3] = sc.goals[1]
    assert m.check_formation(1.2, end) and m.summary(1)["vehicles_at_goal"] == 2 and m.summary(1)["goal_distance_left"] == 0.0
