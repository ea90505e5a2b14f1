"""Reference tracking across a fleet, and the re-planned approach of a vehicle resting beside its goal."""

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from common.config import build_config
from common.families import family_scenario
from common.scenario import FleetReferences, ProgressTracker, ReferencePath, Scenario, _cut_cycles, _find_cycle

CFG = build_config({}, [])
REST = build_config({}, ["scenario.replan_off_path_m=0"])  # the resting rule alone (these vehicles appear beside the goal)
SCENARIO = Scenario(area_m=(4.0, 4.0), starts=((2.0, 1.0, np.pi / 2),), goals=((2.0, 2.6, np.pi / 2),), approach_m=0.4)


def _feed(refs: FleetReferences, xy_yaw, seconds: float, t0: float = 0.0, speed: float = 0.0) -> float:
    t = t0
    while t < t0 + seconds:
        refs.update(np.array([[*xy_yaw, speed, 0.0]]), t)
        t += 0.2
    return t


@settings(max_examples=30, deadline=None)
@given(st.sampled_from([("formation", 8), ("swap", 6), ("crossing", 5), ("corridor", 4)]), st.integers(1, 5))
def test_the_trackers_position_on_its_path_is_the_interpolated_one_at_its_progress(family, seed):
    # the progress is a path point's arc length; where points repeat one (Dubins joins), the last of them
    for path in family_scenario(family[0], family[1], seed, CFG).paths(CFG):
        tr = ProgressTracker(path, CFG.vehicle.max_speed_mps)
        for s in (None, *path.s.tolist()):
            tr.s = s
            assert np.array_equal(tr.xy, np.array(path.xy_at(s or 0.0)))
        tr.s = float(path.s[1]) / 3  # not a point's: interpolated
        assert np.array_equal(tr.xy, np.array(path.xy_at(tr.s)))


@settings(max_examples=40, deadline=None)
@given(st.integers(2, 400), st.integers(2, 400), st.integers(0, 2**32 - 1), st.data())
def test_the_waiting_rules_lookup_says_which_points_are_near_every_fourth_point_of_the_others_rest(n, m, seed, data):
    rng = np.random.default_rng(seed)

    def path(k):
        pts = np.zeros((k, 4))
        pts[:, :2] = rng.uniform(0.0, 1.0, 2) + np.cumsum(rng.normal(0.0, 0.01, (k, 2)), axis=0)
        pts[:, 3] = 0.01 * np.arange(k)
        return ReferencePath(pts, 0.5, 0.5)

    pj, pq = path(n), path(m)
    refs = FleetReferences([pj, pq], 0.5)
    from_j, from_q = data.draw(st.integers(0, n - 1)), data.draw(st.integers(0, m - 1))
    at_j, at_q = data.draw(st.integers(from_j, n - 1)), data.draw(st.integers(from_q, m - 1))
    refs._last_near(0, 1, 0.1, from_j, from_q)  # computed from there, then looked up from further on
    for a in (at_q, from_q, min(at_q + 1, m - 1)):
        last = refs._last_near(0, 1, 0.1, at_j, a)
        want = (np.hypot(*(pj.points[at_j:, None, :2] - pq.points[None, a::4, :2]).transpose(2, 0, 1)) < 0.1).any(axis=1)
        assert np.array_equal(last >= a, want)


def test_a_vehicle_resting_beside_its_goal_gets_a_new_path_from_where_it_stands():
    refs = FleetReferences(SCENARIO.paths(CFG), CFG.vehicle.max_speed_mps, replan=REST)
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
    again = FleetReferences(SCENARIO.paths(CFG), CFG.vehicle.max_speed_mps, replan=REST)
    _feed(again, beside, CFG.scenario.replan_after_s + 2.6)
    assert np.array_equal(again.trackers[0].path.points, new.points)  # every agent derives the same


def test_no_new_path_at_the_goal_while_moving_or_without_replanning():
    at_goal = FleetReferences(SCENARIO.paths(CFG), CFG.vehicle.max_speed_mps, replan=REST)
    _feed(at_goal, tuple(at_goal.paths[0].points[-1, :3]), 10.0)
    assert at_goal.replans == 0
    off = FleetReferences(SCENARIO.paths(CFG), CFG.vehicle.max_speed_mps)  # the metrics' references: never
    goal = off.paths[0].points[-1, :3]
    _feed(off, (goal[0] + 0.09, goal[1], goal[2]), 10.0)
    assert off.replans == 0


# -- waiting for a vehicle that must pass between my goal and another (the rows of a dense formation) -------
# B's goal is in the row above; its path passes between the goals of A and C, 0.22 m from each: parked there,
# A and C would close B's way (the gap is narrower than twice the safety distance)
ROWS = Scenario(area_m=(4.0, 4.0), starts=((1.0, 0.8, np.pi / 2), (2.0, 0.6, np.pi / 2), (3.0, 0.8, np.pi / 2)),
                goals=((1.78, 3.1, np.pi / 2), (2.0, 3.6, np.pi / 2), (2.22, 3.1, np.pi / 2)), approach_m=0.4)


def _rows_refs() -> FleetReferences:
    return FleetReferences(ROWS.paths(CFG), CFG.vehicle.max_speed_mps, replan=CFG)


def _drive(refs: FleetReferences, s_a: float, s_b: float, t_s: float) -> None:
    poses = [p.pose_at(s) for p, s in zip(refs.paths, (s_a, s_b, s_a))]
    refs.update(np.array([[*pose, 0.3, 0.0] for pose in poses]), t_s)


def test_a_vehicle_whose_goal_lies_beside_anothers_path_waits_before_it_until_that_one_passed():
    refs = _rows_refs()
    clearance = CFG.scenario.yield_clearance_m
    _drive(refs, 0.0, 0.0, 0.0)
    assert refs.waits_for == {0: (1,), 2: (1,)}  # A and C wait for B; B's goal is on nobody's way
    stop = refs.stop_s[0]
    assert 0.0 < stop < refs.paths[0].length_m - 0.3
    # where A stops keeps the clearance to B's way
    goal_a = refs.paths[0].points[-1, :2]
    assert refs.paths[1].distance_to(refs.paths[0].pose_at(stop)[:2]) >= clearance - 0.01
    ref = refs.trajectory(0, 40, 0.2)  # A's reference stops there, at rest
    assert abs(refs.paths[0].project(ref[-1, :2]) - stop) < 0.02 and ref[-1, 3] < 0.06  # (the profile ends 2 mm short)
    assert np.all(np.diff([refs.paths[0].project(p) for p in ref[:, :2]]) >= -1e-9)
    # B drives on; once the rest of its path no longer passes between A's and C's goals, A drives to its goal
    t, s_b = 0.2, 0.0
    while 0 in refs.waits_for:
        s_b += 0.1
        t += 0.2
        _drive(refs, 0.0, s_b, t)
        assert s_b < refs.paths[1].length_m
    assert np.hypot(*(refs.paths[1].pose_at(s_b)[:2] - goal_a)) < 2 * clearance  # it had just passed A's goal
    assert refs.paths[1].pose_at(s_b)[1] >= goal_a[1] - 0.05
    ref = refs.trajectory(0, 80, 0.2)
    assert np.hypot(*(ref[-1, :2] - goal_a)) < 0.01  # (the speed profile ends a few mm short)


def test_nobody_waits_for_a_vehicle_that_makes_no_progress_nor_on_the_metrics_references():
    refs = _rows_refs()
    t = 0.0
    while t <= CFG.scenario.yield_patience_s + 0.2:
        _drive(refs, 0.0, 0.0, t)
        t += 0.2
    assert refs.waits_for == {}  # B stood still for longer than the patience
    _drive(refs, 0.0, 0.1, t)
    assert refs.waits_for == {0: (1,), 2: (1,)}  # and it moves again
    metrics = FleetReferences(ROWS.paths(CFG), CFG.vehicle.max_speed_mps)
    metrics.update(np.array([[*p.points[0, :3], 0.0, 0.0] for p in metrics.paths]), 0.0)
    assert metrics.waits_for == {} and metrics.stop_s == {}
    off = FleetReferences(ROWS.paths(CFG), CFG.vehicle.max_speed_mps,
                          replan=build_config({}, ["scenario.yield_clearance_m=0"]))
    _drive(off, 0.0, 0.0, 0.0)
    assert off.waits_for == {}


def test_nobody_waits_where_one_parked_vehicle_is_on_the_way():
    """Head-on in a lane, each goal just behind the other's start: a single parked vehicle does not close a way
    (the OCP plans around it), so nobody waits; without C's goal, A does not wait for B either."""
    lane = Scenario(area_m=(4.0, 4.0), starts=((0.8, 2.0, 0.0), (3.2, 2.1, np.pi)),
                    goals=((3.4, 2.1, 0.0), (0.6, 2.0, np.pi)), approach_m=0.4)
    refs = FleetReferences(lane.paths(CFG), CFG.vehicle.max_speed_mps, replan=CFG)
    refs.update(np.array([[*s, 0.0, 0.0] for s in lane.starts]), 0.0)
    assert refs.waits_for == {}
    two = Scenario(area_m=(4.0, 4.0), starts=ROWS.starts[:2], goals=ROWS.goals[:2], approach_m=0.4)
    refs = FleetReferences(two.paths(CFG), CFG.vehicle.max_speed_mps, replan=CFG)
    refs.update(np.array([[*s, 0.0, 0.0] for s in two.starts]), 0.0)
    assert refs.waits_for == {}


def test_a_cycle_of_waits_is_cut_at_its_smallest_vertex_and_the_rest_is_kept():
    edges = {3: {5}, 5: {7, 9}, 7: {3}, 9: set(), 2: {3}}
    _cut_cycles(edges)
    assert edges == {3: set(), 5: {7, 9}, 7: {3}, 9: set(), 2: {3}}
    two = {4: {1}, 1: {4}}
    _cut_cycles(two)
    assert two == {4: {1}, 1: set()}


@settings(max_examples=40, deadline=None)
@given(st.integers(min_value=2, max_value=8), st.integers(min_value=0, max_value=10_000))
def test_the_waits_of_any_scenario_form_no_cycle_and_are_the_same_in_every_agent(n, seed):
    scenario = family_scenario("random", max(n, 2), seed, CFG)
    a, b = (FleetReferences(scenario.paths(CFG), CFG.vehicle.max_speed_mps, replan=CFG) for _ in range(2))
    for refs in (a, b):
        refs.update(np.array([[*s, 0.0, 0.0] for s in scenario.starts]), 0.0)
    assert a.waits_for == b.waits_for and a.stop_s == b.stop_s
    assert _find_cycle({j: set(q) for j, q in a.waits_for.items()}) is None
    for j in a.waits_for:
        assert j not in a.waits_for[j] and 0.0 <= a.stop_s[j] <= a.paths[j].length_m


def test_a_vehicle_far_off_its_path_gets_a_new_path_from_where_it_stands():
    refs = FleetReferences(SCENARIO.paths(CFG), CFG.vehicle.max_speed_mps, replan=CFG)
    refs.update(np.array([[2.0, 1.0, np.pi / 2, 0.3, 0.0]]), 0.0)
    off = CFG.scenario.replan_off_path_m
    refs.update(np.array([[2.0 + off - 0.02, 1.05, np.pi / 2, 0.3, 0.0]]), 0.2)
    assert refs.replans == 0  # within the limit
    here = (2.0 + off + 0.02, 1.1, np.pi / 2)
    refs.update(np.array([[*here, 0.3, 0.0]]), 0.4)
    assert refs.replans == 1
    assert np.hypot(*(refs.trackers[0].path.points[0, :2] - here[:2])) < 1e-6
    assert np.hypot(*(refs.trackers[0].path.points[-1, :2] - np.array([2.0, 2.6]))) < 1e-6


def test_the_digest_is_the_same_for_the_same_states_seen_and_tells_an_agent_that_missed_one():
    """Two agents that saw the same state lists have the same digest; one that missed the list on which a vehicle began
    to rest beside its goal (its progress and its timer are not the others') has another."""
    a, b = (FleetReferences(SCENARIO.paths(CFG), CFG.vehicle.max_speed_mps, replan=REST) for _ in range(2))
    assert a.digest() == b.digest() > 0
    goal = a.paths[0].points[-1, :3]
    beside = np.array([[goal[0] + 0.09, goal[1] + 0.02, goal[2], 0.0, 0.0]])
    moving = np.array([[goal[0] + 0.09, goal[1] - 0.3, goal[2], 0.3, 0.0]])
    for refs in (a, b):
        refs.update(moving, 0.0)
    assert a.digest() == b.digest()
    times = [0.2 * k for k in range(1, 7)]
    a.update(beside, times[0])  # b misses this one
    for t in times[1:]:
        a.update(beside, t)
        b.update(beside, t)
    assert a.digest() != b.digest()
    c = FleetReferences(SCENARIO.paths(CFG), CFG.vehicle.max_speed_mps, replan=REST)
    c.update(moving, 0.0)
    for t in times:
        c.update(beside, t)
    assert c.digest() == a.digest()  # a third agent that saw every list agrees with a


# two vehicles that start 0.73 m apart, both facing away from their goals, whose shortest paths turn towards each other
# on nearly the same circle (the formation of 20, seed 6, vehicles 7 and 12, rounded)
UNTANGLE = build_config({}, ["scenario.start_head_on_m=1.0"])  # the rule is off by default (docs/results.md §27)
HEAD_ON = Scenario(area_m=(4.0, 4.0), starts=((1.795, 1.65, -1.136), (2.524, 1.662, -1.817)),
                   goals=((1.374, 3.6, np.pi / 2), (2.089, 3.6, np.pi / 2)), approach_m=0.4)


def _meets_head_on(a: ReferencePath, b: ReferencePath, cfg, slack: float = 0.0) -> bool:
    """Straight from the definition, on every point of both paths (the rule looks at every 4th, 4 cm apart): the first
    stretches of a and b come closer than the clearance, more than 120 degrees apart, at points whose arc lengths differ
    by less than the lag; ``slack`` > 0 widens every limit (by 4 cm, 4 cm and 0.05 in the cosine) and < 0 narrows it."""
    sc = cfg.scenario
    pa, pb = (p.points[p.points[:, 3] <= sc.start_head_on_m] for p in (a, b))
    d = np.hypot(*(pa[:, None, :2] - pb[None, :, :2]).transpose(2, 0, 1))
    against = np.cos(pa[:, None, 2] - pb[None, :, 2]) < -0.5 + 0.05 * slack
    together = np.abs(pa[:, None, 3] - pb[None, :, 3]) < sc.start_head_on_lag_m + 0.04 * slack
    return bool(((d < sc.start_head_on_clearance_m + 0.04 * slack) & against & together).any())


def test_of_two_vehicles_whose_paths_meet_head_on_at_the_start_the_larger_id_takes_another_path():
    paths = HEAD_ON.paths(UNTANGLE)
    assert _meets_head_on(paths[0], paths[1], UNTANGLE)
    refs = FleetReferences(paths, UNTANGLE.vehicle.max_speed_mps, replan=UNTANGLE)
    assert refs.paths[0] is paths[0] and refs.paths[1] is not paths[1]
    new = refs.paths[1]
    assert not _meets_head_on(paths[0], new, UNTANGLE, slack=-1)
    assert np.allclose(new.points[0, :3], HEAD_ON.starts[1]) and np.allclose(new.points[-1, :2], HEAD_ON.goals[1][:2])
    assert new.length_m > paths[1].length_m  # the shortest path is the one that met the other
    assert refs.trackers[1].path is new
    # the same paths in every agent; none changed without the rule, nor for the metrics (no replan)
    again = FleetReferences(HEAD_ON.paths(UNTANGLE), UNTANGLE.vehicle.max_speed_mps, replan=UNTANGLE)
    assert np.array_equal(again.paths[1].points, new.points) and again.digest() == refs.digest()
    assert all(p is q for p, q in zip(FleetReferences(paths, 0.8, replan=CFG).paths, paths))  # the default: off
    assert all(p is q for p, q in zip(FleetReferences(paths, 0.8).paths, paths))


@settings(max_examples=25, deadline=None)
@given(st.sampled_from([("formation", 8), ("formation", 16), ("random", 6), ("crossing", 6)]), st.integers(1, 40))
def test_a_changed_start_path_meets_fewer_paths_of_smaller_ids_head_on_and_still_joins_start_and_goal(family, seed):
    scenario = family_scenario(family[0], family[1], seed, UNTANGLE)
    paths = scenario.paths(UNTANGLE)
    refs = FleetReferences(paths, UNTANGLE.vehicle.max_speed_mps, replan=UNTANGLE)
    for j, (old, new) in enumerate(zip(paths, refs.paths)):
        if new is old:
            continue
        before = refs.paths[:j]  # the paths chosen for the smaller ids: the new one meets fewer of them
        assert sum(_meets_head_on(b, new, UNTANGLE, slack=-1) for b in before) < \
            sum(_meets_head_on(b, old, UNTANGLE, slack=1) for b in before)
        assert np.allclose(new.points[0, :3], old.points[0, :3]) and np.allclose(new.points[-1, :2], old.points[-1, :2])
        assert new.length_m <= old.length_m + UNTANGLE.scenario.start_head_on_detour_m + 1e-9
        margin = UNTANGLE.scenario.path_margin_m
        assert (new.points[:, :2] >= margin - 1e-9).all() and (new.points[:, :2] <= np.array(scenario.area_m) - margin + 1e-9).all()
