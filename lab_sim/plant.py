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
Pure: time is passed in, nothing is read or written.
"""

from __future__ import annotations

import numpy as np

from common.messages import Command
from common.model import SPEED, STEER, VehicleModel, brake_speed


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
        if self.following(self.t_ns)[j] < 0:  # (before it counts as lost: the timeout applies to this check)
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

    def apply(self, command: Command, now_ns: int) -> bool:
        """Accept a command for its vehicle at simulation time now_ns; returns False if rejected."""
        j = command.vehicle_id
        if not 0 <= j < self.n or self.lost[j] or command.inputs.ndim != 2 or command.inputs.shape[1] != 2 or command.dt_ns <= 0:
            return False
        old = self.commands[j]
        if old is not None and command.step < old.step:
            return False  # late command of an older step: the newer one stays
        if now_ns > command.start_time_ns + command.dt_ns:
            return False  # after its first period: the vehicle stays on the plan it follows
        self.commands[j] = command
        self.received_ns[j] = now_ns
        return True

    def _current(self, j: int, t_ns: int) -> bool:
        """Vehicle j has a command that has not timed out at t_ns (a lost vehicle's never does)."""
        return self.commands[j] is not None and (bool(self.lost[j]) or t_ns - self.received_ns[j] <= self.timeout_ns)

    def following(self, t_ns: int) -> np.ndarray:
        """(N,) int64: the step of the command each vehicle follows at t_ns (-1: none, it brakes by itself)."""
        out = np.full(self.n, -1, dtype=np.int64)
        for j, cmd in enumerate(self.commands):
            if cmd is not None and self._current(j, t_ns) and 0 <= (t_ns - cmd.start_time_ns) // cmd.dt_ns < len(cmd.inputs):
                out[j] = cmd.step
        return out

    def _inputs(self, t_ns: int) -> np.ndarray:
        u = np.empty((self.n, 2))
        lo, hi = self.model.input_lower, self.model.input_upper
        for j, cmd in enumerate(self.commands):
            k = -1
            if cmd is not None and self._current(j, t_ns):
                k = int((t_ns - cmd.start_time_ns) // cmd.dt_ns)
            if cmd is not None and 0 <= k < len(cmd.inputs):
                u[j] = np.clip(cmd.inputs[k], lo, hi)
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
