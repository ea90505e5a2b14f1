"""Footprints, overlap test and the between-samples distance."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from common.geometry import (
    closer_than,
    colliding_pairs,
    footprint_corners,
    min_distance_between_samples,
    min_distances_between_samples,
    polyline_lengths,
    rectangles_overlap,
)

L, W = 0.22, 0.107


def test_side_by_side_and_in_line_contacts():
    assert colliding_pairs(np.array([[0, 0, 0], [0.10, 0, 0]]), L, W) == [(0, 1)]  # in line, 10 cm apart
    assert colliding_pairs(np.array([[0, 0, 0], [0.23, 0, 0]]), L, W) == []
    assert colliding_pairs(np.array([[0, 0, 0], [0, 0.10, 0]]), L, W) == [(0, 1)]  # side by side
    assert colliding_pairs(np.array([[0, 0, 0], [0, 0.11, 0]]), L, W) == []


@given(st.floats(-math.pi, math.pi), st.floats(-math.pi, math.pi), st.floats(0, 2 * math.pi))
@settings(max_examples=200, deadline=None)
def test_safety_distance_excludes_overlap_in_any_orientation(yaw_a, yaw_b, bearing):
    # 0.25 m exceeds the sum of the half diagonals (2 x 0.1223 m): no overlap whatever the yaws
    d = 0.25
    a = footprint_corners(0, 0, yaw_a, L, W)
    b = footprint_corners(d * math.cos(bearing), d * math.sin(bearing), yaw_b, L, W)
    assert not rectangles_overlap(a, b)


def test_between_samples_distance_of_a_crossing():
    # a moves along +x, b along -x, 0.1 m apart laterally: they meet between the two samples
    a = np.array([[-0.5, 0.0], [0.5, 0.0]])
    b = np.array([[0.5, 0.1], [-0.5, 0.1]])
    assert min_distance_between_samples(a, b) == pytest.approx(0.1)
    assert np.hypot(*(a - b).T).min() > 1.0  # the samples alone see nothing


def test_between_samples_distance_of_parallel_motion():
    t = np.linspace(0, 1, 5)
    a = np.column_stack([t, np.zeros(5)])
    assert min_distance_between_samples(a, a + [0, 0.3]) == pytest.approx(0.3)


def test_batched_between_samples_distances_are_each_pairs_own():
    """P pairs at once: each pair's distance is the one of the pair alone, and a dense search along the
    segments bounds it from above within the search's resolution."""
    rng = np.random.default_rng(3)
    a, b = rng.uniform(0, 1, (7, 9, 2)), rng.uniform(0, 1, (7, 9, 2))
    batch = min_distances_between_samples(a, b)
    t = np.linspace(0, 1, 2001)[:, None, None]
    for p in range(7):
        assert batch[p] == min_distance_between_samples(a[p], b[p])
        dense = (a[p, :-1] + t * (a[p, 1:] - a[p, :-1])) - (b[p, :-1] + t * (b[p, 1:] - b[p, :-1]))
        assert batch[p] <= np.hypot(dense[..., 0], dense[..., 1]).min() + 1e-12
        assert batch[p] >= np.hypot(dense[..., 0], dense[..., 1]).min() - 1e-3


@settings(max_examples=60, deadline=None)
@given(st.integers(1, 300), st.integers(1, 300), st.floats(0.01, 1.0), st.integers(0, 2**32 - 1))
def test_closer_than_is_the_hypot_comparison_exactly_also_at_the_limit(n, m, limit, seed):
    rng = np.random.default_rng(seed)
    a, b = rng.uniform(0.0, 4.0, (n, 2)), rng.uniform(0.0, 4.0, (m, 2))
    b[0] = a[0] + [limit, 0.0]  # exactly at the limit, and as near as rounding makes it
    b[-1] = a[-1] + [0.6 * limit, 0.8 * limit]
    want = np.hypot(*(a[:, None] - b[None]).transpose(2, 0, 1)) < limit
    assert np.array_equal(closer_than(a, b, limit), want)


def test_polyline_lengths_sum_the_segments():
    square = [[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0], [0.0, 0.0]]
    diagonal = [[0.0, 0.0], [3.0, 4.0], [3.0, 4.0], [0.0, 0.0], [0.0, 0.0]]  # standing still adds nothing
    assert np.allclose(polyline_lengths(np.array([square, diagonal])), [4.0, 10.0])
    assert polyline_lengths(np.zeros((2, 1, 2))).tolist() == [0.0, 0.0]  # one point: no length
