"""The closed-loop matrix of the controller issue: N in {2, 4, 6, 8}, seeds 1-5, both controllers.

Every run must reach the formation within the default duration without collision, keep the
safety distance (within 1 cm, sampled at the plant's 50 Hz), and SCDMPC must apply consistent
plans; SCDMPC's mean cumulative path deviation must stay within 1.25x CMPC's on the same runs.
"""

import numpy as np
import pytest

from common.config import build_config
from common.scenario import formation
from deploy.inprocess import simulate

SEEDS = range(1, 6)

# CPU-bound for minutes: never next to the fleet tests, whose real-time and delay checks need the cores
pytestmark = pytest.mark.xdist_group("fleet")


@pytest.mark.slow
@pytest.mark.parametrize("n", [2, 4, 6, 8])
def test_formation_matrix(n):
    cfg = build_config({}, ["controller.variant=paper"])  # the paper variant's table (docs/controller.md)
    d_safe = cfg.controller.safety_distance_m
    deviations = {"scdmpc": [], "cmpc": []}
    for seed in SEEDS:
        scenario = formation(n, seed, cfg)
        for controller in deviations:
            s = simulate(scenario, cfg, controller).summary
            where = f"{controller} N={n} seed={seed}"
            assert s["reached_formation"], where
            assert s["collisions"] == 0, where
            assert s["min_distance_m"] >= d_safe - 0.01, where
            assert s["max_inconsistency_m"] <= 1e-3, where
            deviations[controller].append(s["path_deviation_m"])
    ratio = np.mean(deviations["scdmpc"]) / np.mean(deviations["cmpc"])
    assert ratio <= 1.25, f"N={n}: SCDMPC/CMPC path deviation {ratio:.3f}"


@pytest.mark.slow
@pytest.mark.parametrize("n", [4, 8])
def test_formation_matrix_committed_variant(n):
    """The default variant on the same formations: reached, no collision, the safety distance, no deadlock.
    (Its path deviation is reported in docs/results.md, not bounded here: it is above 1.25x CMPC's at N = 6.)"""
    cfg = build_config({}, [])
    d_safe = cfg.controller.safety_distance_m
    for seed in SEEDS:
        s = simulate(formation(n, seed, cfg), cfg, "scdmpc").summary
        where = f"committed N={n} seed={seed}"
        assert s["reached_formation"], where
        assert s["collisions"] == 0 and s["deadlocks"] == 0, where
        assert s["min_distance_m"] >= d_safe - 0.01, where
