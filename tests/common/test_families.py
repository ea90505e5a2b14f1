"""Scenario families: reproducible by seed, valid (apart, inside the area), shaped as documented, bad input refused."""

import math

import numpy as np
import pytest

from common.config import build_config
from common.errors import ConfigError
from common.families import LIMITS, family_scenario
from common.scenario import _inside

CFG = build_config({}, [])


@pytest.mark.parametrize("name", sorted(LIMITS))
def test_every_size_and_seed_is_valid_and_reproducible(name):
    lo, hi = LIMITS[name]
    sizes = sorted({lo, (lo + hi) // 2, hi})
    sep = CFG.scenario.min_start_separation_m
    for n in sizes:
        for seed in (1, 2, 3):
            sc = family_scenario(name, n, seed, CFG)
            assert sc == family_scenario(name, n, seed, CFG)  # same seed, same scenario
            assert sc.n == n and sc.seed == seed
            for poses, least in ((sc.starts, min(sep, 0.5)), (sc.goals, CFG.controller.safety_distance_m)):
                d = [math.hypot(p[0] - q[0], p[1] - q[1]) for k, p in enumerate(poses) for q in poses[k + 1:]]
                assert min(d, default=9) >= least - 1e-9
            for path in sc.paths(CFG):
                assert _inside(path.points, sc.area_m, CFG.scenario.path_margin_m)
    assert family_scenario(name, sizes[-1], 1, CFG) != family_scenario(name, sizes[-1], 2, CFG)


def test_swap_goes_to_the_antipode_and_crossing_straight_across():
    sc = family_scenario("swap", 8, 4, CFG)
    centre = np.array(sc.area_m) / 2
    for s, g in zip(sc.starts, sc.goals):
        assert np.allclose(np.array(s[:2]) + np.array(g[:2]), 2 * centre)
    sc = family_scenario("crossing", 8, 4, CFG)
    for s, g in zip(sc.starts, sc.goals):
        heading = np.array([math.cos(s[2]), math.sin(s[2])])
        move = np.array(g[:2]) - np.array(s[:2])
        assert s[2] == g[2] and np.dot(move, heading) == pytest.approx(np.linalg.norm(move))
    assert len({round(s[2] % (2 * math.pi), 6) for s in sc.starts}) == 4  # all four approaches


def test_corridor_vehicles_meet_head_on():
    sc = family_scenario("corridor", 4, 1, CFG)
    headings = [round(math.cos(s[2])) for s in sc.starts]
    assert headings == [1, -1, 1, -1]
    for s, g in zip(sc.starts, sc.goals):
        assert (g[0] - s[0]) * math.cos(s[2]) > 1.5  # a long way along its heading, past the others


@pytest.mark.parametrize("name, n, match", [("swap", 3, "4 to 12"), ("crossing", 9, "2 to 8"),
                                            ("nope", 4, "expected one of")])
def test_bad_input_is_refused_with_what_was_expected(name, n, match):
    with pytest.raises(ConfigError, match=match):
        family_scenario(name, n, 1, CFG)
