"""Synchronization: Metropolis weights make it an average; the distributed protocol reaches consensus
on random connected graphs, terminates, and every agent of a component takes the same decision."""

import time

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import agent.protocol as protocol
from agent.ocp import OcpResult
from agent.sync import average, holders_heard, metropolis_weights, owner_weights, spread
from common.config import build_config
from common.graph import CouplingGraph
from common.messages import VehicleStates
from common.model import VehicleModel
from common.scenario import ReferencePath


@st.composite
def connected_graphs(draw, max_n=8):
    n = draw(st.integers(2, max_n))
    edges = set()
    for v in range(1, n):  # random spanning tree
        u = draw(st.integers(0, v - 1))
        edges.add((u, v))
    extra = draw(st.lists(st.tuples(st.integers(0, n - 1), st.integers(0, n - 1)), max_size=n))
    edges |= {(min(a, b), max(a, b)) for a, b in extra if a != b}
    return CouplingGraph(n, frozenset(edges))


@given(connected_graphs())
@settings(max_examples=60, deadline=None)
def test_weights_are_symmetric_stochastic(graph):
    for j in range(graph.n):
        holders = graph.subgraph_nodes(j)
        for i in holders:
            w = metropolis_weights(graph, i, j)
            assert set(w) == set(holders_heard(graph, i, j))
            assert sum(w.values()) == pytest.approx(1.0)
            assert min(w.values()) > 0
            for q, a in w.items():
                assert metropolis_weights(graph, q, j)[i] == pytest.approx(a)


@given(connected_graphs(), st.integers(0, 2**31 - 1))
@settings(max_examples=40, deadline=None)
def test_synchronous_iteration_converges_to_the_mean_of_the_initial_copies(graph, seed):
    rng = np.random.default_rng(seed)
    for j in range(graph.n):
        holders = graph.subgraph_nodes(j)
        copies = {q: rng.normal(size=(4, 5)) * [1, 1, 0.3, 1, 1] for q in holders}  # yaws within pi
        mean = sum(copies.values()) / len(copies)
        for _ in range(400):
            copies = {i: average(copies, metropolis_weights(graph, i, j), i) for i in holders}
        for c in copies.values():
            assert c == pytest.approx(mean, abs=1e-8)


@given(connected_graphs(), st.integers(0, 2**31 - 1))
@settings(max_examples=40, deadline=None)
def test_owner_rule_gives_the_exact_mean_in_two_rounds(graph, seed):
    rng = np.random.default_rng(seed)
    for j in range(graph.n):
        holders = graph.subgraph_nodes(j)
        copies = {q: rng.normal(size=(4, 5)) * [1, 1, 0.3, 1, 1] for q in holders}
        mean = sum(copies.values()) / len(copies)
        for new_round in (1, 2):
            copies = {i: average(copies, owner_weights(graph, i, j, new_round), i) for i in holders}
        for c in copies.values():
            assert np.array_equal(c, copies[j])
        assert copies[j] == pytest.approx(mean, abs=1e-12)


def test_angles_are_averaged_across_the_wrap():
    a = np.zeros((2, 5))
    b = np.zeros((2, 5))
    a[:, 2], b[:, 2] = np.pi - 0.1, -np.pi + 0.1  # 0.2 rad apart across +-pi
    avg = average({0: a, 1: b}, {0: 0.5, 1: 0.5}, 0)
    assert abs(abs(avg[0, 2]) - np.pi) < 1e-12
    assert spread([a, b]) == pytest.approx(0.2)


def _run_step(agents, states_msg):
    """Deliver every message to the agents of its sender's sub-graph until every agent has decided."""
    out = [m for a in agents for m in a.begin_step(states_msg)]
    while any(a.result is None for a in agents):
        assert out, f"protocol stalled: {[a.status().waiting_for for a in agents if a.result is None]}"
        batch, out = out, []
        for m in batch:
            for dst in m.vehicle_ids.tolist():
                if dst != m.sender:
                    agents[dst].receive(m)
        out = [m for a in agents if a.result is None for m in a.advance()]
    return [a.result for a in agents]


class _FakeOcp:
    """Returns dynamically consistent plans with agent-specific random speeds: inconsistent copies."""

    def __init__(self, model, rng):
        self.model, self.rng = model, rng

    def solve(self, z0, references, weights, obstacles=None, warm_states=None, **_):
        m, n_p = references.shape[:2]
        plans = np.empty((m, n_p + 1, 5))
        for k in range(m):
            base = warm_states[k, 1:, 3:5] if warm_states is not None else np.zeros((n_p, 2))
            inputs = np.clip(base + self.rng.normal(0, 0.01, size=(n_p, 2)), [0, -0.6], [0.8, 0.6])
            inputs[:, 0] = np.clip(inputs[:, 0], 0.05, 0.1)
            plans[k] = self.model.rollout(z0[k], inputs, 0.2)
        return OcpResult(states=plans, success=True, status="fake", iterations=0, solve_time_s=0.0, cost=0.0)


class _FakeBank:
    def __init__(self, model, seed):
        self.ocp = _FakeOcp(model, np.random.default_rng(seed))

    def get(self, m, n_obstacles=0):
        return self.ocp

    @staticmethod
    def work_clock_ns():  # as SolverBank's: nothing is built here
        return time.perf_counter_ns()


@pytest.mark.parametrize("rule", ["owner", "metropolis"])
@given(graph=connected_graphs(), seed=st.integers(0, 1000))
@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
def test_distributed_protocol_reaches_consistency_and_one_decision(rule, graph, seed):
    cfg = build_config({}, ["controller.horizon_steps=6", "controller.obstacle_slots=0", f"controller.sync_rule={rule}"])
    model = VehicleModel(cfg.vehicle)
    n = graph.n
    pts = np.column_stack([np.linspace(0, 1, 50), np.zeros(50), np.zeros(50), np.linspace(0, 1, 50)])
    paths = [ReferencePath(pts + [0, 2.0 * k, 0, 0], 0.1, 0.3) for k in range(n)]
    agents = [protocol.ScdmpcAgent(i, paths, cfg, _FakeBank(model, seed * 100 + i)) for i in range(n)]
    original = protocol.coupling_graph
    protocol.coupling_graph = lambda *a, **k: graph
    try:
        states = np.zeros((n, 5))
        states[:, 1] = 2.0 * np.arange(n)  # 2 m apart: plans never conflict
        results = _run_step(agents, VehicleStates(sender="lab", step=0, sim_time_ns=0, states=states))
    finally:
        protocol.coupling_graph = original
    # owner rule: every copy is its owner's plan (exact); Metropolis: every copy of j was within tol of
    # j's copy when j flagged, and later updates stay in the convex hull: at most 2 tol apart
    tol = 0.0 if rule == "owner" else 2 * cfg.controller.sync_tolerance
    decisions = {r.command.fallback for r in results}
    assert len(decisions) == 1, "every agent of the (connected) graph takes the same decision"
    if not results[0].command.fallback:
        for j in range(n):
            own = results[j].copies[j]
            for q in graph.subgraph_nodes(j):
                assert np.abs(results[q].copies[j] - own).max() <= tol * (1 + 1e-9)
        for r in results:
            assert r.metrics.inconsistency_m <= tol
            assert r.metrics.sync_rounds <= cfg.controller.max_sync_rounds + 1
