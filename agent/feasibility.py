"""Feasibility check of synchronized plans (SCDMPC Alg. 3, DESIGN.md §3.3).

Averaged plans satisfy the box and rate limits by convexity, but not necessarily the non-convex
safety distance nor the dynamics; this checks all of them and says which failed.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from common.config import ControllerConfig
from common.geometry import min_distance_between_samples
from common.model import SPEED, STEER, VehicleModel


@dataclass(frozen=True)
class Feasibility:
    """Outcome of a check: ``ok`` and, if not, the violated kinds with their worst values."""

    ok: bool
    min_distance_m: float
    dynamics_error_m: float
    bound_violation: float
    rate_violation: float

    @property
    def reasons(self) -> list[str]:
        return [name for name, bad in (("safety", self.min_distance_m < -1e-6), ("dynamics", self.dynamics_error_m < 0),
                                        ("bounds", self.bound_violation > 1e-6), ("rate", self.rate_violation > 1e-6)) if bad]


def check_plans(plans: dict[int, np.ndarray], edges: list[tuple[int, int]], model: VehicleModel,
                cfg: ControllerConfig, tol: float = 1e-6) -> Feasibility:
    """Check plans {vehicle: (N_p + 1, 5)} against the limits, the model, and d_safe on ``edges``.

    The safety distance is checked on the *rollouts* of the plans' inputs from their initial
    states, which is what the vehicles will do when they follow their commands (an averaged plan's
    positions are not exactly that), and between the samples as well as at them; the dynamics
    check bounds the gap between plan and rollout.
    """
    lo, hi = model.input_lower, model.input_upper
    rate = model.input_rate_limit(cfg.dt_s)
    rolled: dict[int, np.ndarray] = {}
    dyn, bnd, rte = 0.0, 0.0, 0.0
    for j, plan in plans.items():
        inputs = plan[1:, SPEED:STEER + 1]
        rolled[j] = model.rollout(plan[0], inputs, cfg.dt_s)
        dyn = max(dyn, float(np.hypot(*(rolled[j][:, :2] - plan[:, :2]).T).max()))
        bnd = max(bnd, float(np.max(np.maximum(inputs - hi, lo - inputs))))
        rte = max(rte, float(np.max(np.abs(np.diff(plan[:, SPEED:STEER + 1], axis=0)) - rate)))
    d_min = np.inf
    for a, b in edges:  # from the current positions on: between the samples too
        d_min = min(d_min, min_distance_between_samples(rolled[a][:, :2], rolled[b][:, :2]))
    safe = d_min >= cfg.safety_distance_m - tol
    ok = safe and dyn <= cfg.dynamics_tolerance_m and bnd <= tol and rte <= tol
    return Feasibility(ok=ok, min_distance_m=d_min - cfg.safety_distance_m if np.isfinite(d_min) else np.inf,
                       dynamics_error_m=cfg.dynamics_tolerance_m - dyn, bound_violation=max(bnd, 0.0),
                       rate_violation=max(rte, 0.0))
