"""The committed-plan variant: its orderings (conflicts, clusters), its plans, and its invariant in closed loop."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from agent.committed import (
    AlikeGate,
    CommitInfo,
    CommittedAgent,
    ahead_of_each_other,
    cluster_schedule,
    clusters,
    conflict_graph,
    conflict_threshold_m,
    head_on,
    interaction_radii_m,
    shifted_committed,
)
from agent.factory import make_controller
from agent.protocol import ScdmpcAgent, braking_plan
from common.config import build_config
from common.families import family_scenario
from common.geometry import min_distance_between_samples
from common.model import SPEED, YAW, VehicleModel
from common.nodes import Node
from common.scenario import Scenario, formation
from deploy.inprocess import simulate
from lab_sim.core import LabCore

CFG = build_config({}, [])
IDEAL = build_config({}, ["lab.plant=ideal"])  # the controller's own model as the plant: predictions are exact


@st.composite
def graphs(draw):
    n = draw(st.integers(1, 12))
    edges = draw(st.sets(st.tuples(st.integers(0, n - 1), st.integers(0, n - 1)), max_size=30))
    adj: dict[int, set[int]] = {j: set() for j in range(n)}
    for a, b in edges:
        if a != b:
            adj[a].add(b)
            adj[b].add(a)
    return {j: tuple(sorted(v)) for j, v in adj.items()}


@settings(max_examples=200, deadline=None)
@given(graphs(), st.integers(1, 6), st.randoms())
def test_clusters_partition_the_planners_into_connected_groups_the_same_in_every_agent(adj, size, rnd):
    members = list(adj)
    groups = clusters(adj, members, size)
    flat = [v for g in groups for v in g]
    assert sorted(flat) == sorted(members)  # a partition
    assert all(1 <= len(g) <= size for g in groups)
    assert [g[0] for g in groups] == sorted(g[0] for g in groups)  # leaders in order
    for g in groups:  # connected through conflicts, so the leader's OCP couples them all
        seen, todo = {g[0]}, [g[0]]
        while todo:
            u = todo.pop()
            for q in adj[u]:
                if q in g and q not in seen:
                    seen.add(q)
                    todo.append(q)
        assert seen == set(g)
    shuffled = list(members)
    rnd.shuffle(shuffled)
    shuffled_adj = {j: tuple(rnd.sample(list(adj[j]), len(adj[j]))) for j in shuffled}
    assert clusters(shuffled_adj, shuffled, size) == groups  # order of the data does not matter


@settings(max_examples=200, deadline=None)
@given(graphs(), st.integers(1, 4), st.integers(1, 12))
def test_a_component_up_to_the_whole_size_is_one_cluster_and_a_larger_one_is_split(adj, size, whole):
    groups = clusters(adj, list(adj), size, whole)
    assert sorted(v for g in groups for v in g) == sorted(adj)
    for g in groups:
        component, todo = {g[0]}, [g[0]]
        while todo:  # the whole conflict component of the cluster's leader
            for q in adj[todo.pop()]:
                if q not in component:
                    component.add(q)
                    todo.append(q)
        if len(component) <= max(size, whole):
            assert set(g) == component
        else:
            assert len(g) <= size and set(g) <= component


def _waits(groups, adj, rank):
    """(waiting leader, leader waited for): the clusters conflict, both plan, and the second ranks before the first."""
    leader_of = {q: g[0] for g in groups for q in g}
    return {(g[0], leader_of[q]) for g in groups for j in g for q in adj[j]
            if leader_of[q] != g[0] and rank[g[0]] is not None and rank[leader_of[q]] is not None
            and rank[leader_of[q]] < rank[g[0]]}


def _longest_chain(leaders, waits) -> int:
    """Clusters on the longest chain of waits (1: nobody waits)."""
    length: dict[int, int] = {}

    def chain(c):
        if c not in length:
            length[c] = 1 + max((chain(h) for w, h in waits if w == c), default=0)
        return length[c]
    return max((chain(c) for c in leaders), default=0)


@settings(max_examples=200, deadline=None)
@given(graphs(), st.integers(1, 4), st.integers(1, 3), st.integers(0, 50))
def test_no_chain_of_waiting_clusters_is_longer_than_the_depth_and_every_cluster_gets_its_turns(adj, size, depth, step):
    groups = clusters(adj, list(adj), size)
    leaders = [g[0] for g in groups]
    for k in range(step, step + len(groups) + 1):
        rank = cluster_schedule(groups, adj, k, depth)
        assert set(rank) == set(leaders)
        assert _longest_chain(leaders, _waits(groups, adj, rank)) <= depth
    # a cluster that conflicts with no other plans every step; every cluster plans in `depth` of any C steps
    # (C <= the number of clusters), so in at least min(depth, ...) of any len(groups) consecutive ones
    plans = {c: 0 for c in leaders}
    for k in range(step, step + len(groups)):
        for c, r in cluster_schedule(groups, adj, k, depth).items():
            plans[c] += r is not None
    assert all(n >= min(depth, len(groups)) for n in plans.values())
    conflicting = {leader for w, h in _waits(groups, adj, cluster_schedule(groups, adj, 0, 0)) for leader in (w, h)}
    assert all(plans[c] == len(groups) for c in leaders if c not in conflicting)
    # clusters that conflict never share a rank (one of them waits for the other) and nothing waits in a cycle
    leader_of = {q: g[0] for g in groups for q in g}
    rank = cluster_schedule(groups, adj, step, depth)
    assert all(rank[leader_of[a]] != rank[leader_of[b]] or rank[leader_of[a]] is None
               for a in adj for b in adj[a] if leader_of[a] != leader_of[b])


@settings(max_examples=100, deadline=None)
@given(graphs(), st.integers(1, 4), st.integers(0, 50))
def test_without_a_depth_every_cluster_plans_and_waits_for_the_conflicting_ones_with_a_smaller_leader(adj, size, step):
    groups = clusters(adj, list(adj), size)
    rank = cluster_schedule(groups, adj, step, 0)
    assert all(r is not None for r in rank.values())
    leader_of = {q: g[0] for g in groups for q in g}
    conflicting = {(leader_of[a], leader_of[b]) for a in adj for b in adj[a] if leader_of[a] != leader_of[b]}
    assert _waits(groups, adj, rank) == {(w, h) for w, h in conflicting if h < w}


def test_a_chain_of_three_clusters_with_depth_two_holds_one_of_them_in_turn():
    # clusters {0, 1}, {2, 3}, {4, 5}: 1 conflicts with 2, 3 with 4 (cluster size 2)
    adj = {0: (1,), 1: (0, 2), 2: (1, 3), 3: (2, 4), 4: (3, 5), 5: (4,)}
    groups = clusters(adj, list(adj), 2)
    assert groups == [(0, 1), (2, 3), (4, 5)]
    assert cluster_schedule(groups, adj, 0, 0) == {0: 0, 2: 1, 4: 2}  # no limit: a chain of three
    assert cluster_schedule(groups, adj, 0, 2) == {0: 0, 2: 1, 4: 0}  # two colours: all plan, two rounds
    adj3 = {**adj, 0: (1, 4), 4: (3, 5, 0)}  # 0 conflicts with 4 too: three colours
    assert [cluster_schedule(groups, adj3, k, 2) for k in range(3)] == [
        {0: 0, 2: 1, 4: None}, {0: None, 2: 0, 4: 1}, {0: 1, 2: None, 4: 0}]


@pytest.mark.parametrize("depth, alike_max, rounds", [(0, 0, 4), (1, 0, 2), (0, 12, 2), (1, 12, 2)])
def test_the_wait_depth_bounds_the_rounds_of_a_dense_fleet_in_closed_loop(depth, alike_max, rounds):
    # the formation of 16 starts with chains of two clusters that wait for each other (led: 4 rounds: leader, member,
    # next leader, its member; solved alike: 2, the members' commits); one cluster per chain: 2 rounds, the others keep
    # their plans in turn (alike: some clusters' members do not all hear the same vehicles, and are led)
    cfg = build_config({}, ["sim.duration_s=2", f"controller.committed_wait_depth={depth}", "sim.timing=ideal",
                            f"controller.committed_alike_max={alike_max}"])
    out = simulate(formation(16, 1, cfg), cfg, "scdmpc")
    assert out.summary["sync_rounds_max"] == rounds
    assert out.summary["collisions"] == 0 and out.summary["min_distance_m"] >= cfg.controller.safety_distance_m - 0.01


def test_two_vehicles_that_start_turning_towards_each_other_pass_with_the_sideways_starts_and_stop_nose_to_nose_without():
    # vehicles 7 and 12 of the formation of 20, seed 6 (rounded): both face away from their goals, 0.73 m apart, and
    # their shortest paths turn on nearly the same circle in opposite directions; CMPC reaches both goals (8.4 s). From
    # their committed plans alone, the pair's OCP brakes both, step after step; from a start shifted sideways they pass
    # (controller.committed_side_starts_max); the start rule (scenario.start_head_on_m, off by default: docs/results.md
    # §27) gives the second vehicle another path instead
    scenario = Scenario(area_m=(4.0, 4.0), starts=((1.795, 1.65, -1.136), (2.524, 1.662, -1.817)),
                        goals=((1.374, 3.6, np.pi / 2), (2.089, 3.6, np.pi / 2)), approach_m=0.4)
    for sides, rule, reached in ((CFG.controller.committed_side_starts_max, 0.0, True), (0, 1.0, True), (0, 0.0, False)):
        cfg = build_config({}, ["sim.duration_s=12", "sim.timing=ideal", f"scenario.start_head_on_m={rule}",
                                f"controller.committed_side_starts_max={sides}"])
        s = simulate(scenario, cfg, "scdmpc").summary
        assert s["collisions"] == 0 and s["min_distance_m"] >= cfg.controller.safety_distance_m
        assert s["reached_formation"] is reached and s["deadlocks"] == (0 if reached else 2)
        if not reached:  # nose to nose, for good: forward driving cannot undo it
            assert s["min_distance_m"] < 0.27 and s["vehicles_at_goal"] == 0


def _line(x0: float, y0: float, yaw: float, speed: float, n: int = 15, dt: float = 0.2) -> np.ndarray:
    t = dt * np.arange(1, n + 1)
    return np.column_stack([x0 + speed * t * np.cos(yaw), y0 + speed * t * np.sin(yaw), np.full(n, yaw)])


def test_references_meet_head_on_where_they_come_close_facing_each_other_at_the_same_sample():
    within = 0.65
    towards = [_line(0.0, 0.0, 0.0, 0.5), _line(3.0, 0.1, np.pi, 0.5)]  # meet after 3 s, 0.1 m apart
    assert head_on(np.array(towards), within) == (0, 1)
    assert head_on(np.array([_line(0.0, 3.0, 0.0, 0.5), *towards]), within) == (1, 2)  # the third is far away
    assert head_on(np.array([_line(0.0, 0.0, 0.0, 0.5), _line(6.0, 0.1, np.pi, 0.5)]), within) == ()  # after the horizon
    assert head_on(np.array([_line(0.0, 0.0, 0.0, 0.5), _line(0.0, 0.4, 0.0, 0.5)]), within) == ()  # side by side
    assert head_on(np.array([_line(0.0, 0.0, 0.0, 0.5), _line(0.75, -0.75, np.pi / 2, 0.5)]), within) == ()  # crossing
    assert head_on(np.array([_line(0.0, 0.0, -3.1, 0.0), _line(0.3, 0.0, 3.1, 0.0)]), within) == ()  # one heading, ±pi
    assert head_on(np.array([_line(0.0, 0.0, -3.1, 0.0), _line(0.3, 0.0, 0.2, 0.0)]), within) == (0, 1)
    assert head_on(np.array(towards[:1]), within) == ()


def test_vehicles_are_in_each_others_way_where_each_lies_ahead_of_the_other_and_they_are_close():
    within = 0.65
    # vehicles 14 and 15 of the formation of 16, seed 4, where they stopped: 107 degrees apart, each ahead of the other
    knot = np.array([[1.27, 1.50, 1.83], [1.06, 1.64, -0.03]])
    assert ahead_of_each_other(knot, within) == (0, 1)
    assert ahead_of_each_other(np.array([[0.0, 0.0, 0.0], [0.5, 0.0, np.pi]]), within) == (0, 1)  # nose to nose
    assert ahead_of_each_other(np.array([[0.0, 0.0, 0.0], [0.5, 0.0, 0.0]]), within) == ()  # one behind the other
    assert ahead_of_each_other(np.array([[0.0, 0.0, np.pi], [0.5, 0.0, 0.0]]), within) == ()  # back to back
    assert ahead_of_each_other(np.array([[0.0, 0.0, 0.0], [0.7, 0.0, np.pi]]), within) == ()  # too far apart
    assert ahead_of_each_other(np.array([[5.0, 5.0, 0.0], *knot]), within) == (1, 2)
    assert ahead_of_each_other(knot[:1], within) == ()


def test_the_sideways_starts_shift_every_committed_plan_sideways_where_small_clusters_brake_head_on():
    cfg = build_config({}, ["controller.committed_side_starts_max=3"])
    sc = formation(4, 1, cfg)
    agent = CommittedAgent(0, sc.paths(cfg), cfg, None)
    rho = cfg.controller.committed_tube_m
    t = np.arange(16)
    for m in (1, 2, 3, 4):
        yaw = np.linspace(-3.0, 3.0, m)[:, None] + 0.1 * t[None]
        mine = np.zeros((m, 16, 5))
        mine[:, :, 0], mine[:, :, 1], mine[:, :, 2] = t * 0.05, -0.3 * t, yaw
        meeting = np.array([_line(0.0, 0.0, 0.0, 0.5), _line(3.0, 0.0, np.pi, 0.5), *(_line(0.0, 3.0 + j, 0.0, 0.5)
                                                                                    for j in range(m - 2))])[:m]
        start = np.zeros((m, 5))
        start[:, :3] = [(0.0, 0.0, 0.0), (3.0, 0.0, np.pi), *((0.0, 3.0 + j, 0.0) for j in range(m - 2))][:m]
        driving = np.concatenate([start[:, None, :3], meeting], axis=1)  # plans that follow the references
        braking = np.repeat(driving[:, 4:5], 16, axis=1)  # plans that stand after 0.4 m of the references' 1.5 m
        braking[:, :5] = driving[:, :5]
        parallel = np.array([_line(0.0, j, 0.0, 0.5) for j in range(m)])
        assert agent._side_starts(mine, parallel, start, braking) == []  # no one faces another
        assert agent._side_starts(mine, meeting, start, driving) == []  # they drive on: nothing to decide
        for plans in (braking, None):  # braked, or the plans from the committed start failed the check
            starts = agent._side_starts(mine, meeting, start, plans)
            assert len(starts) == (2 if 2 <= m <= 3 else 0)
            for side, warm in zip((1.0, -1.0), starts):  # left, then right of the heading
                d = warm[:, :, :2] - mine[:, :, :2]
                lateral = -np.sin(yaw) * d[..., 0] + np.cos(yaw) * d[..., 1]  # to the left of the heading
                along = np.cos(yaw) * d[..., 0] + np.sin(yaw) * d[..., 1]
                assert np.allclose(along, 0.0, atol=1e-12) and np.allclose(lateral[:, 0], 0.0)
                assert np.allclose(lateral[:, 5:], side * rho) and np.all(np.diff(side * lateral, axis=1) >= -1e-12)
                assert np.all(warm[:, 1:, SPEED] >= 0.3) and np.array_equal(warm[:, :, YAW], mine[:, :, YAW])


@pytest.mark.slow
def test_a_dense_swap_of_nine_is_planned_as_one_cluster_and_reaches_every_goal():
    # all nine paths cross in the middle: split into clusters of 6 and 3 (the former component limit of 8), the two
    # halves each planned against the other's committed plans and parked all nine there for the rest of the run
    # (seed 1: 0 of 9 at their goals); as one cluster, all reach
    cfg = build_config({}, ["sim.duration_s=25", "sim.timing=ideal"])
    s = simulate(family_scenario("swap", 9, 1, cfg), cfg, "scdmpc").summary
    assert s["reached_formation"] and s["deadlocks"] == 0
    assert s["collisions"] == 0 and s["min_distance_m"] >= cfg.controller.safety_distance_m - 0.01


@settings(max_examples=100, deadline=None)
@given(st.floats(0.0, 2.0), st.floats(-np.pi, np.pi))
def test_two_standing_vehicles_conflict_exactly_when_closer_than_the_threshold(d, angle):
    a = np.zeros((16, 5))
    b = np.zeros((16, 5))
    b[:, 0], b[:, 1] = d * np.cos(angle), d * np.sin(angle)
    limit = conflict_threshold_m(CFG)
    adj = conflict_graph({0: a, 1: b}, limit)
    assert (1 in adj[0]) == (d < limit) and (0 in adj[1]) == (1 in adj[0])


@settings(max_examples=150, deadline=None)
@given(st.integers(2, 10), st.integers(2, 16), st.floats(0.05, 1.5), st.integers(0, 2**32 - 1))
def test_the_conflict_graph_is_every_pair_of_plans_closer_than_the_threshold_between_their_samples(n, t, spread, seed):
    # the definition, pair by pair: the graph of few plans is computed without a pre-filter, of many with one
    rng = np.random.default_rng(seed)
    start = rng.uniform(0.0, 4 * spread, (n, 1, 2))
    plans = {j: np.concatenate([start[j] + np.cumsum(rng.normal(0.0, spread / 4, (t, 2)), axis=0),
                                np.zeros((t, 3))], axis=1) for j in range(n)}
    limit = conflict_threshold_m(CFG)
    adj = conflict_graph(plans, limit)
    for a in range(n):
        want = tuple(b for b in range(n) if b != a and min_distance_between_samples(plans[a][:, :2], plans[b][:, :2]) < limit)
        assert sorted(adj[a]) == list(want)


def test_the_shifted_committed_plan_stands_at_its_end():
    model = VehicleModel(CFG.vehicle)
    plan = braking_plan(np.array([0.0, 0.0, 0.0, 0.8, 0.1]), model, 15, 0.2)
    shifted = shifted_committed(plan)
    assert shifted.shape == plan.shape and np.array_equal(shifted[:-1], plan[1:])
    assert shifted[-1, SPEED] == 0.0 and np.array_equal(shifted[-1, :3], plan[-1, :3])


def test_the_hearing_radius_covers_every_pair_that_can_conflict():
    hearing, sending = interaction_radii_m(CFG)
    reach = CFG.vehicle.max_speed_mps * CFG.controller.horizon_steps * CFG.controller.dt_s
    assert hearing > 2 * reach + conflict_threshold_m(CFG) - 2 * 1e-3 and sending > hearing


def test_the_variant_selects_the_controller():
    paths = family_scenario("crossing", 2, 1, CFG).paths(CFG)
    assert isinstance(make_controller("scdmpc", Node.agent(0), paths, CFG), CommittedAgent)
    paper = build_config({}, ["controller.variant=paper"])
    assert isinstance(make_controller("scdmpc", Node.agent(0), paths, paper), ScdmpcAgent)


def _closed_loop(scenario: Scenario, steps: int, check) -> dict:
    """Run the committed variant for ``steps`` steps; ``check(step, controllers)`` after every step."""
    cfg = build_config({}, [f"sim.duration_s={steps * CFG.controller.dt_s}"])
    return simulate(scenario, cfg, "scdmpc", inspect=check).summary


@pytest.mark.parametrize("family, n", [("swap", 4), ("crossing", 4)])
def test_the_applied_plans_keep_the_safety_distance_pairwise_at_every_step(family, n):
    """The invariant, checked independently of the controller's own check: every two applied plans."""
    d_safe = CFG.controller.safety_distance_m
    worst = []

    def check(step, controllers):
        plans = [c.result.plans[c.id] for c in controllers]
        assert all(abs(p[-1, SPEED]) < 1e-9 for p in plans), step  # every plan ends at rest
        for a in range(n):
            for b in range(a + 1, n):
                worst.append(min_distance_between_samples(plans[a][:, :2], plans[b][:, :2]))
                assert worst[-1] >= d_safe - 5e-3 - 1e-9, (step, a, b, worst[-1])

    summary = _closed_loop(family_scenario(family, n, 1, CFG), 150, check)
    assert summary["reached_formation"] and summary["deadlocks"] == 0 and summary["collisions"] == 0
    assert min(worst) < d_safe + 0.05  # the check was not vacuous: the plans came close


def test_the_symmetric_head_on_pair_is_resolved_every_step():
    """Two vehicles on one line towards each other (corridor, 2): each step decided by one cluster solve (the plans
    from the committed ones never brake, so no sideways start is needed), no hold, and both reach their goals."""
    statuses = set()

    def check(step, controllers):
        statuses.update(c.result.metrics.status for c in controllers)
        assert all(c.result.metrics.outer_iterations <= 1 for c in controllers)

    summary = _closed_loop(family_scenario("corridor", 2, 1, CFG), 150, check)
    assert summary["reached_formation"] and summary["deadlocks"] == 0
    assert summary["min_distance_m"] >= CFG.controller.safety_distance_m - 0.01
    assert statuses == {"ok"}


def test_a_cluster_whose_plan_fails_the_check_holds_its_committed_plans(monkeypatch):
    """A solver that returns nonsense: every cluster holds, and the vehicles still keep their distance."""
    import agent.ocp as ocp_module

    real = ocp_module.MultiVehicleOcp.solve
    calls = {"n": 0}

    def sometimes_broken(self, *args, **kwargs):
        res = real(self, *args, **kwargs)
        calls["n"] += 1
        if calls["n"] % 3 == 0:  # every third solve: drive straight ahead at full speed
            states = res.states.copy()
            states[:, 1:, SPEED] = CFG.vehicle.max_speed_mps
            return ocp_module.OcpResult(states, True, "broken", 1, res.solve_time_s, res.cost)
        return res

    monkeypatch.setattr(ocp_module.MultiVehicleOcp, "solve", sometimes_broken)
    held = []

    def check(step, controllers):
        held.extend(c.result.metrics.status for c in controllers if c.result.metrics.fallback)

    summary = _closed_loop(family_scenario("crossing", 4, 2, CFG), 60, check)
    # (on the µCar a vehicle turning at full lock right cannot turn as tight as its plan: 5 cm off it, its plan is
    # void and everyone near holds too, docs/plant.md)
    assert "hold" in held and set(held) <= {"hold", "hold void"}
    assert summary["collisions"] == 0 and summary["min_distance_m"] >= CFG.controller.safety_distance_m - 0.01


def _two_agents(cfg):
    from agent.protocol import SolverBank

    sc = family_scenario("corridor", 2, 1, cfg)
    bank = SolverBank.for_fleet(cfg, 2)
    return sc, [CommittedAgent(i, sc.paths(cfg), cfg, bank) for i in range(2)]


def _after_step_zero(deliver_commit: bool):
    """Two agents of the corridor through step 0 (agent 0 gets agent 1's messages; agent 1 gets agent 0's only if
    ``deliver_commit``); returns the agents, agent 0's step-0 messages and the state list of step 1."""
    sc, (a0, a1) = _two_agents(CFG)
    core = LabCore(CFG, sc, "scdmpc")
    for a in (a0, a1):
        core.agent_up(a.node)
    s0 = core.begin_step(0)
    m0, m1 = _relay(a0.begin_step(s0)), _relay(a1.begin_step(s0))
    for m in m1:
        a0.receive(m)
    for m in m0 if deliver_commit else []:
        a1.receive(m)
    for a in (a0, a1):
        core.apply_command(a.result.command, s0.sim_time_ns)
        core.add_metrics(a.node, a.result.metrics)
    core.finish_step(core.advance_plant(), step_compute_ms=0.0)
    return a0, a1, m0, core.begin_step(1)


def _relay(msgs):
    """Messages as they arrive: encoded and decoded."""
    from common.codec import decode, encode
    from common.messages import PlanMessage

    return [decode(encode(m), PlanMessage) for m in msgs]


def _decided(a0, a1, out1) -> tuple:
    """Agent 0 gets agent 1's step-1 messages and decides; both decided: their plans and agent 1's status."""
    for m in out1:
        a0.receive(m)
    a0.advance()
    assert a0.result is not None and a1.result is not None
    return a0.result.plans[0], a1.result.plans[1], a1.result.metrics.status


def _assert_same(got: tuple, in_order: tuple) -> None:
    assert got[2] == in_order[2] == "ok"
    for k in (0, 1):
        assert np.array_equal(got[k], in_order[k])


def test_a_late_commit_of_the_previous_step_is_waited_for_and_used_and_an_early_one_kept_apart():
    """Out of order, as on a delayed network: agent 1 gets state list 1 before agent 0's commit of step 0,
    and agent 0's step-1 messages before that commit too. It must wait, then decide as in order."""
    decided = {}
    for order in ("in order", "late"):
        a0, a1, m0, s1 = _after_step_zero(order == "in order")
        out0 = _relay(a0.begin_step(s1))
        if order == "late":
            for m in out0:  # the next step's messages first ...
                a1.receive(m)
            out1 = _relay(a1.begin_step(s1))
            assert a1.result is None and 0 in a1.status().waiting_for  # ... it waits for the commit of step 0
            for m in m0:
                a1.receive(m)
            out1 += _relay(a1.advance())
        else:
            out1 = _relay(a1.begin_step(s1))
            for m in out0:
                a1.receive(m)
            out1 += _relay(a1.advance())
        decided[order] = _decided(a0, a1, out1)
    _assert_same(decided["late"], decided["in order"])


@pytest.mark.parametrize("break_sample, urgent", [(4, True), (6, True), (7, False), (14, False)])
def test_a_broken_pair_is_urgent_once_its_break_would_enter_the_window_in_the_next_step(break_sample, urgent):
    """Two committed plans, one standing, the other driving straight at it at 0.2 m per sample: they come closer than
    d_safe first at ``break_sample``. Urgent (re-planned in this step, not only in the broken pairs' turn) where that is
    within committed_robust_steps + 2 samples (4 + 2 = 6; in the next step it would be at sample 5, one past the window
    of samples 0..4 that every new plan of the pair keeps d_safe over against the other's committed plan)."""
    assert CFG.controller.committed_robust_steps == 4  # the docstring's numbers
    a0, _, _, _ = _after_step_zero(True)
    t = CFG.controller.horizon_steps + 1
    d_safe = CFG.controller.safety_distance_m
    standing = np.zeros((t, 5))
    driving = np.zeros((t, 5))
    # at sample k it is d_safe - 0.01 + 0.2 (break_sample - k) away, and stops there (it would pass through otherwise)
    driving[:, 0] = d_safe - 0.01 + 0.2 * np.maximum(break_sample - np.arange(t), 0)
    a0.s.committed = {0: standing, 1: driving}
    assert a0._urgent([(0, 1)]) == urgent


def test_a_lost_commit_of_the_previous_step_is_asked_for_again_and_its_answer_used_as_the_commit():
    """Agent 1 lost agent 0's commit of step 0: at step 1 it asks agent 0 for it (PHASE_RESEND), agent 0 answers
    once per request with the commit it made (PHASE_RESENT, in copies, to agent 1 only), and agent 1 decides as
    if the commit had come. A request for a commit never made, or from someone else's step, is not answered."""
    from dataclasses import replace

    from common.messages import PHASE_RESEND, PHASE_RESENT

    decided = {}
    for order in ("in order", "resent"):
        a0, a1, m0, s1 = _after_step_zero(order == "in order")
        out0 = _relay(a0.begin_step(s1))
        out1 = _relay(a1.begin_step(s1))
        asks = [m for m in out1 if m.phase == PHASE_RESEND]
        if order == "resent":
            assert a1.result is None and a1.status().waiting_for == (0,)
            assert len(asks) == CFG.controller.committed_resend_copies
            assert all(m.step == 0 and m.vehicle_ids.tolist() == [0, 1] and len(m.plans) == 0 for m in asks)
            answers = _relay(a0.receive(asks[0]))
            assert _relay(a0.receive(asks[1])) == [] and a0.receive(replace(asks[0], step=5)) == []
            # the asker may not hear agent 0 (its plans must keep clear of the asker's committed plan) for two steps
            assert a0._unheard_by() == {1} and a0.receive(replace(asks[0], vehicle_ids=np.array([1, 2]))) == []
            assert a0._asked == {1: 0}  # not the request for a commit of a step to come
            s0 = a0.s
            a0.s = replace(s0, step=3)
            assert a0._unheard_by() == set()
            a0.s = s0
            assert len(answers) == CFG.controller.committed_resend_copies
            assert all(m.phase == PHASE_RESENT and m.vehicle_ids.tolist() == [0, 1] for m in answers)
            assert np.array_equal(answers[0].plans[0], m0[0].plans[0])
            for m in answers:
                assert a1.receive(m) == []
            out1 += _relay(a1.advance())
        else:
            assert asks == []
        for m in out0:
            a1.receive(m)
        out1 += _relay(a1.advance())
        decided[order] = _decided(a0, a1, out1)
    _assert_same(decided["resent"], decided["in order"])


@pytest.mark.parametrize("family, n", [("swap", 4), ("crossing", 4)])
def test_any_member_may_stay_on_its_committed_plan_over_the_window(family, n):
    """The fallback's safety argument, checked on the plans: a member whose leader's message or whose own
    command comes late stays on its committed plan; every new plan keeps d_safe to it over the first
    ``committed_robust_steps`` periods (after them everyone knows and re-plans)."""
    d_safe, w = CFG.controller.safety_distance_m, CFG.controller.committed_robust_steps
    checked = []

    def check(step, controllers):
        for c in controllers:
            if c.result.metrics.status != "ok":
                continue
            plan = c.result.plans[c.id]
            for q in c.s.cluster:
                if q != c.id:
                    checked.append(min_distance_between_samples(plan[1:w + 1, :2], c.s.committed[q][1:w + 1, :2]))
                    assert checked[-1] >= d_safe - 5e-3 - 1e-9, (step, c.id, q, checked[-1])

    summary = _closed_loop(family_scenario(family, n, 1, CFG), 150, check)
    assert summary["reached_formation"] and summary["collisions"] == 0
    assert checked and min(checked) < d_safe + 0.1  # not vacuous: members came close


def _timed(family: str, n: int, seconds: float, *overrides: str, seed: int = 1) -> dict:
    cfg = build_config({}, [f"sim.duration_s={seconds}", *overrides])
    return simulate(family_scenario(family, n, seed, cfg), cfg, "scdmpc").summary


def _cut(monkeypatch, cut_ms: int, seed: int = 1, family: str = "swap", n: int = 4, agent: int = 0) -> dict:
    """``family`` of ``n`` (12 s, 15 s for more than 4): from step 5, ``cut_ms`` into the step, nothing ``agent`` sends
    over Ethernet arrives (its commands still do); the run's summary."""
    from lab_sim.core import Delivery, Dropped, Relay

    real = Relay.fabric
    cut_ns = 5 * 200_000_000 + cut_ms * 1_000_000

    def fabric(self, src, vehicle_ids, n, payload, sent_ns, now_ns):
        out = real(self, src, vehicle_ids, n, payload, sent_ns, now_ns)
        if src != agent or sent_ns < cut_ns:
            return out
        return [Dropped(d.link, d.src, d.dst, d.payload, d.sent_ns, "eth") if isinstance(d, Delivery) else d for d in out]

    monkeypatch.setattr(Relay, "fabric", fabric)
    return _timed(family, n, 12 if n <= 4 else 15, "network.eth.delay_ms=20", "network.eth.jitter_ms=4",
                  "network.wifi.delay_ms=10", seed=seed)


@pytest.mark.parametrize("cut_ms", [15, 60, 120])
def test_a_neighbours_messages_stopping_mid_step_costs_no_safety(monkeypatch, cut_ms):
    """From step 5, ``cut_ms`` into the step, nothing agent 0 sends over Ethernet arrives (its commands
    still do): members wait for its plans in vain, the others miss its commits. They keep their committed
    plans; nobody comes closer than the safety distance."""
    s = _cut(monkeypatch, cut_ms)
    assert s["collisions"] == 0 and s["min_distance_m"] >= CFG.controller.safety_distance_m - 0.01
    assert s["deadline_misses"] > 0  # not vacuous: the others did wait for agent 0


@pytest.mark.parametrize("family, n, seed", [("swap", 4, 3), ("swap", 4, 7), ("swap", 8, 1)])
def test_an_agent_whose_messages_stop_for_good_plans_clear_of_the_plans_the_others_keep(monkeypatch, family, n, seed):
    """The cut of the test above (60 ms into step 5) in other swaps: the others keep their committed plans for good
    (they wait for agent 0's commits in vain), and agent 0, asked again and again for its commits, plans clear of
    those plans over the whole horizon. Before that rule (efc5450) its plans relied on the others' parts of plans it
    solved with them, which they never received: 0.053 m (swap of 4, seed 3), 0.154 m (seed 7), 0.169 m (swap of 8,
    seed 1); in 8 of 10 swaps of 4 (docs/results.md §30-31)."""
    s = _cut(monkeypatch, 60, seed, family, n)
    assert s["collisions"] == 0 and s["min_distance_m"] >= CFG.controller.safety_distance_m - 0.01
    assert s["deadline_misses"] > 0


def test_a_late_commit_of_a_vehicle_whose_command_came_too_late_is_waited_for():
    """Crossing of 8, Ethernet 20 ms with 10 % loss, seed 2: in step 16 vehicles 3 and 6 decide late (a lost commit asked
    for again), their commands miss the step, and their commits come after the state list of step 17. The agents
    without those commits used to plan a cluster of all eight while 3 and 6 took turns (their commits say that their
    cluster did not agree): 0.074 m (efc5450). Now every agent of their conflict component waits for them
    (``CommittedAgent._unsettled``)."""
    s = _timed("crossing", 8, 30, "network.eth.loss=0.1", "network.eth.delay_ms=20", "network.eth.jitter_ms=4",
               "network.wifi.delay_ms=10", seed=2)
    assert s["collisions"] == 0 and s["min_distance_m"] >= CFG.controller.safety_distance_m - 0.01
    assert s["reached_formation"] and s["network"]["messages_dropped"]["eth"] > 0


def test_delays_longer_than_the_period_cost_no_safety():
    """Ethernet 300 ms (jitter 60): no message of a step arrives within it; commits arrive a step late."""
    s = _timed("swap", 4, 15, "network.eth.delay_ms=300", "network.eth.jitter_ms=60", "network.wifi.delay_ms=30",
               "network.wifi.jitter_ms=6")
    assert s["collisions"] == 0 and s["min_distance_m"] >= CFG.controller.safety_distance_m - 0.01


@settings(max_examples=200, deadline=None)
@given(graphs())
def test_a_colour_class_never_holds_two_conflicting_vehicles(adj):
    from agent.committed import greedy_colouring

    colour = greedy_colouring(adj, list(adj))
    assert set(colour) == set(adj)
    assert all(colour[a] != colour[b] for a in adj for b in adj[a])
    assert max(colour.values(), default=0) <= max((len(v) for v in adj.values()), default=0)  # at most degree + 1


def _statuses(monkeypatch, drop: tuple | None, alike_max: int, *overrides: str) -> tuple[dict, dict[int, set[str]], object, list]:
    """Crossing 4 on the simulated time line (5 ms links, a compute node 5 times as fast as this machine, so
    that no solve misses a deadline by itself); ``drop`` = (kind, step, phase, receiver): that one message
    is lost (every copy of it); ``alike_max``: ``controller.committed_alike_max``. Returns the summary, the statuses
    of every step, the dropped message and the commits and plans sent again to the receiver (answers to its requests)."""
    from common import codec
    from common.messages import PHASE_PLANS_RESENT, PHASE_RESENT, PlanMessage
    from lab_sim.core import CommandDelivery, Dropped, PlanDelivery, Relay, StateDelivery

    dropped = {}
    if drop is not None:
        kind, step, phase, receiver = drop
        cls = {"state": StateDelivery, "plan": PlanDelivery, "command": CommandDelivery}[kind]
        real = Relay._send

        def send(self, c, link, src, dst, payload, sent_ns, now_ns, cause, **extra):
            if c is PlanDelivery and dst == Node.agent(receiver) and codec.decode(payload).phase in (PHASE_RESENT,
                                                                                                   PHASE_PLANS_RESENT):
                dropped.setdefault("resent", []).append(codec.decode(payload))
            if c is cls and dst == Node.agent(receiver) and dropped.get("payload", payload) == payload:
                msg = codec.decode(payload)
                if msg.step == step and (phase is None or (isinstance(msg, PlanMessage) and msg.phase == phase)):
                    dropped["msg"], dropped["payload"] = msg, payload  # every copy of it
                    return Dropped(link, src, dst, payload, sent_ns, cause)
            return real(self, c, link, src, dst, payload, sent_ns, now_ns, cause, **extra)

        monkeypatch.setattr(Relay, "_send", send)
    seen: dict[int, set[str]] = {}
    cfg = build_config({}, ["sim.duration_s=12", "network.eth.delay_ms=5", "network.wifi.delay_ms=5",
                            "sim.compute_per_work_us=1", f"controller.committed_alike_max={alike_max}", *overrides])
    summary = simulate(family_scenario("crossing", 4, 1, cfg), cfg, "scdmpc",
                       inspect=lambda k, cs: seen.__setitem__(k, {c.result.metrics.status for c in cs if c.result})).summary
    return summary, seen, dropped.get("msg"), dropped.get("resent", [])


# clusters solved alike (the default) and led (their leader sends the plans, which can be lost)
@pytest.mark.parametrize("drop, alike_max, ask", [(("state", 0, None, 1), 12, True), (("state", 8, None, 0), 12, True),
                                                  (("command", 8, None, 2), 12, True), (("plan", 8, 3, 2), 12, True),
                                                  (("state", 8, None, 0), 0, True), (("plan", 8, 4, 1), 0, True),
                                                  (("plan", 8, 4, 1), 0, False), (("plan", 8, 3, 2), 0, True)],
                         ids=["state list of step 0", "state list", "command", "commit", "state list, led",
                              "leader's plans, led", "leader's plans, led, not asked for", "commit, led"])
def test_losing_any_single_message_costs_at_most_the_step_it_belongs_to(monkeypatch, drop, alike_max, ask):
    from common.messages import PHASE_CLUSTER, PHASE_COMMIT

    extra = f"controller.committed_ask_plans={str(ask).lower()}"
    _, base, _, _ = _statuses(monkeypatch, None, alike_max, extra)
    summary, seen, msg, resent = _statuses(monkeypatch, drop, alike_max, extra)
    assert msg is not None  # the message existed and was dropped
    phase = getattr(msg, "phase", None)
    k = msg.step + (1 if phase == PHASE_COMMIT else 0)  # a commit is used in the next step
    # a message waited for in vain ends in "deadline" in its step (and lets the component take turns for a
    # while); later steps differ from the run without the loss (the trajectories part), but nobody waits in
    # vain again. A lost commit, and a lost cluster message, is asked for again and costs nothing
    bad = {"deadline", "hold void"}
    hit = {step for step, st in seen.items() if st & bad} - {step for step, st in base.items() if st & bad}
    assert hit <= {k}, (hit, k)
    if phase == PHASE_COMMIT:  # not vacuous: the receiver asked for the commit, got it again and did not wait in vain
        assert [m.step for m in resent] == [msg.step] * CFG.controller.committed_resend_copies and hit == set()
        assert np.array_equal(resent[0].plans, msg.plans)
    elif phase == PHASE_CLUSTER and ask:  # the receiver asked for its plans once its leader's commit came, got its own
        # and its leader's (as sent) and did not wait in vain
        receiver, ids = drop[3], msg.vehicle_ids.tolist()
        assert [m.step for m in resent] == [msg.step] * CFG.controller.committed_resend_copies and hit == set()
        pick = sorted((msg.sender, receiver))
        assert resent[0].vehicle_ids.tolist() == pick
        assert np.array_equal(resent[0].plans, msg.plans[[ids.index(q) for q in pick]])
    elif drop[0] == "plan":  # not vacuous: the receiver did wait for it in vain
        assert hit == {k} and resent == []
    assert summary["reached_formation"] and summary["collisions"] == 0


class _Harness:
    """A lab core and committed agents, stepped in-process; an agent can die between two steps."""

    def __init__(self, cfg, sc):
        from agent.protocol import SolverBank

        bank = SolverBank.for_fleet(cfg, sc.n)
        self.agents = [CommittedAgent(i, sc.paths(cfg), cfg, bank) for i in range(sc.n)]
        self.core = LabCore(cfg, sc, "scdmpc")
        for a in self.agents:
            self.core.agent_up(a.node)
        self.min_distance = np.inf
        self.drop_commands_of: tuple[int, int] | None = None  # (vehicle, from step): its commands never arrive

    def step(self, k):
        from deploy.inprocess import InProcessBus

        msg = self.core.begin_step(k)
        alive = [a for a in self.agents if a.node in self.core.alive]
        results, _ = InProcessBus(alive).run_step(msg)
        for r in results:
            for cmd in r.commands:
                if self.drop_commands_of is None or (cmd.vehicle_id, k >= self.drop_commands_of[1]) != \
                        (self.drop_commands_of[0], True):
                    self.core.apply_command(cmd, msg.sim_time_ns)
        for x in self.core.advance_plant():
            self.min_distance = min(self.min_distance, float(np.hypot(*(x[0, :2] - x[1, :2]))))
        self.core.finish_step([], step_compute_ms=0.0)


def test_a_lost_vehicle_is_predicted_exactly_as_the_lab_moves_it():
    """Agent 1 dies after step K-1: state list K shows its vehicle uncontrolled, still on its command. Agent 0's
    prediction of it (its committed plan: the plan of step K-1, to its end at rest) is the trajectory the plant then
    drives, over the whole horizon; and it is a plan agent 0's new plans keep the safety distance to."""
    h = _Harness(IDEAL, family_scenario("corridor", 2, 1, IDEAL))
    a0, a1 = h.agents
    kill = 6
    for k in range(kill):
        h.step(k)
    assert h.core.plant.states[1, SPEED] > 0.3  # it is moving when it dies
    h.core.agent_lost(a1.node)
    actual = []
    for k in range(kill, kill + IDEAL.controller.horizon_steps + 1):
        actual.append(h.core.plant.states[1].copy())
        h.step(k)
        if k == kill:
            predicted = a0.s.committed[1]
            assert not a0.s.controlled[1] and a0.s.command_steps[1] == kill - 1
            assert any(q == 1 for q, _ in a0._constraints())
    actual = np.array(actual)
    assert np.abs(predicted[:, :2] - actual[:, :2]).max() < 1e-3
    assert actual[-1, SPEED] == 0.0  # at rest at the end of its plan


@pytest.mark.parametrize("brake_at_once", [False, True])
def test_a_follower_close_behind_a_dying_vehicle_keeps_its_distance_unless_the_dead_one_leaves_its_plan(
        brake_at_once, monkeypatch):
    """Vehicle 0 follows vehicle 1 on one line (d_safe and one period of travel apart); agent 1 dies at speed. On
    its plan to the end (the lab's rule) the follower keeps d_safe (less 1 cm); braking at once at the vehicles' own
    limit (the rule before) the follower, kept near its own plan by its tube, holds that plan and runs into it: the
    test checks the argument both ways."""
    from lab_sim.plant import Plant

    if brake_at_once:
        lose = Plant.lose

        def lose_and_brake(self, j):
            lose(self, j)
            self.commands[j] = None

        monkeypatch.setattr(Plant, "lose", lose_and_brake)
    cfg = IDEAL
    d_safe = cfg.controller.safety_distance_m
    sc = Scenario((4.0, 2.0), ((0.4, 1.0, 0.0), (0.4 + d_safe + 0.03, 1.0, 0.0)),
                  ((3.3, 1.0, 0.0), (3.3 + d_safe + 0.1, 1.0, 0.0)), 0.0, 1, "test")
    h = _Harness(cfg, sc)
    k = 0
    while h.core.plant.states[0, SPEED] < 0.45:  # both up to speed, one behind the other
        h.step(k)
        k += 1
    gap = float(np.hypot(*(h.core.plant.states[0, :2] - h.core.plant.states[1, :2])))
    assert gap < d_safe + 0.15, "the follower is close behind (d_safe and one period of travel)"
    h.core.agent_lost(h.agents[1].node)
    for j in range(k, k + 2 * cfg.controller.horizon_steps):
        h.step(j)
    assert h.core.plant.states[1, SPEED] == 0.0
    assert (h.min_distance >= d_safe - 0.01) == (not brake_at_once), h.min_distance


@pytest.mark.parametrize("timeout_s, min_m", [(None, 0.265), (1.0, 0.255)])
def test_a_vehicle_whose_commands_stop_keeps_to_its_plan_and_a_follower_keeps_its_distance(timeout_s, min_m):
    """Vehicle 1's commands stop arriving (its WiFi) while a follower is close behind. With the default timeout (the
    plans' length) it drives its last plan to its end, at rest, and the follower keeps d_safe with room to spare (0.271 m).
    Braking after 1 s (the old default, now refused by the config loader for this variant) leaves that plan: the
    follower came within the footprint (efc5450); since a broken pair re-plans as soon as its break is near
    (``CommittedAgent._urgent``) the follower keeps d_safe here too, with less to spare (0.262 m)."""
    cfg = IDEAL
    if timeout_s is not None:
        from dataclasses import replace

        cfg = replace(cfg, sim=replace(cfg.sim, command_timeout_s=timeout_s))  # past the loader's check
    d_safe = cfg.controller.safety_distance_m
    sc = Scenario((4.0, 2.0), ((0.4, 1.0, 0.0), (0.4 + d_safe + 0.03, 1.0, 0.0)),
                  ((3.3, 1.0, 0.0), (3.3 + d_safe + 0.1, 1.0, 0.0)), 0.0, 1, "test")
    h = _Harness(cfg, sc)
    h.drop_commands_of = (1, 6)  # from step 6 on
    for k in range(25):
        h.step(k)
    assert h.core.plant.states[1, SPEED] == 0.0
    assert h.min_distance >= min_m, h.min_distance


@pytest.mark.parametrize("anchor_m", [0.02, 0.0])
def test_a_vehicle_that_plans_to_stand_stays_where_its_plan_is_despite_the_positioning_noise(monkeypatch, anchor_m):
    """On the µCar (positioning noise +-2 mm), vehicles whose every new plan is to stand still. Planned from where
    their committed plans say they are, they stand within a few millimetres for 20 s. Planned from the measured pose
    (``controller.plan_anchor_m = 0``), every plan starts from a noisy pose, and the vehicle's forward-only tracking
    takes every pose behind it as a reason to move: it creeps forward by centimetres (a ratchet)."""
    import agent.ocp as ocp_module

    def stand(self, z0, *args, **kwargs):  # every vehicle stays where the plan starts
        states = np.repeat(np.asarray(z0, dtype=float).reshape(self.m, 1, 5), self.np_ + 1, axis=1)
        states[:, :, SPEED:] = 0.0
        return ocp_module.OcpResult(states, True, "stand", 1, 0.0, 0.0)

    monkeypatch.setattr(ocp_module.MultiVehicleOcp, "solve", stand)
    cfg = build_config({}, ["sim.duration_s=20", f"controller.plan_anchor_m={anchor_m}"])
    assert cfg.lab.plant == "cpm" and cfg.lab.localization_noise_m > 0
    out = simulate(family_scenario("formation", 3, 1, cfg), cfg, "scdmpc")
    assert out.summary["fallbacks"] == 0  # every step committed a new (standing) plan
    drift = np.hypot(*(out.trajectory[-1, :, :2] - out.trajectory[0, :, :2]).T)
    if anchor_m > 0:
        assert drift.max() < 0.006, drift
    else:
        assert drift.min() > 0.02, drift


@pytest.mark.parametrize("plant", ["ideal", "cpm"])
def test_two_vehicles_stuck_facing_each_other_do_not_inch_closer(plant):
    """Two vehicles at rest nose to nose, 6 mm beyond the safety distance, each with its goal behind the other:
    driving forward, neither can get out of the other's way, and their references pull them on. A pair's margin is
    what the committed plans leave of it, less the check's tolerance (0.1 mm) only while one of them moves: with the
    tolerance, each new plan of the standing pair came that much closer, step after step, down to the safety
    distance, and µCars standing a few millimetres off their plans then overlapped."""
    d_safe = CFG.controller.safety_distance_m
    start = d_safe + 0.006
    sc = Scenario((4.0, 2.0), ((1.8, 1.0, 0.0), (1.8 + start, 1.0, np.pi)), ((3.6, 1.0, 0.0), (0.4, 1.0, np.pi)))
    closest = []

    def check(step, controllers):
        plans = [c.result.plans[c.id] for c in controllers]
        closest.append(min_distance_between_samples(plans[0][:, :2], plans[1][:, :2]))

    cfg = build_config({}, ["sim.duration_s=20", f"lab.plant={plant}"])
    out = simulate(sc, cfg, "scdmpc", inspect=check)
    assert len(closest) == 100 and out.summary["collisions"] == 0
    assert min(closest) >= start - 1e-3, min(closest)


def test_vehicles_whose_committed_plans_meet_after_the_window_are_found_and_re_plan_first():
    """Vehicle 0 drives east at 0.5 m/s; vehicle 1's (old) plan crosses its path and is 0.1 m from it at sample 8,
    after the robust window (one was on its new plan, the other's command was lost); vehicle 2 is far away."""
    from agent.committed import CommitStep, conflict_graph, conflict_threshold_m, greedy_colouring

    sc = family_scenario("crossing", 3, 1, CFG)
    agent = CommittedAgent(0, sc.paths(CFG), CFG, None)
    t = np.arange(16) * CFG.controller.dt_s

    def plan(x0, y0, vx, vy):
        return np.column_stack([x0 + vx * t, y0 + vy * t, np.zeros(16), np.full(16, np.hypot(vx, vy)), np.zeros(16)])

    p0 = plan(1.0, 2.0, 0.5, 0.0)
    p1 = plan(p0[8, 0], p0[8, 1] - 0.1 - 0.5 * t[8], 0.0, 0.5)  # 0.1 m below vehicle 0 at sample 8
    committed = {0: p0, 1: p1, 2: plan(4.0, 0.5, 0.0, 0.0)}
    states = np.array([c[0] for c in committed.values()])
    agent.s = CommitStep(step=11, sim_time_ns=0, deadline_ns=None, states=states, controlled=np.ones(3, bool),
                         in_range=(1, 2), recipients=(1, 2), committed=committed,
                         conflicts=conflict_graph(committed, conflict_threshold_m(CFG)))
    assert min_distance_between_samples(p0[:5, :2], p1[:5, :2]) >= CFG.controller.safety_distance_m  # the window
    assert agent._broken([0, 1, 2]) == [(0, 1)]
    assert agent._broken_group(1, [(0, 1)]) == (0, 1)  # re-planned together, one cluster
    colour = greedy_colouring(agent.s.conflicts, [0, 1, 2])
    assert colour[0] != colour[1]
    # apart, nobody is broken
    agent.s.committed = {0: p0, 1: plan(p0[8, 0], p0[8, 1] - 0.5 - 0.5 * t[8], 0.0, 0.5), 2: committed[2]}
    assert agent._broken([0, 1, 2]) == []


# alike_max 0: a seed in which the losses break pairs (seed 1 broke none once the sideways starts changed its course)
@pytest.mark.parametrize("alike_max, seed", [(0, 3), (12, 1)])
def test_a_cluster_solved_alike_gives_every_member_the_same_plans_with_no_message_within_the_step(alike_max, seed):
    """Ethernet 100 ms (jitter 20), 5 % loss, 8 vehicles: a leader's plans come after its members' deadline, so
    vehicles end up on plans that part only over the robust window (broken pairs). Every member of a broken group
    (``alike_max`` 0) or of any cluster (12) solves the group's OCP itself: every member got the same plans for all of
    them (one solution), no leader's plans came, the plans the members apply keep d_safe pairwise over the whole
    horizon, and nobody collides. (With the leader's plans sent instead, they came late again, and the violation
    crept one sample closer every step until the vehicles collided: results.md §23.)"""
    cfg = build_config({}, ["sim.duration_s=12", "network.eth.delay_ms=100", "network.eth.jitter_ms=20",
                            "network.eth.loss=0.05", "network.wifi.loss=0.05", f"controller.committed_alike_max={alike_max}"])
    d_safe = cfg.controller.safety_distance_m
    groups = []

    def check(step, controllers):
        solved: dict[tuple[int, ...], list] = {}
        for c in controllers:
            s = c.s
            if s is not None and s.step == step and s.alike and s.group_plans is not None:
                assert s.plans_msg is None  # no leader's plans came (none were sent)
                solved.setdefault(s.cluster, []).append(c)
        for group, members in solved.items():
            groups.append((step, group, len(members)))
            for c in members[1:]:
                assert np.array_equal(c.s.group_plans, members[0].s.group_plans), (step, group, c.id)
            applied = {c.id: c.result.plans[c.id] for c in members if c.result.metrics.status == "ok"}
            ids = sorted(applied)
            for i, a in enumerate(ids):
                for b in ids[i + 1:]:
                    d = min_distance_between_samples(applied[a][1:, :2], applied[b][1:, :2])
                    assert d >= d_safe - 5e-3, (step, group, a, b, d)

    s = simulate(formation(8, seed, cfg), cfg, "scdmpc", inspect=check).summary
    assert sum(n > 1 for _, _, n in groups) >= (1 if alike_max == 0 else 20), groups  # not vacuous
    assert s["collisions"] == 0 and s["min_distance_m"] >= d_safe - 0.01


def test_clusters_solved_alike_or_led_take_the_same_decisions_when_every_message_is_in_time():
    """Without delays, solving a cluster in every member changes no decision (the solvers are deterministic): the same
    trajectory to the bit, with fewer message rounds."""
    out = {}
    for alike_max in (0, 12):
        cfg = build_config({}, ["sim.duration_s=6", f"controller.committed_alike_max={alike_max}"])
        out[alike_max] = simulate(family_scenario("crossing", 4, 1, cfg), cfg, "scdmpc")
    assert np.array_equal(out[0].trajectory, out[12].trajectory)
    assert out[12].summary["sync_rounds_max"] < out[0].summary["sync_rounds_max"]


def test_a_group_is_solved_alike_only_if_its_members_hear_the_same_vehicles_and_had_the_same_references():
    """Else their OCPs could differ; decided from the state list and the commits of the commands the members follow,
    the same in every agent."""
    sc = family_scenario("crossing", 3, 1, CFG)
    agent = CommittedAgent(0, sc.paths(CFG), CFG, None)
    from agent.committed import CommitStep
    r = agent.hearing_m
    states = np.zeros((3, 5))
    states[:, 0] = [0.0, 0.5, 0.5 + r - 0.1]  # 2 hears 1 but not 0
    agent.s = CommitStep(step=2, sim_time_ns=0, deadline_ns=None, states=states, controlled=np.ones(3, bool),
                         in_range=(1,), recipients=(1,))
    agent._turns = {0: {1: CommitInfo(-1, 7, True)}, 1: {1: CommitInfo(-1, 7, True)}}  # both followed their commands
    assert not agent._alike((0, 1))  # of step 1, with the same digest
    states[2, 0] = 0.6 + r  # 2 is beyond both
    assert agent._alike((0, 1))
    agent._turns[1][1] = CommitInfo(-1, 8, True)  # 1's references were not mine
    assert not agent._alike((0, 1))
    agent._turns[1][1] = CommitInfo(-1, 7, False)  # 1 had no time to solve alike (a real-time agent over its budget)
    assert not agent._alike((0, 1))
    agent._turns[1][1] = CommitInfo(-1, 7, True)
    assert agent._alike((0, 1))
    agent.s.command_steps = {1: 0}  # 1 follows an older command: its digest of step 1 is not known to all
    assert not agent._alike((0, 1))


@given(st.lists(st.floats(0.0, 2.0), min_size=1, max_size=400), st.floats(0.1, 1.0), st.integers(1, 30))
@settings(max_examples=200, deadline=None)
def test_the_alike_gate_holds_off_after_a_slow_step_and_doubles_the_hold_off_after_each_failed_try(loads, budget, holdoff):
    """Against a hand-written model of the rule: ready while steps keep within the budget; a step over it makes the agent
    not ready for holdoff steps, the next failed try for twice as many, and so on; slow steps while not ready restart the
    current hold-off."""
    gate = AlikeGate(budget, holdoff)
    period = 1_000_000
    ready, hold, nxt, tries_failed = True, 0, 0, 0
    for load in loads:
        elapsed = int(load * period)
        over = elapsed > budget * period
        if over:
            if ready:
                nxt = holdoff * 2 ** tries_failed
                tries_failed += 1
            hold = nxt
        elif hold:
            hold -= 1
        ready = hold == 0
        assert gate.observe(elapsed, period) is ready
    if all(int(load * period) <= budget * period for load in loads):
        assert gate.ready  # never over the budget: always ready


def test_a_cluster_with_a_member_that_has_no_time_to_solve_alike_is_led_and_decides_the_same():
    """An agent that says in its commits that it has no time (``alike_ready`` false, a real-time shell's AlikeGate) makes
    every cluster it is in led from the step after; without delays that changes no decision."""
    cfg = build_config({}, ["sim.duration_s=6"])
    led_with_0, alike_without_0 = [], []

    def no_time_for_0(step, controllers):
        controllers[0].alike_ready = False
        for c in controllers:
            if step >= 2 and len(c.s.cluster) > 1:
                (led_with_0 if 0 in c.s.cluster else alike_without_0).append(c.s.alike)

    slow = simulate(formation(8, 1, cfg), cfg, "scdmpc", inspect=no_time_for_0)
    assert led_with_0 and not any(led_with_0)  # not vacuous: 0 was in clusters, none solved alike
    assert any(alike_without_0)
    assert np.array_equal(slow.trajectory, simulate(formation(8, 1, cfg), cfg, "scdmpc").trajectory)
