"""The one vehicle model, used by the controllers (casadi) and by the plant (numpy).

Kinematic bicycle referenced to the centre of gravity (paper glossary; DESIGN.md §5)::

    beta    = atan(l_r / L * tan(delta))
    x'      = v cos(psi + beta)
    y'      = v sin(psi + beta)
    psi'    = v cos(beta) tan(delta) / L

The inputs are the commanded speed ``v`` and steering angle ``delta``; the vehicle applies a
command at once and keeps it constant over a period (zero-order hold). The model state carries the
input in force, ``[x, y, psi, v, delta]``, so that input-rate costs and limits stay inside one stage
of the OCP (DESIGN.md §7)::

    state z = [x_m, y_m, yaw_rad, speed_mps, steering_rad]   shape (5,)
    input u = [speed_mps, steering_rad]                       shape (2,)
    z+ = [pose after holding u for dt, u]

The plant integrates :func:`pose_rhs` with classical RK4 steps (numpy); the OCPs' casadi step is the
same RK4 written in closed form (:meth:`VehicleModel.casadi_step`, tested against the numpy one), so
the controller's prediction and the plant cannot drift apart.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from common.config import VehicleConfig

STATE_DIM = 5
INPUT_DIM = 2
X, Y, YAW, SPEED, STEER = range(5)


@dataclass(frozen=True)
class VehicleModel:
    """Kinematic bicycle with limits; see the module docstring for the state layout."""

    params: VehicleConfig

    @property
    def input_lower(self) -> np.ndarray:
        p = self.params
        return np.array([p.min_speed_mps, -p.max_steering_rad])

    @property
    def input_upper(self) -> np.ndarray:
        p = self.params
        return np.array([p.max_speed_mps, p.max_steering_rad])

    def input_rate_limit(self, dt_s: float) -> np.ndarray:
        """Largest change of [speed, steering] from one period to the next, shape (2,)."""
        p = self.params
        return np.array([p.max_acceleration_mps2 * dt_s, p.max_steering_rate_radps * dt_s])

    def pose_rhs(self, pose: np.ndarray, u: np.ndarray) -> list[np.ndarray]:
        """Time derivative of [x, y, yaw] under input u = [speed, steering] (numpy, vectorized over trailing axes)."""
        p = self.params
        speed, steer = u[0], u[1]
        beta = np.arctan(p.rear_axle_to_cg_m / p.wheelbase_m * np.tan(steer))
        return [
            speed * np.cos(pose[2] + beta),
            speed * np.sin(pose[2] + beta),
            speed * np.cos(beta) * np.tan(steer) / p.wheelbase_m,
        ]

    def rk4_pose(self, pose: np.ndarray, u: np.ndarray, h: float) -> np.ndarray:
        """One classical Runge-Kutta step of length h [s] for the pose."""
        k1 = np.array(self.pose_rhs(pose, u))
        k2 = np.array(self.pose_rhs(pose + h / 2 * k1, u))
        k3 = np.array(self.pose_rhs(pose + h / 2 * k2, u))
        k4 = np.array(self.pose_rhs(pose + h * k3, u))
        return pose + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)

    def step(self, z: np.ndarray, u: np.ndarray, dt_s: float, substeps: int = 1) -> np.ndarray:
        """Advance state z (5,) by dt_s holding input u (2,), with `substeps` RK4 steps; numpy."""
        pose = np.asarray(z[:3], dtype=float)
        u = np.asarray(u, dtype=float)
        h = dt_s / substeps
        for _ in range(substeps):
            pose = self.rk4_pose(pose, u, h)
        return np.concatenate([pose, u])

    def rollout(self, z0: np.ndarray, inputs: np.ndarray, dt_s: float, substeps: int = 1) -> np.ndarray:
        """States (K+1, 5) reached from z0 (5,) under inputs (K, 2)."""
        return self.rollout_many(np.asarray(z0, dtype=float)[None], np.asarray(inputs, dtype=float)[None], dt_s,
                                 substeps)[0]

    def rollout_many(self, z0: np.ndarray, inputs: np.ndarray, dt_s: float, substeps: int = 1) -> np.ndarray:
        """States (M, K+1, 5) of M vehicles from z0 (M, 5) under inputs (M, K, 2), vectorized over M and K.

        The classical RK4 steps of :meth:`rk4_pose`, to the last bit, without a loop over the horizon: with
        the input held, the yaw rate is the same at every stage, so each step's yaw increment depends on
        the input alone and the yaws are a running sum; given them, every stage of every step is known, and
        the positions are running sums too (``np.add.accumulate`` adds in the loop's order)."""
        z0 = np.asarray(z0, dtype=float)
        inputs = np.asarray(inputs, dtype=float)
        m, k_steps = inputs.shape[:2]
        p = self.params
        h = dt_s / substeps
        u = np.repeat(inputs, substeps, axis=1) if substeps > 1 else inputs  # (M, K s, 2): one row per RK4 step
        speed, steer = u[..., 0], u[..., 1]
        beta = np.arctan(p.rear_axle_to_cg_m / p.wheelbase_m * np.tan(steer))
        rate = speed * np.cos(beta) * np.tan(steer) / p.wheelbase_m  # the yaw rate of every stage (pose_rhs)
        yaw = np.add.accumulate(np.concatenate([z0[:, 2:3], h / 6 * (rate + 2 * rate + 2 * rate + rate)], axis=1), axis=1)
        start = yaw[:, :-1]
        half, full = start + h / 2 * rate, start + h * rate  # the yaw of stages 2 and 3, and of stage 4
        steps = []
        for trig in (np.cos, np.sin):
            k1, k2, k4 = speed * trig(start + beta), speed * trig(half + beta), speed * trig(full + beta)
            steps.append(h / 6 * (k1 + 2 * k2 + 2 * k2 + k4))
        out = np.empty((m, k_steps + 1, STATE_DIM))
        out[:, 0] = z0
        if k_steps * substeps == 1:  # one step (a pose moved on by its age): the sums are one addition
            out[:, 1, 0] = z0[:, 0] + steps[0][:, 0]
            out[:, 1, 1] = z0[:, 1] + steps[1][:, 0]
            out[:, 1, 2] = yaw[:, 1]
            out[:, 1, 3:] = inputs[:, 0]
            return out
        pick = slice(substeps, None, substeps)  # the period boundaries
        out[:, 1:, 0] = np.add.accumulate(np.concatenate([z0[:, 0:1], steps[0]], axis=1), axis=1)[:, pick]
        out[:, 1:, 1] = np.add.accumulate(np.concatenate([z0[:, 1:2], steps[1]], axis=1), axis=1)[:, pick]
        out[:, 1:, 2] = yaw[:, pick]
        out[:, 1:, 3:] = inputs
        return out

    def emergency_braking(self, z0: np.ndarray, decel_mps2: float, dt_s: float, substeps: int, periods: int) -> np.ndarray:
        """States (periods+1, 5) at the period boundaries of a vehicle braking from z0 (5,) at decel_mps2 with the
        steering held, the speed lowered every one of the ``substeps`` sub-steps of a period: the lab plant's
        braking of a lost vehicle, step for step (the agents predict it with this)."""
        out = np.empty((periods + 1, STATE_DIM))
        z = np.array(z0, dtype=float)
        out[0] = z
        h = dt_s / substeps
        for k in range(periods):
            for _ in range(substeps):
                u = np.array([brake_speed(z[3], decel_mps2 * h), z[4]])
                z = np.concatenate([self.rk4_pose(z[:3], u, h), u])
            out[k + 1] = z
        return out

    def casadi_step(self, dt_s: float, substeps: int = 1) -> Any:
        """casadi Function F(z[5], u[2]) -> z+[5], the discrete model the OCPs use: the RK4 steps of :meth:`rk4_pose`
        in closed form. With the input held the yaw rate w is the same in every stage, so stages 2 and 3 are alike,
        and cos a + 4 cos(a + t/2) + cos(a + t) = (4 + 2 cos t/2) cos(a + t/2) with t = h w. A step of length h is
        then ``x+ = x + s cos(psi + phi)``, ``y+ = y + s sin(psi + phi)``, ``psi+ = psi + h w`` with
        ``s = h v (4 + 2 cos(h w / 2)) / 6`` and ``phi = beta + h w / 2``, functions of the input alone: equal to
        the stage-by-stage RK4 up to rounding, in less than half its instructions, and its Hessian too (the OCP's
        Hessian of the Lagrangian and Jacobian are evaluated every solver iteration)."""
        import casadi as ca

        z = ca.SX.sym("z", STATE_DIM)
        u = ca.SX.sym("u", INPUT_DIM)
        p = self.params
        h = dt_s / substeps
        beta = ca.atan(p.rear_axle_to_cg_m / p.wheelbase_m * ca.tan(u[1]))
        turn = h * u[0] * ca.cos(beta) * ca.tan(u[1]) / p.wheelbase_m  # the yaw change of one step
        length = h * u[0] * (4 + 2 * ca.cos(turn / 2)) / 6
        phi = beta + turn / 2
        x, y, yaw = z[0], z[1], z[2]
        for _ in range(substeps):
            x, y, yaw = x + length * ca.cos(yaw + phi), y + length * ca.sin(yaw + phi), yaw + turn
        return ca.Function("bicycle_step", [z, u], [ca.vertcat(x, y, yaw, u)], ["z", "u"], ["z_next"])


def brake_speed(v: float, dv: float) -> float:
    """Speed after braking by dv >= 0 from v: towards 0 from either side, never past it.

    Braking from reverse must slow the reversing vehicle down too (a one-sided max(v - dv, ...)
    kept a reversing vehicle reversing: found as a collision at 16 vehicles with reversing allowed).
    """
    return max(v - dv, 0.0) if v > 0 else min(v + dv, 0.0)

