"""Coupling graph: symmetric, bounded degree, deterministic."""

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from common.graph import complete_graph, coupling_graph

positions = st.integers(1, 12).flatmap(lambda n: arrays(np.float64, (n, 2), elements=st.floats(0, 4)))


@given(positions, st.floats(0.1, 3.0), st.integers(0, 5))
@settings(max_examples=200, deadline=None)
def test_symmetric_bounded_and_within_radius(pos, radius, max_degree):
    g = coupling_graph(pos, radius, max_degree)
    for i in range(g.n):
        assert len(g.neighbours(i)) <= max_degree
        for j in g.neighbours(i):
            assert i in g.neighbours(j)
            assert np.hypot(*(pos[i] - pos[j])) < radius
    assert all(i < j for i, j in g.edges)


@given(positions, st.floats(0.1, 3.0), st.integers(0, 5))
@settings(max_examples=100, deadline=None)
def test_deterministic_and_maximal(pos, radius, max_degree):
    g1 = coupling_graph(pos, radius, max_degree)
    g2 = coupling_graph(pos.copy(), radius, max_degree)
    assert g1.edges == g2.edges
    # greedy maximality: a candidate pair left out has an end that is already full
    for i in range(len(pos)):
        for j in range(i + 1, len(pos)):
            if np.hypot(*(pos[i] - pos[j])) < radius and (i, j) not in g1.edges:
                assert len(g1.neighbours(i)) == max_degree or len(g1.neighbours(j)) == max_degree


def test_nearest_pairs_win_under_the_degree_bound():
    pos = np.array([[0, 0], [0.3, 0], [0.0, 0.5], [1.0, 0.0]])
    g = coupling_graph(pos, 2.0, 1)
    assert g.edges == {(0, 1), (2, 3)} or g.edges == frozenset({(0, 1), (2, 3)})


def test_subgraph_component_diameter():
    g = coupling_graph(np.array([[0, 0], [1, 0], [2, 0], [3, 0], [10, 10]]), 1.5, 3)
    assert g.subgraph_nodes(1) == (0, 1, 2)
    assert g.subgraph_edges(1) == ((0, 1), (1, 2))
    assert g.component(0) == (0, 1, 2, 3)
    assert g.component_diameter(0) == 3
    assert g.component_diameter(4) == 0
    assert complete_graph(4).component_diameter(2) == 1
