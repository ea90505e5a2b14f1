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
    ids = list(plans)
    stacked = np.array([plans[j] for j in ids])  # (M, T+1, 5)
    inputs = stacked[:, 1:, SPEED:STEER + 1]
    rolled_all = model.rollout_many(stacked[:, 0], inputs, cfg.dt_s)
    rolled = dict(zip(ids, rolled_all))
    dyn = float(np.hypot(*(rolled_all[:, :, :2] - stacked[:, :, :2]).transpose(2, 0, 1)).max()) if ids else 0.0
    bnd = float(np.max(np.maximum(inputs - hi, lo - inputs))) if ids else 0.0
    rte = float(np.max(np.abs(np.diff(stacked[:, :, SPEED:STEER + 1], axis=1)) - rate)) if ids else 0.0
    d_min = np.inf
    for a, b in edges:  # from the current positions on: between the samples too
        d_min = min(d_min, min_distance_between_samples(rolled[a][:, :2], rolled[b][:, :2]))
    safe = d_min >= cfg.safety_distance_m - tol
    ok = safe and dyn <= cfg.dynamics_tolerance_m and bnd <= tol and rte <= tol
    return Feasibility(ok=ok, min_distance_m=d_min - cfg.safety_distance_m if np.isfinite(d_min) else np.inf,
                       dynamics_error_m=cfg.dynamics_tolerance_m - dyn, bound_violation=max(bnd, 0.0),
                       rate_violation=max(rte, 0.0))
