"""The plant: every vehicle of the lab, integrated in fine sub-steps, following its latest command.

A vehicle follows the input sequence of its latest valid :class:`Command` (input k holds from
``start_time_ns + k dt_ns``), as the CPM Lab vehicle follows a timed trajectory. A command that
arrives after its first period (``start_time_ns + dt_ns``) is late and refused: the vehicle goes
on with the command it follows, so it is always on one whole plan, never on a mix of two. When no valid
command has arrived for ``command_timeout_s`` (or the sequence ran out), it brakes to a stop at the
acceleration limit with the steering held (the committed variant's config requires a timeout of at least
the plans' length: they end at rest, and everyone keeps to them).

A vehicle whose agent is gone (:meth:`Plant.lose`, the lab's reaction to a dead agent) takes no command from
then on and follows the one it follows to its end, whatever the timeout: that plan was agreed with and
checked against every other vehicle's, and it ends at rest (every committed plan does), so every other
vehicle meets the vehicle exactly where the plans they keep to were made for. (Stopping it sooner is not
safe: a follower planned against that plan, and kept near its own plan by its tube, ran into a dead
vehicle that braked, docs/reliability.md.) A lost vehicle with no valid command brakes at
``stop_deceleration_mps2`` with the steering held (:meth:`VehicleModel.emergency_braking`, which every agent
uses to predict it).
Two plants (``lab.plant``): :class:`Plant` is the controller's own model (the kinematic bicycle, the speed
and steering of the command at once: the paper's setting), :class:`CpmPlant` the CPM Lab's µCar
(:mod:`lab_sim.cpm`: identified dynamics, actuator delay, a 50 Hz mid-level controller that tracks the
command's trajectory, localization noise and latency). :func:`make_plant` builds the configured one.
Pure: time is passed in, nothing is read or written.
"""

from __future__ import annotations

import numpy as np

from common.config import Config
from common.messages import Command
from common.model import SPEED, STEER, VehicleModel, brake_speed
from lab_sim.cpm import COMPENSATION_TICKS, CpmVehicles, Localization


class Plant:
    """N vehicles with states (N, 5) [x, y, yaw, speed, steering]."""

    def __init__(self, model: VehicleModel, starts: np.ndarray, substep_s: float, command_timeout_s: float,
                 stop_deceleration_mps2: float | None = None):
        self.model = model
        self.states = np.zeros((len(starts), 5))
        self.states[:, :3] = np.asarray(starts, dtype=float)[:, :3]
        self.substep_s = substep_s
        self.timeout_ns = int(round(command_timeout_s * 1e9))
        self.commands: list[Command | None] = [None] * len(starts)
        self.received_ns = np.full(len(starts), -1, dtype=np.int64)
        self.stopped = np.zeros(len(starts), dtype=bool)
        self.lost = np.zeros(len(starts), dtype=bool)
        self.t_ns = 0  # integrated up to here
        self.stop_decel = stop_deceleration_mps2 or model.params.max_acceleration_mps2

    def lose(self, j: int) -> None:
        """Vehicle j's agent is gone: it takes no command from now on, and follows the one it follows (if that is
        still valid at the plant's time) to its end."""
        if self._period(j, self.t_ns) is None:  # (before it counts as lost: the timeout applies to this check)
            self.commands[j] = None
        self.lost[j] = True

    def release(self, j: int) -> None:
        """Vehicle j takes commands again (its agent is back); it goes on with what it was doing until one
        arrives (the command timeout applies again, counted from now: the plan it drives stays the one everyone
        knows it on until the next state list)."""
        self.lost[j] = False
        if self.commands[j] is not None:
            self.received_ns[j] = self.t_ns

    @property
    def n(self) -> int:
        return len(self.states)

    pose_age_ns = 0  # how old the poses of :meth:`measured` are

    def take_tracking(self) -> np.ndarray:
        """(N,) each vehicle's largest distance from its command's trajectory since the last call: here 0 (the
        vehicle is the trajectory)."""
        return np.zeros(self.n)

    def measured(self) -> np.ndarray:
        """(N, 5) the state list the lab sends now: here the exact states."""
        return self.states.copy()

    def apply(self, command: Command, now_ns: int) -> bool:
        """Accept a command for its vehicle at simulation time now_ns; returns False if rejected."""
        j = command.vehicle_id
        if not 0 <= j < self.n or self.lost[j] or command.inputs.ndim != 2 or command.inputs.shape[1] != 2 or command.dt_ns <= 0:
            return False
        old = self.commands[j]
        if old is not None and command.step <= old.step:
            return False  # a copy (lab.wifi_copies), or a late command of an older step: the one in force stays
        if now_ns > command.start_time_ns + command.dt_ns:
            return False  # after its first period: the vehicle stays on the plan it follows
        self.commands[j] = command
        self.received_ns[j] = now_ns
        return True

    def _period(self, j: int, t_ns: int) -> int | None:
        """The period of its command that vehicle j is in at t_ns, or None if it follows no command then (none
        yet, timed out, run out; a lost vehicle's command never times out)."""
        cmd = self.commands[j]
        if cmd is None or (not self.lost[j] and t_ns - self.received_ns[j] > self.timeout_ns):
            return None
        k = int((t_ns - cmd.start_time_ns) // cmd.dt_ns)
        return k if 0 <= k < len(cmd.inputs) else None

    def following(self, t_ns: int) -> np.ndarray:
        """(N,) int64: the step of the command each vehicle follows at t_ns (-1: none, it brakes by itself)."""
        return np.array([-1 if self._period(j, t_ns) is None else cmd.step  # type: ignore[union-attr]
                         for j, cmd in enumerate(self.commands)], dtype=np.int64)

    def _inputs(self, t_ns: int) -> np.ndarray:
        u = np.empty((self.n, 2))
        lo, hi = self.model.input_lower, self.model.input_upper
        for j, cmd in enumerate(self.commands):
            k = self._period(j, t_ns)
            if k is not None:
                u[j] = np.clip(cmd.inputs[k], lo, hi)  # type: ignore[union-attr]
                self.stopped[j] = False
            else:  # no valid command: brake to a stop
                v = self.states[j, SPEED]
                decel = self.stop_decel if self.lost[j] else self.model.params.max_acceleration_mps2
                dv = decel * self.substep_s
                u[j] = (brake_speed(v, dv), self.states[j, STEER])
                self.stopped[j] = True
        return u

    def advance(self, t_ns: int, duration_ns: int) -> list[np.ndarray]:
        """Integrate from t_ns over duration_ns; returns the states (N, 5) after each sub-step."""
        h_ns = int(round(self.substep_s * 1e9))
        out = []
        t = t_ns
        while t < t_ns + duration_ns:
            u = self._inputs(t)
            poses = self.model.rk4_pose(self.states[:, :3].T, u.T, self.substep_s).T
            self.states = np.column_stack([poses, u])
            t += h_ns
            out.append(self.states.copy())
        self.t_ns = t
        return out


class CpmPlant(Plant):
    """The CPM Lab's vehicles (:mod:`lab_sim.cpm`), with the command bookkeeping of :class:`Plant`.

    A vehicle's mid-level controller tracks the trajectory of the command it follows (the plan's first state
    and its inputs, integrated with the controller's model at the sub-step: where the agent expects the
    vehicle), once per sub-step (50 Hz at the default 10 sub-steps of 0.2 s). With no valid command it brakes
    as :class:`Plant` does. ``states`` are the true states (the log's ground truth: the physical speed, and
    the bicycle steering angle with the servo's curvature); :meth:`measured` is what the state list carries:
    the pose the positioning measured ``latency_s`` earlier with its noise, and the speed and steering of the
    trajectory the vehicle follows (the inputs in force of the controller's model; the physical speed if it
    follows none).
    """

    def __init__(self, model: VehicleModel, starts: np.ndarray, substep_s: float, command_timeout_s: float,
                 stop_deceleration_mps2: float | None = None, *, seed: int = 0, noise_m: float = 0.0,
                 noise_rad: float = 0.0, latency_s: float = 0.0):
        super().__init__(model, starts, substep_s, command_timeout_s, stop_deceleration_mps2)
        p = model.params
        self.cars = CpmVehicles(self.states[:, :3], substep_s, p.wheelbase_m, p.rear_axle_to_cg_m, p.min_speed_mps)
        self.sensing = Localization((seed, 1), noise_m, noise_rad)  # the vehicles' own, for their controllers
        self.positioning = Localization((seed, 2), noise_m, noise_rad)  # the state list's
        self.latency_ticks = latency_s / substep_s
        self.pose_age_ns = int(round(latency_s * 1e9))
        self.h_ns = int(round(substep_s * 1e9))
        self.references: list[np.ndarray | None] = [None] * self.n  # each command's trajectory at the sub-steps
        self._tables: list[np.ndarray | None] = [None] * self.n  # ... and what the mid-level controller needs of it
        self._history = [self.states.copy()]  # true states of the last sub-steps, newest last
        self._in_force = np.zeros((self.n, 2))
        self._tracking = np.zeros(self.n)

    def apply(self, command: Command, now_ns: int) -> bool:
        if not super().apply(command, now_ns):
            return False
        j = command.vehicle_id
        self.references[j] = fine = self._fine(command, self.states[j])
        self._tables[j] = self._table(fine)
        return True

    def _fine(self, command: Command, state: np.ndarray) -> np.ndarray:
        """(T K + 1, 5) a command's trajectory at the sub-steps: from each sample of its plan (the rollout of its
        inputs from the vehicle's state if it has none), its input held for 1 .. K sub-steps (one Runge-Kutta
        step each, all at once)."""
        inputs = np.clip(command.inputs, self.model.input_lower, self.model.input_upper)
        dt = command.dt_ns * 1e-9
        plan = command.plan if command.plan.shape == (len(inputs) + 1, 5) else self.model.rollout(state, inputs, dt)
        k = max(int(round(command.dt_ns / self.h_ns)), 1)
        tau = np.tile(np.arange(1, k + 1) * (dt / k), len(inputs))  # (T K,)
        u = np.repeat(inputs, k, axis=0)  # (T K, 2)
        poses = self.model.rk4_pose(np.repeat(plan[:-1, :3], k, axis=0).T, u.T, tau)
        return np.vstack([plan[:1], np.column_stack([poses.T, u])])

    def _table(self, fine: np.ndarray) -> np.ndarray:
        """(L, 8) per sub-step i of a reference: the reference COMPENSATION_TICKS later (where the controller aims:
        x, y, direction of motion, speed and acceleration smoothed over the next 0.1 s, path curvature), and the
        input in force over (i, i + 1) (the state list's speed and steering)."""
        p, h, c = self.model.params, self.substep_s, COMPENSATION_TICKS
        last = len(fine) - 1
        ahead = np.minimum(np.arange(len(fine)) + c, last)
        applied = fine[np.minimum(np.arange(len(fine)) + 1, last), SPEED:STEER + 1]  # the input over (i, i + 1)
        width = max(int(round(0.1 / h)), 1)
        speed = np.concatenate([fine[1:, SPEED], np.full(width + 1, fine[-1, SPEED])])
        mean = np.convolve(speed, np.ones(width) / width, mode="valid")  # mean[i]: over the inputs after sample i
        beta = np.arctan(p.rear_axle_to_cg_m / p.wheelbase_m * np.tan(applied[:, 1]))
        table = np.empty((len(fine), 8))
        table[:, 0:2] = fine[ahead, :2]
        table[:, 2] = fine[ahead, 2] + beta[ahead]
        table[:, 3] = mean[ahead]
        table[:, 4] = (mean[ahead + 1] - mean[ahead]) / h
        table[:, 5] = np.cos(beta[ahead]) * np.tan(applied[ahead, 1]) / p.wheelbase_m
        table[:, 6:8] = applied
        return table

    def measured(self) -> np.ndarray:
        lag = min(self.latency_ticks, len(self._history) - 1)
        newer, frac = int(np.floor(lag)), lag - np.floor(lag)
        a = self._history[-1 - newer]
        b = self._history[-1 - min(newer + 1, len(self._history) - 1)]
        out = a.copy()
        out[:, :3] = (1 - frac) * a[:, :3] + frac * b[:, :3]
        out[:, :3] = self.positioning.noisy(out[:, :3])
        out[:, SPEED:STEER + 1] = self._in_force
        return out

    def _tick(self, t_ns: int) -> None:
        """One mid-level controller tick at t_ns for every vehicle, then one sub-step of the dynamics."""
        rows = np.zeros((self.n, 8))
        braking = np.zeros(self.n, dtype=bool)
        steering = self.states[:, STEER]
        rows[:, 6], rows[:, 7] = self.cars.s[3], steering  # no trajectory: the measured speed, the steering held
        target = np.full((self.n, 2), np.nan)  # where each follower's command puts it after the tick
        for j, cmd in enumerate(self.commands):
            table, fine = self._tables[j], self.references[j]
            if table is None or fine is None or self._period(j, t_ns) is None:
                braking[j] = True
                continue
            i = int((t_ns - cmd.start_time_ns) // self.h_ns)  # type: ignore[union-attr]
            rows[j] = table[min(i, len(table) - 1)]
            target[j] = fine[min(i + 1, len(fine) - 1), :2]
        self.stopped[:] = braking
        decel = np.where(self.lost, self.stop_decel, self.model.params.max_acceleration_mps2)
        measured = self.cars.s.copy()
        measured[:3] = self.sensing.noisy(measured[:3].T).T
        self.cars.control(measured, rows[:, 0:3].T, rows[:, 3], rows[:, 4], rows[:, 5], braking, decel)
        self.cars.advance()
        self._in_force = rows[:, 6:8]
        self.states = np.column_stack([self.cars.s.T, self.cars.steering_equivalent()])
        off = np.hypot(*(self.states[:, :2] - target).T)
        self._tracking = np.fmax(self._tracking, np.where(braking, 0.0, off))

    def take_tracking(self) -> np.ndarray:
        out, self._tracking = self._tracking, np.zeros(self.n)
        return out

    def advance(self, t_ns: int, duration_ns: int) -> list[np.ndarray]:
        out = []
        t = t_ns
        keep = int(np.ceil(self.latency_ticks)) + 2
        while t < t_ns + duration_ns:
            self._tick(t)
            t += self.h_ns
            out.append(self.states.copy())
            self._history = [*self._history[-keep:], self.states.copy()]
        self.t_ns = t
        return out


def make_plant(cfg: Config, starts: np.ndarray) -> Plant:
    """The plant ``cfg.lab.plant`` names, with the run's settings."""
    model = VehicleModel(cfg.vehicle)
    substep = cfg.controller.dt_s / cfg.sim.plant_substeps
    if cfg.lab.plant == "ideal":
        return Plant(model, starts, substep, cfg.sim.command_timeout_s, cfg.sim.stop_deceleration_mps2)
    lab = cfg.lab
    return CpmPlant(model, starts, substep, cfg.sim.command_timeout_s, cfg.sim.stop_deceleration_mps2,
                    seed=lab.localization_seed, noise_m=lab.localization_noise_m, noise_rad=lab.localization_noise_rad,
                    latency_s=lab.localization_latency_ms / 1e3)
