"""Priority order of the priority fallback, and the hard obstacles it plans against."""

import numpy as np
from hypothesis import given, settings

from agent.ocp import MultiVehicleOcp
from agent.priority import higher_neighbours, priority_levels
from common.config import build_config
from common.geometry import min_distance_between_samples
from common.model import VehicleModel
from tests.agent.test_sync import connected_graphs


@given(connected_graphs(max_n=12))
@settings(max_examples=60, deadline=None)
def test_levels_colour_the_graph_within_its_degree(graph):
    levels = priority_levels(graph)
    assert levels == priority_levels(graph)  # the same in every agent
    for i in range(graph.n):
        assert levels[i] <= len(graph.neighbours(i))  # a chain of waits is at most max degree + 1 long
        for q in graph.neighbours(i):
            assert levels[q] != levels[i]
            # of every coupled pair exactly one waits for the other
            assert (q in higher_neighbours(graph, levels, i)) != (i in higher_neighbours(graph, levels, q))


def test_a_hard_obstacle_is_kept_at_the_safety_distance_where_a_soft_one_is_not():
    cfg = build_config({}, ["controller.horizon_steps=10", "controller.obstacle_penalty=1"])
    model = VehicleModel(cfg.vehicle)
    ocp = MultiVehicleOcp(model, cfg.controller, 1, None, 1)
    n_p = cfg.controller.horizon_steps
    z0 = np.array([[0.5, 1.0, 0.0, 0.5, 0.0]])
    ref = np.zeros((1, n_p, 4))
    ref[0, :, 0] = 0.5 + 0.1 * np.arange(1, n_p + 1)  # straight through the obstacle
    ref[0, :, 1] = 1.0
    ref[0, :, 3] = 0.5
    obstacle = np.tile([1.3, 1.0], (n_p, 1))[None]  # parked on the path, 0.8 m ahead
    soft = ocp.solve(z0, ref, np.ones(1), obstacle)
    hard = ocp.solve(z0, ref, np.ones(1), obstacle, hard=1)
    d = cfg.controller.safety_distance_m
    still = np.vstack([[1.3, 1.0]] * (n_p + 1))
    assert min_distance_between_samples(soft.states[0][:, :2], still) < d  # a cheap slack: it drives through
    assert hard.success
    assert np.hypot(*(hard.states[0][1:n_p, :2] - [1.3, 1.0]).T).min() >= d + cfg.controller.safety_margin_m - 1e-6
