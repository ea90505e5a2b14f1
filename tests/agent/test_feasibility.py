"""The feasibility check catches constructed violations of each kind."""

import numpy as np

from agent.feasibility import check_plans
from common.config import Config
from common.model import VehicleModel

CFG = Config()
MODEL = VehicleModel(CFG.vehicle)


def _straight(y, v=0.4, x0=0.0, yaw=0.0, steps=15):
    z0 = np.array([x0, y, yaw, v, 0.0])
    return MODEL.rollout(z0, np.tile([v, 0.0], (steps, 1)), 0.2)


def test_consistent_plans_pass():
    res = check_plans({0: _straight(0.0), 1: _straight(1.0)}, [(0, 1)], MODEL, CFG.controller)
    assert res.ok and res.reasons == []


def test_head_on_plans_violate_the_safety_distance():
    a = _straight(0.0, x0=0.0)
    b = _straight(0.05, x0=2.4, yaw=np.pi)
    res = check_plans({0: a, 1: b}, [(0, 1)], MODEL, CFG.controller)
    assert not res.ok and "safety" in res.reasons
    # the same plans are fine when the pair is not coupled (not checked)
    assert check_plans({0: a, 1: b}, [], MODEL, CFG.controller).ok


def test_averaged_turns_violate_the_dynamics():
    z0 = np.array([0, 0, 0, 0.8, 0.0])
    left = MODEL.rollout(z0, np.tile([0.8, 0.6], (15, 1)), 0.2)
    right = MODEL.rollout(z0, np.tile([0.8, -0.6], (15, 1)), 0.2)
    avg = (left + right) / 2  # straight inputs (steering 0, within the rate limit of the first step? no: checked below)
    res = check_plans({0: avg}, [], MODEL, CFG.controller)
    assert not res.ok and res.reasons == ["dynamics"]


def test_bounds_and_rate():
    plan = _straight(0.0)
    plan[5:, 3] = 1.5  # faster than allowed, and a jump in speed
    plan = MODEL.rollout(plan[0], plan[1:, 3:5], 0.2)
    res = check_plans({0: plan}, [], MODEL, CFG.controller)
    assert set(res.reasons) == {"bounds", "rate"}
