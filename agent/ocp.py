"""The multi-vehicle OCP (paper eq. 1) in casadi, described once and solved with parameters.

One :class:`MultiVehicleOcp` covers M vehicles over the horizon N_p. It is both the local CDMPC
problem of an agent (M = |V_i|, the agent and its neighbours, weights w_{i->j}) and the
centralized CMPC problem (M = all vehicles, all weights 1, all pairs coupled).

Decision variables, stage by stage (the order fatrop's structure detection needs)::

    stage k = 0..N_p-1:  z_k (5 M), u_k (2 M), s_k (K obstacle slacks)
    stage N_p:           z_Np (5 M)

Cost (weighted l2, coupling objective omitted as in the paper's evaluation)::

    sum_j w_j [ sum_{k=1}^{Np-1} l_x(z_jk, r_jk) + l_f(z_jNp, r_jNp) + sum_{k=0}^{Np-1} l_u(u_jk - u_j,k-1) ]
    l_x = q_p |p - p_r|^2 + q_psi (psi - psi_r)^2 + q_v (v - v_r)^2,  l_f = terminal_factor * l_x

Yaw is never wrapped inside the OCP; :meth:`MultiVehicleOcp.solve` shifts each reference's yaw by a
multiple of 2 pi to start within pi of the vehicle's yaw, so the quadratic yaw cost cannot reward
an extra loop (a 2 pi-periodic cost like 1 - cos does, and it made vehicles circle).

Constraints: z_0 = measured state (through the bounds of z_0); z_{k+1} = F(z_k, u_k) (RK4 bicycle, common.model); input box;
input rate |u_k - u_{k-1}| <= rate * dt (u_{k-1} is carried in z_k); for every coupled pair
(j, q) and k = 1..N_p: |p_j - p_q|^2 >= (d_safe + margin)^2 (margin a parameter of each solve); for the agent's own vehicle (slot 0)
and each obstacle slot m, k = 1..N_p-1: |p_0 - o_mk|^2 + s_mk >= (d_safe + margin)^2, s >= 0,
penalized linearly and quadratically (soft: an obstacle is a prediction, not a promise).

The committed variant's *tube OCP* (``tube=True``) differs: every vehicle keeps within a radius of its
tube's centre line (its committed plan) and avoids every obstacle as a hard constraint (no slacks: the
obstacles are plans that others committed to), the first period's inputs are fixed,
each pair and each (vehicle, obstacle) has its own margin, the distances hold from sample 2 on and also
halfway between the samples, and over its *window* (samples 2..``controller.committed_robust_steps``)
each vehicle of each pair also keeps the pair's distance from the other's tube centre: either may end up
on its committed plan instead of its new one. (These window constraints once took obstacle slots, each
for the whole horizon.) At the last sample each vehicle's front point, ``controller.committed_front_clearance_m``
ahead, keeps a given distance (``front_distances_m``) from where each other vehicle's tube centre and each
obstacle end: fixed points, so that the constraint holds a nose back from a standing vehicle.

Build once per (M, pairs, K) and reuse: :meth:`solve` only sets parameters and the warm start.
"""

from __future__ import annotations

import hashlib
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Any, NamedTuple

import casadi as ca
import numpy as np

from agent.solvers import SolverSource
from common.config import ControllerConfig
from common.model import INPUT_DIM, SPEED, STATE_DIM, STEER, YAW, VehicleModel

FAR_AWAY_M = 1.0e3  # where unused obstacle slots are parked
# the cost of one solver iteration per decision variable, relative to ipopt's (the modelled computation time
# of the in-process simulation, sim.compute_per_work_us): measured here on closed-loop problems (formation
# 4-12, crossing and swap 8, both controllers), ipopt 5.2 us and fatrop 1.8 us per variable and iteration,
# median relative error of the proportional fit 14 % (ipopt) and 4 % (fatrop)
RECENT_SOLVES = 8  # MultiVehicleOcp._run: results kept to be given again (the members of a cluster solved alike)
SOLVER_WORK_WEIGHT = {"ipopt": 1.0, "fatrop": 0.35}


def align_reference_yaw(references: np.ndarray, yaw0: np.ndarray) -> np.ndarray:
    """references (M, T, 4) with each vehicle's yaw shifted by 2 pi k to start within pi of yaw0 (M,)."""
    out = np.array(references, dtype=float)
    shift = 2 * np.pi * np.round((yaw0 - out[:, 0, 2]) / (2 * np.pi))
    out[:, :, 2] += shift[:, None]
    return out


def reference_guess(z0: np.ndarray, references: np.ndarray) -> np.ndarray:
    """Initial guess (M, T+1, 5) that follows the references (yaw aligned), steering zero."""
    m, t = references.shape[:2]
    guess = np.zeros((m, t + 1, STATE_DIM))
    guess[:, 0] = z0
    guess[:, 1:, :3] = align_reference_yaw(references, z0[:, YAW])[:, :, :3]
    guess[:, 1:, SPEED] = references[:, :, 3]
    return guess


class SolveRecord(NamedTuple):
    """One solve as a benchmark records it (``MultiVehicleOcp.solve_log``): its wall time, the solver's iterations,
    and the part of the time fatrop spent on its search directions (its own linear algebra: the Riccati recursion;
    NaN for Ipopt, whose statistics do not say)."""

    solve_time_s: float
    iterations: int
    search_direction_s: float


SolveLog = dict[int, list[SolveRecord]]  # vehicles of the problem -> every solve (benchmarks)


@dataclass(frozen=True)
class OcpResult:
    """Solution of one OCP solve.

    states: (M, N_p + 1, 5) predicted states, inputs in force included (u_k = states[:, k+1, 3:5]).
    success: the solver reported convergence. status: the solver's return status text. work: iterations
    x decision variables x the solver's :data:`SOLVER_WORK_WEIGHT` (what the modelled computation time counts).
    """

    states: np.ndarray
    success: bool
    status: str
    iterations: int
    solve_time_s: float
    cost: float
    work: float = 0.0


class BufferedSolver:
    """An NLP solver called on numpy memory through casadi's ``FunctionBuffer``: ``(x0, p, lbx, ubx) -> (x, f)``
    with the constraint bounds fixed, and no conversion to and from casadi's matrices (0.1-0.3 ms a solve of a
    4-vehicle OCP). Every input is given (a buffer's missing input is zero, not its default: the multipliers'
    guesses are zero by default too). ``stats()``: the last call's (the buffer has its own memory: the
    function's ``stats()`` is another call's)."""

    def __init__(self, solver: ca.Function, n_w: int, lbg: np.ndarray, ubg: np.ndarray):
        self._buf, self._eval = solver.buffer()
        self._x, self._f = np.zeros(n_w), np.zeros(1)
        self._bounds = [np.ascontiguousarray(b, dtype=float).ravel() for b in (lbg, ubg)]
        self._args: list[np.ndarray] = []
        self._buf.set_res(0, memoryview(self._x))
        self._buf.set_res(1, memoryview(self._f))
        for i, b in enumerate(self._bounds):
            self._buf.set_arg(4 + i, memoryview(b))

    def __call__(self, x0: np.ndarray, p: np.ndarray, lbx: np.ndarray, ubx: np.ndarray) -> tuple[np.ndarray, float]:
        self._args = [np.ascontiguousarray(a, dtype=float).ravel() for a in (x0, p, lbx, ubx)]  # alive while it runs
        for i, a in enumerate(self._args):
            self._buf.set_arg(i, memoryview(a))
        self._eval()
        return self._x.copy(), float(self._f[0])

    def stats(self) -> dict[str, Any]:
        return self._buf.stats()


class MultiVehicleOcp:
    """OCP over ``n_vehicles`` coupled vehicles; see the module docstring for the formulation."""

    def __init__(self, model: VehicleModel, cfg: ControllerConfig, n_vehicles: int,
                 pairs: list[tuple[int, int]] | None = None, n_obstacles: int = 0, solver: str | None = None,
                 tube: bool = False, source: SolverSource | None = None, descriptor: str | None = None):
        self.model = model
        # committed variant: every vehicle keeps within a tube around a given trajectory, and avoids every
        # obstacle (not only vehicle 0, as in the local OCP of the paper variant)
        self.tube = tube
        self.cfg = cfg
        self.m = n_vehicles
        self.np_ = cfg.horizon_steps
        # the samples 2..window at which a tube OCP's vehicles keep away from each other's committed plans
        self.window = min(cfg.committed_robust_steps, self.np_ - 1) if tube and n_vehicles > 1 else 0
        # how far ahead of a tube OCP's vehicle its front point is, which keeps a distance from the others at the end
        self.front_m = cfg.committed_front_clearance_m if tube else 0.0
        self.k_obs = n_obstacles if n_vehicles > 0 else 0
        # a slack per obstacle slot and stage (soft obstacles); a tube OCP's obstacles are hard, without slacks (fixed
        # at 0 as bounds they made fatrop's restoration run away)
        self.n_slack = 0 if tube else self.k_obs
        self.pairs = [(a, b) for a in range(n_vehicles) for b in range(a + 1, n_vehicles)] if pairs is None else list(pairs)
        choice = solver or cfg.solver
        if choice == "auto":
            # the committed variant's tube OCPs (at most committed_cluster_max or committed_component_max vehicles): fatrop;
            # others: fatrop up to solver_fatrop_max_vehicles, ipopt beyond (docs/controller.md item 7)
            choice = "fatrop" if tube or n_vehicles <= cfg.solver_fatrop_max_vehicles else "ipopt"
        self.solver_name = choice
        self.source = source or SolverSource("off")
        # ``descriptor``: the problem's name in the solver cache; a compiled solver found by it comes with the
        # bounds, so the expressions need not be built at all (agent/solvers.py)
        ready = self.source.by_descriptor(descriptor) if descriptor else None
        if ready is not None:
            self._solver, bounds = ready
            self._lbw, self._ubw, self._lbg, self._ubg = (bounds[k] for k in ("lbw", "ubw", "lbg", "ubg"))
            self.n_w = int(self._lbw.size)
        else:
            self._build()
            if descriptor:
                self.source.remember(descriptor, {"lbw": self._lbw, "ubw": self._ubw, "lbg": self._lbg, "ubg": self._ubg})
        self._index_maps()
        self.solve_log: list[SolveRecord] | None = None  # set to [] to record every solve (benchmarks)
        self._call: BufferedSolver | None = None  # the solver on numpy memory, made at the first solve
        self._recent: dict[bytes, OcpResult] = {}  # the last RECENT_SOLVES results by their problem's digest (_run)
        self.remember_solves = False  # keep them (set by a bank that several agents share: SolverBank.share)
        self.replayed_ns = 0  # the solve time of the results given again (_run)

    # -- construction -----------------------------------------------------------------------
    def _build(self) -> None:
        # long: one symbolic construction of the NLP in stage order (fatrop's structure detection needs
        # each stage's variables and constraints together); helpers would pass the growing w/g/lbw/ubw
        # lists and a dozen symbols back and forth without making it clearer
        m, n_p, k_obs, n_slack, cfg = self.m, self.np_, self.k_obs, self.n_slack, self.cfg
        f = self.model.casadi_step(cfg.dt_s)
        rate = self.model.input_rate_limit(cfg.dt_s)
        u_lo, u_hi = self.model.input_lower, self.model.input_upper

        p_z0 = ca.SX.sym("z0", STATE_DIM * m)
        p_ref = ca.SX.sym("ref", 4 * m * n_p)  # [k][j][x, y, yaw, v], k = 1..Np
        p_w = ca.SX.sym("w", m)
        p_obs = ca.SX.sym("obs", 2 * k_obs * n_p)  # [k][m][x, y], k = 1..Np
        d2 = ca.SX.sym("d_safe_sq")  # squared safety distance enforced in this solve
        p_tube = ca.SX.sym("tube", 2 * m * n_p if self.tube else 0)  # [k][j][x, y], k = 1..Np: the tubes' centre lines
        rho2 = ca.SX.sym("tube_radius_sq", 1 if self.tube else 0)
        # tube OCP: one squared distance per vehicle pair and per (vehicle, obstacle), each pair's own margin
        n_pair_d = len(self.pairs) if self.tube else 0
        pair_d2 = ca.SX.sym("pair_d_sq", n_pair_d)
        obs_d2 = ca.SX.sym("obs_d_sq", m * k_obs if self.tube else 0)
        # tube OCP: over the window, each vehicle also keeps each pair's distance to the other's tube centre (its
        # committed plan): either may end up on its committed plan instead of its new one
        win = self.window
        win_d2 = ca.SX.sym("window_d_sq", n_pair_d if win else 0)
        # tube OCP: at the plan's end (at rest) each vehicle's front point (``front_m`` ahead) keeps a distance from
        # where each other vehicle's committed plan ends (its tube centre's end) and from each obstacle's end
        front = self.front_m
        n_front = m * (m - 1 + k_obs) if front else 0
        front_d2 = ca.SX.sym("front_d_sq", n_front)  # [j][the other members in order, then the obstacles]
        params = ca.vertcat(p_z0, p_ref, p_w, p_obs, d2, p_tube, rho2, pair_d2, obs_d2, win_d2, front_d2)

        def ref(k: int, j: int) -> ca.SX:  # k in 1..Np
            base = ((k - 1) * m + j) * 4
            return p_ref[base:base + 4]

        def obs(k: int, o: int) -> ca.SX:
            base = ((k - 1) * k_obs + o) * 2
            return p_obs[base:base + 2]

        def tracking(z: ca.SX, r: ca.SX) -> ca.SX:
            return (cfg.position_weight * ((z[0] - r[0]) ** 2 + (z[1] - r[1]) ** 2)
                    + cfg.yaw_weight * (z[2] - r[2]) ** 2
                    + cfg.speed_weight * (z[SPEED] - r[3]) ** 2)

        w, lbw, ubw = [], [], []
        g, lbg, ubg, equality = [], [], [], []
        cost = 0
        zs = [ca.SX.sym(f"z{k}", STATE_DIM * m) for k in range(n_p + 1)]
        us = [ca.SX.sym(f"u{k}", INPUT_DIM * m) for k in range(n_p)]
        ss = [ca.SX.sym(f"s{k}", n_slack) for k in range(n_p)]

        def slack(k: int, o: int) -> ca.SX | float:  # obstacle o's slack at stage k (a tube OCP's obstacles are hard)
            return ss[k][o] if n_slack else 0.0

        def add_g(expr: ca.SX, lo: float, hi: float, eq: bool) -> None:
            g.append(expr)
            lbg.append(lo)
            ubg.append(hi)
            equality.append(eq)

        def centre(k: int, j: int) -> ca.SX:  # vehicle j's tube centre at sample k = 1..Np
            return p_tube[2 * ((k - 1) * m + j):2 * ((k - 1) * m + j) + 2]

        def window_constraints(k: int, points: list[ca.SX], other: Callable[[int], ca.SX]) -> None:
            """Within the window: each vehicle of each pair at least that pair's window distance from where the
            other's tube centre is (``other(j)``: at sample k, or halfway to the next)."""
            for e, (a, b) in enumerate(self.pairs):
                for x, y in ((a, b), (b, a)):
                    d = points[x] - other(y)
                    add_g(d[0] ** 2 + d[1] ** 2 - win_d2[e], 0.0, ca.inf, False)

        def path_constraints(k: int) -> None:
            z = zs[k]
            if k < n_p:
                for j in range(m):
                    du = us[k][INPUT_DIM * j:INPUT_DIM * (j + 1)] - z[STATE_DIM * j + SPEED:STATE_DIM * j + STEER + 1]
                    add_g(du[0], -rate[0], rate[0], False)
                    add_g(du[1], -rate[1], rate[1], False)
            # a tube OCP's first period is the committed plan's (``first_inputs``), already safe: its
            # distances are constrained from sample 2 on
            if k >= (2 if self.tube else 1):
                for e, (a, b) in enumerate(self.pairs):
                    dx = z[STATE_DIM * a] - z[STATE_DIM * b]
                    dy = z[STATE_DIM * a + 1] - z[STATE_DIM * b + 1]
                    add_g(dx * dx + dy * dy - (pair_d2[e] if self.tube else d2), 0.0, ca.inf, False)
            if k >= 1:
                if self.tube:
                    for j in range(m):
                        c = centre(k, j)
                        add_g(rho2[0] - (z[STATE_DIM * j] - c[0]) ** 2 - (z[STATE_DIM * j + 1] - c[1]) ** 2, 0.0, ca.inf,
                              False)
                if 2 <= k <= win:
                    window_constraints(k, [z[STATE_DIM * j:STATE_DIM * j + 2] for j in range(m)], lambda j: centre(k, j))
                if k < n_p and k >= (2 if self.tube else 1):
                    for j in (range(m) if self.tube else range(min(m, 1))):
                        for o in range(k_obs):
                            ob = obs(k, o)
                            need = obs_d2[j * k_obs + o] if self.tube else d2
                            add_g((z[STATE_DIM * j] - ob[0]) ** 2 + (z[STATE_DIM * j + 1] - ob[1]) ** 2 + slack(k, o) - need,
                                  0.0, ca.inf, False)

        def front_constraints(z: ca.SX) -> None:
            """Tube OCP, at the last sample (at rest): each vehicle's front point ``front_m`` ahead keeps its distance
            from where each other member's committed plan ends and from each obstacle's end (a forward-only vehicle
            that stops with its nose against another cannot drive on). The others' ends are fixed: the
            constraint holds one vehicle's nose back, not the others from passing in front of it."""
            for j in range(m):
                pos = z[STATE_DIM * j:STATE_DIM * j + 2]
                tip = pos + front * ca.vertcat(ca.cos(z[STATE_DIM * j + YAW]), ca.sin(z[STATE_DIM * j + YAW]))
                others = [centre(n_p, q) for q in range(m) if q != j] + [obs(n_p, o) for o in range(k_obs)]
                for e, there in enumerate(others):
                    d = tip - there
                    add_g(d[0] ** 2 + d[1] ** 2 - front_d2[j * (m - 1 + k_obs) + e], 0.0, ca.inf, False)

        def midpoint_constraints(k: int, z_next: ca.SX) -> None:
            """Tube OCP: the safety distance also halfway between samples k and k+1 (the straight line
            between them), written with the stage's own dynamics so that it stays a stage-k constraint."""
            if k == 0:
                return  # the first period is fixed (``first_inputs``)
            mid = [(zs[k][STATE_DIM * j:STATE_DIM * j + 2] + z_next[STATE_DIM * j:STATE_DIM * j + 2]) / 2 for j in range(m)]
            for e, (a, b) in enumerate(self.pairs):
                d = mid[a] - mid[b]
                add_g(d[0] ** 2 + d[1] ** 2 - pair_d2[e], 0.0, ca.inf, False)
            if k < win:
                window_constraints(k, mid, lambda j: (centre(k, j) + centre(k + 1, j)) / 2)
            if 1 <= k < n_p - 1:
                for j in range(m):
                    for o in range(k_obs):
                        d = mid[j] - (obs(k, o) + obs(k + 1, o)) / 2
                        add_g(d[0] ** 2 + d[1] ** 2 + slack(k, o) - obs_d2[j * k_obs + o], 0.0, ca.inf, False)

        for k in range(n_p + 1):
            w.append(zs[k])
            lbw += [-ca.inf] * (STATE_DIM * m)
            ubw += [ca.inf] * (STATE_DIM * m)
            if k < n_p:
                w.append(us[k])
                lbw += list(np.tile(u_lo, m))
                ubw += list(np.tile(u_hi, m))
                w.append(ss[k])
                lbw += [0.0] * n_slack
                ubw += [0.0 if k == 0 else ca.inf] * n_slack
            if k < n_p:  # fatrop's structure detection wants each stage's gap-closing constraints first
                z_next = ca.vertcat(*[f(zs[k][STATE_DIM * j:STATE_DIM * (j + 1)], us[k][INPUT_DIM * j:INPUT_DIM * (j + 1)])
                                      for j in range(m)])
                for e in range(STATE_DIM * m):
                    add_g(zs[k + 1][e] - z_next[e], 0.0, 0.0, True)
            path_constraints(k)
            if front and k == n_p:
                front_constraints(zs[k])
            if self.tube and k < n_p:
                midpoint_constraints(k, z_next)
            # cost terms of stage k
            for j in range(m):
                zj = zs[k][STATE_DIM * j:STATE_DIM * (j + 1)]
                if 1 <= k < n_p:
                    cost += p_w[j] * tracking(zj, ref(k, j))
                elif k == n_p:
                    cost += p_w[j] * cfg.terminal_factor * tracking(zj, ref(k, j))
                if k < n_p:
                    du = us[k][INPUT_DIM * j:INPUT_DIM * (j + 1)] - zj[SPEED:STEER + 1]
                    cost += p_w[j] * (cfg.speed_rate_weight * du[0] ** 2 + cfg.steering_rate_weight * du[1] ** 2)
            if k < n_p and n_slack:
                cost += cfg.obstacle_penalty * (ca.sum1(ss[k]) + ca.sumsqr(ss[k]))

        self._lbw, self._ubw = np.array(lbw, dtype=float), np.array(ubw, dtype=float)
        self._lbg, self._ubg = np.array(lbg, dtype=float), np.array(ubg, dtype=float)
        self.n_w = int(self._lbw.size)
        nlp = {"x": ca.vertcat(*w), "p": params, "f": cost, "g": ca.vertcat(*g)}
        if self.solver_name == "fatrop":
            opts = {"structure_detection": "auto", "equality": equality, "expand": True, "print_time": False,
                    "fatrop": {"print_level": 0, "mu_init": cfg.solver_mu_init, "bound_push": cfg.solver_bound_push,
                               "max_iter": cfg.solver_max_iter,
                               "tol": cfg.solver_tolerance}}
            self._solver = self.source.nlpsol("local_ocp", "fatrop", nlp, opts)
        elif self.solver_name == "ipopt":
            opts = {"expand": True, "print_time": False,
                    "ipopt": {"print_level": 0, "sb": "yes", "max_iter": cfg.solver_max_iter, "mu_init": cfg.solver_mu_init,
                              "bound_push": cfg.solver_bound_push, "bound_frac": cfg.solver_bound_push,
                              "tol": cfg.solver_tolerance, "acceptable_tol": cfg.solver_acceptable_tolerance}}
            self._solver = self.source.nlpsol("local_ocp", "ipopt", nlp, opts)
        else:
            raise ValueError(f"unknown solver {self.solver_name!r}")

    def _index_maps(self) -> None:
        """Where each state, input and slack sits in the stage-ordered decision vector."""
        m, n_p, n_slack = self.m, self.np_, self.n_slack
        stage = STATE_DIM * m + INPUT_DIM * m + n_slack
        self._z_index = np.array([[k * stage + STATE_DIM * j + e for e in range(STATE_DIM)] for k in range(n_p + 1)
                                  for j in range(m)]).reshape(n_p + 1, m, STATE_DIM)
        self._u_index = np.array([[k * stage + STATE_DIM * m + INPUT_DIM * j + e for e in range(INPUT_DIM)]
                                  for k in range(n_p) for j in range(m)]).reshape(n_p, m, INPUT_DIM)
        self._s_index = np.array([[k * stage + (STATE_DIM + INPUT_DIM) * m + o for o in range(n_slack)]
                                  for k in range(n_p)], dtype=int).reshape(n_p, n_slack)

    def _margin_parameters(self, margin_m: float | None, pair_margins_m: np.ndarray | None,
                           obstacle_margins_m: np.ndarray | None, window_margins_m: np.ndarray | None,
                           tube_given: bool) -> list[np.ndarray]:
        if not self.tube:
            return []
        base = self.cfg.safety_margin_m if margin_m is None else margin_m
        pairs = np.full(len(self.pairs), base) if pair_margins_m is None else np.asarray(pair_margins_m, float)
        window = pairs if window_margins_m is None else np.asarray(window_margins_m, float)
        obs = np.full((self.m, self.k_obs), base) if obstacle_margins_m is None else \
            np.asarray(obstacle_margins_m, float).reshape(self.m, -1)
        padded = np.full((self.m, self.k_obs), base)
        padded[:, :min(obs.shape[1], self.k_obs)] = obs[:, :self.k_obs]
        d = self.cfg.safety_distance_m
        if not self.window:
            return [(d + pairs) ** 2, ((d + padded) ** 2).ravel(), np.zeros(0)]
        # no tube given: no committed plans to keep away from
        return [(d + pairs) ** 2, ((d + padded) ** 2).ravel(), (d + window) ** 2 if tube_given else np.zeros(len(self.pairs))]

    def _front_parameters(self, distances_m: np.ndarray | None) -> list[np.ndarray]:
        if not self.front_m:
            return []
        n = self.m * (self.m - 1 + self.k_obs)
        d = np.zeros(n) if distances_m is None else np.asarray(distances_m, float).ravel()
        if d.size != n:
            raise ValueError(f"front_distances_m has {d.size} entries; this OCP takes {n}")
        return [d ** 2]

    def _tube_parameters(self, z0: np.ndarray, tube: tuple[np.ndarray, float] | None) -> list[np.ndarray]:
        if not self.tube:
            if tube is not None:
                raise ValueError("a tube was given to an OCP built without one (tube=True)")
            return []
        if tube is None:  # no tube: a radius that never binds
            return [np.tile(z0[:, :2], (self.np_, 1)).ravel(), [FAR_AWAY_M ** 2]]
        centres, radius = tube
        centres = np.asarray(centres, dtype=float).reshape(self.m, self.np_, 2)
        return [np.transpose(centres, (1, 0, 2)).ravel(), [float(radius) ** 2]]

    def _bounds(self, z0: np.ndarray, hard: int, stop_at_end: bool,
                first_inputs: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
        """This solve's variable bounds: the initial state, hard obstacles, standstill at the end, the first inputs."""
        lbw, ubw = self._lbw.copy(), self._ubw.copy()
        m, n_p = self.m, self.np_
        lbw[self._z_index[0]] = z0  # the initial state is fixed through its bounds
        ubw[self._z_index[0]] = z0
        if hard:
            ubw[self._s_index[:, :min(hard, self.n_slack)]] = 0.0
        if stop_at_end:
            lbw[self._z_index[n_p, :, SPEED]] = 0.0
            ubw[self._z_index[n_p, :, SPEED]] = 0.0
        if self.tube and first_inputs is None:
            raise ValueError("a tube OCP needs first_inputs: its first period is the committed plan's")
        if first_inputs is not None:
            fixed = np.asarray(first_inputs, dtype=float).reshape(m, INPUT_DIM)
            lbw[self._u_index[0]] = fixed
            ubw[self._u_index[0]] = fixed
        return lbw, ubw

    # -- solving ----------------------------------------------------------------------------
    def solve(self, z0: np.ndarray, references: np.ndarray, weights: np.ndarray,
              obstacles: np.ndarray | None = None, warm_states: np.ndarray | None = None,
              margin_m: float | None = None, hard: int = 0, tube: tuple[np.ndarray, float] | None = None,
              stop_at_end: bool = False, pair_margins_m: np.ndarray | None = None,
              obstacle_margins_m: np.ndarray | None = None, first_inputs: np.ndarray | None = None,
              window_margins_m: np.ndarray | None = None, front_distances_m: np.ndarray | None = None) -> OcpResult:
        """Solve for M vehicles.

        z0: (M, 5) initial states; references: (M, N_p, 4) [x, y, yaw, v] for k = 1..N_p;
        weights: (M,) cost weights; obstacles: (K', N_p, 2) predicted positions of up to K
        obstacles for k = 1..N_p (missing slots are parked far away); warm_states: (M, N_p+1, 5)
        initial guess (inputs read from its columns 3:5), default: along the references;
        margin_m: added to the safety distance in this solve (default: config safety_margin_m);
        hard: the first ``hard`` obstacles are hard constraints in this solve (their slacks are
        bounded to 0: plans that others committed to, not predictions; a tube OCP's always are); tube: (centres (M, N_p, 2) for
        k = 1..N_p, radius [m]): every vehicle keeps within the radius of its centre at every k (a tube
        OCP only, which also makes every vehicle avoid the obstacles; none given: no tube); stop_at_end: every vehicle stands still at k = N_p;
        pair_margins_m (pairs,), obstacle_margins_m (M, K): a tube OCP's margin per vehicle pair and per
        (vehicle, obstacle slot), default margin_m; first_inputs (M, 2): the inputs of the first period are
        fixed to these (the committed variant: the period already under way follows the committed plan);
        window_margins_m (pairs,): a tube OCP's margin per vehicle pair over its window (samples 2..``window``, and
        halfway between them), where each vehicle also keeps away from the other's tube centre (its committed plan),
        default pair_margins_m; front_distances_m (M, M - 1 + K): a tube OCP's distances at the last sample from each
        vehicle's front point to the end of each other's tube centre (in order) and of each obstacle, default 0."""
        m, n_p = self.m, self.np_
        z0 = np.asarray(z0, dtype=float).reshape(m, STATE_DIM)
        references = align_reference_yaw(references, z0[:, YAW])
        obs = np.full((self.k_obs, n_p, 2), FAR_AWAY_M)
        if obstacles is not None and self.k_obs:
            k = min(len(obstacles), self.k_obs)
            obs[:k] = obstacles[:k]
        p = np.concatenate([z0.ravel(), np.transpose(references, (1, 0, 2)).ravel(), np.asarray(weights, float),
                            np.transpose(obs, (1, 0, 2)).ravel(),
                            [(self.cfg.safety_distance_m + (self.cfg.safety_margin_m if margin_m is None else margin_m)) ** 2],
                            *self._tube_parameters(z0, tube),
                            *self._margin_parameters(margin_m, pair_margins_m, obstacle_margins_m, window_margins_m,
                                                    tube is not None),
                            *self._front_parameters(front_distances_m)])
        if warm_states is None:
            warm_states = reference_guess(z0, references)
        x0 = np.zeros(self.n_w)
        x0[self._z_index] = np.transpose(warm_states, (1, 0, 2))
        x0[self._z_index[0]] = z0
        x0[self._u_index] = np.transpose(warm_states[:, 1:, SPEED:STEER + 1], (1, 0, 2))
        lbw, ubw = self._bounds(z0, hard, stop_at_end, first_inputs)
        x0 = np.minimum(np.maximum(x0, lbw), ubw)  # np.clip's call costs ten times as much
        return self._run(z0, x0, p, lbw, ubw)

    def _run(self, z0: np.ndarray, x0: np.ndarray, p: np.ndarray, lbw: np.ndarray, ubw: np.ndarray) -> OcpResult:
        """Solve the NLP given by (x0, p, lbw, ubw), or give the result of the same NLP solved just before: a solver
        is deterministic, so every agent that sets up the same problem gets the same result, and agents that share
        this object (in one process) need not solve it again (``replayed_ns``: the solve time such repeats stand
        for; :meth:`agent.protocol.SolverBank.work_clock_ns` charges it). Only where ``remember_solves``: an agent process
        that has this object to itself never sets up the same problem twice."""
        key = hashlib.blake2b(b"".join(np.ascontiguousarray(a, dtype=float).tobytes() for a in (x0, p, lbw, ubw)),
                              digest_size=16).digest() if self.remember_solves else None
        kept = self._recent.get(key) if key is not None else None
        if kept is not None:
            self.replayed_ns += int(kept.solve_time_s * 1e9)
            return replace(kept, states=kept.states.copy())
        if self._call is None:
            self._call = BufferedSolver(self._solver, self.n_w, self._lbg, self._ubg)
        t0 = time.perf_counter()
        xs, cost = self._call(x0, p, lbw, ubw)
        dt = time.perf_counter() - t0
        stats = self._call.stats()
        if self.solve_log is not None:
            self.solve_log.append(SolveRecord(dt, int(stats.get("iter_count", -1)),
                                              float(stats.get("fatrop", {}).get("compute_sd_time", np.nan))))
        states = np.transpose(xs[self._z_index], (1, 0, 2)).copy()
        states[:, 0, :] = z0
        result = OcpResult(states=states, success=bool(stats.get("success", False)),
                           status=str(stats.get("return_status", "")), iterations=int(stats.get("iter_count", -1)),
                           solve_time_s=dt, cost=cost,
                           work=max(int(stats.get("iter_count", 0)), 1) * self.n_w * SOLVER_WORK_WEIGHT[self.solver_name])
        if key is not None:
            self._recent[key] = replace(result, states=states.copy())
            while len(self._recent) > RECENT_SOLVES:
                del self._recent[next(iter(self._recent))]
        return result
