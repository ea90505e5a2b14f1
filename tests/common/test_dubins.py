"""Dubins paths: endpoints, curvature bound, shortest on known cases."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from common import dubins

poses = st.tuples(st.floats(-3, 3), st.floats(-3, 3), st.floats(-math.pi, math.pi))


def _yaw_err(a, b):
    return abs((a - b + math.pi) % (2 * math.pi) - math.pi)


@given(poses, poses, st.floats(0.2, 1.0))
@settings(max_examples=150, deadline=None)
def test_every_word_ends_at_the_goal_with_bounded_curvature(start, goal, radius):
    paths = dubins.all_paths(start, goal, radius)
    assert paths, "at least one Dubins word always exists"
    for path in paths:
        pts = dubins.sample(path, 0.005)
        assert pts[0, :3] == pytest.approx(start)
        # 1e-7 m: near-degenerate words (a goal nanometres beside the start: a whole loop) lose up to the square root
        # of the machine precision in their arc lengths (found: 1.3e-9 m at a goal 6e-8 m beside the start)
        assert math.hypot(pts[-1, 0] - goal[0], pts[-1, 1] - goal[1]) < 1e-7
        assert _yaw_err(pts[-1, 2], goal[2]) < 1e-7
        ds = np.diff(pts[:, 3])
        curvature = np.abs(np.diff(pts[:, 2]))[ds > 1e-9] / ds[ds > 1e-9]
        assert curvature.max(initial=0) <= 1 / radius + 1e-6
        # the sampled polyline is as long as the path says (arc length is exact)
        assert pts[-1, 3] == pytest.approx(path.length_m)


def test_straight_line_is_shortest():
    p = dubins.shortest_path((0, 0, 0.7), (2 * math.cos(0.7), 2 * math.sin(0.7), 0.7), 0.5)
    assert p.length_m == pytest.approx(2.0)
    assert p.word[1] == "S" and p.segments[0] == pytest.approx(0) and p.segments[2] == pytest.approx(0)


def test_u_turn_is_a_half_circle():
    p = dubins.shortest_path((0, 0, 0), (0, 1.0, math.pi), 0.5)
    assert p.length_m == pytest.approx(math.pi * 0.5)


def test_quarter_turn_then_straight():
    # left quarter circle of radius 0.5 ends at (0.5, 0.5) facing +y; then 1 m straight
    p = dubins.shortest_path((0, 0, 0), (0.5, 1.5, math.pi / 2), 0.5)
    assert p.length_m == pytest.approx(math.pi / 4 + 1.0)


@given(poses, poses)
@settings(max_examples=100, deadline=None)
def test_shortest_is_no_longer_than_any_word_or_the_straight_distance(start, goal):
    paths = dubins.all_paths(start, goal, 0.5)
    best = dubins.shortest_path(start, goal, 0.5)
    assert best.length_m == min(p.length_m for p in paths)
    # (segments are computed to about 1e-8 m: a start 6e-9 m behind the goal gives the empty path)
    assert best.length_m >= math.hypot(goal[0] - start[0], goal[1] - start[1]) - 1e-7
