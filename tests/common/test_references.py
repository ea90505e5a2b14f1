"""Reference tracking across a fleet, and the re-planned approach of a vehicle resting beside its goal."""

import numpy as np

from common.config import build_config
from common.scenario import FleetReferences, Scenario

CFG = build_config({}, [])
SCENARIO = Scenario(area_m=(4.0, 4.0), starts=((2.0, 1.0, np.pi / 2),), goals=((2.0, 2.6, np.pi / 2),), approach_m=0.4)


def _feed(refs: FleetReferences, xy_yaw, seconds: float, t0: float = 0.0, speed: float = 0.0) -> float:
    t = t0
    while t < t0 + seconds:
        refs.update(np.array([[*xy_yaw, speed, 0.0]]), t)
        t += 0.2
    return t


def test_a_vehicle_resting_beside_its_goal_gets_a_new_path_from_where_it_stands():
    refs = FleetReferences(SCENARIO.paths(CFG), CFG.vehicle.max_speed_mps, replan=CFG)
    goal = refs.paths[0].points[-1, :3]
    beside = (goal[0] + 0.09, goal[1] + 0.02, goal[2])  # 9 cm to the side: outside the 5 cm tolerance
    t = _feed(refs, beside, CFG.scenario.replan_after_s - 0.4)
    assert refs.replans == 0  # not yet
    _feed(refs, beside, 3.0, t)
    assert refs.replans == 1  # once: on its new path it is at the start, not resting at the end
    new = refs.trackers[0].path
    assert np.hypot(*(new.points[0, :2] - beside[:2])) < 1e-6  # from where it stands ...
    assert np.hypot(*(new.points[-1, :2] - goal[:2])) < 1e-6  # ... to its goal
    assert new.length_m > 1.0  # forward driving only: a loop
    again = FleetReferences(SCENARIO.paths(CFG), CFG.vehicle.max_speed_mps, replan=CFG)
    _feed(again, beside, CFG.scenario.replan_after_s + 2.6)
    assert np.array_equal(again.trackers[0].path.points, new.points)  # every agent derives the same


def test_no_new_path_at_the_goal_while_moving_or_without_replanning():
    at_goal = FleetReferences(SCENARIO.paths(CFG), CFG.vehicle.max_speed_mps, replan=CFG)
    _feed(at_goal, tuple(at_goal.paths[0].points[-1, :3]), 10.0)
    assert at_goal.replans == 0
    off = FleetReferences(SCENARIO.paths(CFG), CFG.vehicle.max_speed_mps)  # the metrics' references: never
    goal = off.paths[0].points[-1, :3]
    _feed(off, (goal[0] + 0.09, goal[1], goal[2]), 10.0)
    assert off.replans == 0
