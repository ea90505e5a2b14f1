"""The CPM Lab's µCar as the lab emulates it: identified dynamics, actuator delay, mid-level controller, localization.

Pure numpy, vectorized over the vehicles; nothing is read or written. Used by :class:`lab_sim.plant.CpmPlant`.

**Dynamics** (cpm_lab ``mid_level_controller/src/VehicleModel.cxx``, parameters ``p1..p10`` from
``SimulationVehicle.hpp`` / ``MpcController.hpp``, battery at 7.8 V as in ``SimulationVehicle.cxx``)::

    delta  = servo + p9                       servo, throttle f in [-1, 1]
    x'     = p1 v (1 + p2 delta^2) cos(yaw + p3 delta + p10)
    y'     = p1 v (1 + p2 delta^2) sin(yaw + p3 delta + p10)
    yaw'   = p4 v delta
    v'     = p5 v + (p6 + p7 U) sign(f) |f|^p8

So the speed follows the throttle with a first-order lag of -1/p5 = 0.46 s, the path curvature is
``p4 delta / (p1 (1 + p2 delta^2))`` (turning radius 0.232 m at full lock left, 0.252 m right: the
servo offset p9 makes the steering asymmetric), the ground speed drops by ``p2 delta^2`` (15 % at full
lock), and the slip angle is ``p3 delta + p10`` (0.19 rad at full lock left). The inputs take effect
``INPUT_DELAY = 4`` ticks of the 50 Hz vehicle loop late (``SimulationVehicle.hpp``).

**Mid-level controller**: the vehicle tracks the commanded *trajectory* (the command's plan, at the
50 Hz tick), not its inputs: it predicts its own state ``MPC_DELAY_COMPENSATION_STEPS = 3`` ticks ahead
with the identified model and its last outputs (as ``MpcController.cxx``), and computes throttle and
servo for the reference there: the identified model inverted (feed-forward of the reference's speed,
acceleration and curvature) plus feedback on the along-track, cross-track and heading errors. (The lab
vehicle solves a small gradient-descent MPC on the same model; this tracker is a simpler law with the same
inputs, outputs, model knowledge and delay compensation.)

**Localization**: the indoor positioning system's error as ``SimulationIPS.cxx`` draws it (uniform,
+-2 mm in x and y, +-0.01 rad in yaw: the defaults of ``lab.localization_noise_m`` / ``_rad``), and a latency: a state list carries the pose measured that long
before the step starts.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# identified parameters p1..p10 (cpm_lab mid_level_controller/src/SimulationVehicle.hpp, dynamics_parameters)
PARAMETERS = (1.004582, -0.142938, 0.195236, 3.560576, -2.190728, -9.726828, 2.515565, 1.321199, 0.032208, -0.012863)
BATTERY_V = 7.8  # SimulationVehicle.cxx: the simulated battery voltage
INPUT_DELAY_TICKS = 4  # SimulationVehicle.hpp: INPUT_DELAY
COMPENSATION_TICKS = 3  # MpcController.hpp: MPC_DELAY_COMPENSATION_STEPS

X, Y, YAW, V = range(4)


@dataclass(frozen=True)
class CpmDynamics:
    """The identified µCar model, vectorized: state (4, M) [x, y, yaw, v], throttle and servo (M,)."""

    p: tuple[float, ...] = PARAMETERS
    battery_v: float = BATTERY_V

    @property
    def drive_gain(self) -> float:
        """(p6 + p7 U): the acceleration at full throttle from rest [m/s^2]."""
        return self.p[5] + self.p[6] * self.battery_v

    def delta(self, servo: np.ndarray) -> np.ndarray:
        return np.asarray(servo) + self.p[8]

    def slip(self, servo: np.ndarray) -> np.ndarray:
        """Angle between the direction of motion and the yaw [rad]."""
        return self.p[2] * self.delta(servo) + self.p[9]

    def curvature(self, servo: np.ndarray) -> np.ndarray:
        """Path curvature [1/m] at a servo position."""
        d = self.delta(servo)
        return self.p[3] * d / (self.p[0] * (1 + self.p[1] * d * d))

    def servo_for_curvature(self, kappa: np.ndarray) -> np.ndarray:
        """The servo position whose path curvature is kappa (the small root of the quadratic), unclipped."""
        p1, p2, p4 = self.p[0], self.p[1], self.p[3]
        kappa = np.asarray(kappa, dtype=float)
        disc = np.maximum(p4 * p4 - 4 * p1 * p1 * p2 * kappa * kappa, 0.0)
        return 2 * p1 * kappa / (p4 + np.sqrt(disc)) - self.p[8]

    def throttle_for_acceleration(self, accel: np.ndarray, v: np.ndarray) -> np.ndarray:
        """The throttle that gives acceleration accel [m/s^2] at speed v, clipped to [-1, 1]."""
        drive = (np.asarray(accel) - self.p[4] * np.asarray(v)) / self.drive_gain
        return np.clip(np.sign(drive) * np.abs(drive) ** (1.0 / self.p[7]), -1.0, 1.0)

    def rhs(self, s: np.ndarray, throttle: np.ndarray, servo: np.ndarray) -> np.ndarray:
        p = self.p
        d = self.delta(servo)
        ground = p[0] * s[V] * (1 + p[1] * d * d)
        heading = s[YAW] + p[2] * d + p[9]
        accel = p[4] * s[V] + self.drive_gain * np.sign(throttle) * np.abs(throttle) ** p[7]
        return np.array([ground * np.cos(heading), ground * np.sin(heading), p[3] * s[V] * d, accel])

    def step(self, s: np.ndarray, throttle: np.ndarray, servo: np.ndarray, h: float) -> np.ndarray:
        """One classical Runge-Kutta step of length h [s], inputs held."""
        k1 = self.rhs(s, throttle, servo)
        k2 = self.rhs(s + h / 2 * k1, throttle, servo)
        k3 = self.rhs(s + h / 2 * k2, throttle, servo)
        k4 = self.rhs(s + h * k3, throttle, servo)
        return s + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)


@dataclass(frozen=True)
class TrackerGains:
    """Feedback gains of the mid-level controller (spatial for the steering, temporal for the speed)."""

    lateral_per_m2: float = 16.0  # curvature per metre of cross-track error
    heading_per_m: float = 8.0  # curvature per radian of heading error
    position_per_s: float = 4.0  # speed per metre of along-track error [1/s]
    speed_per_s: float = 12.0  # acceleration per m/s of speed error [1/s]


class CpmVehicles:
    """M µCars: true states (M, 4), the inputs in the actuator pipeline, and their mid-level controllers."""

    def __init__(self, starts: np.ndarray, h_s: float, wheelbase_m: float, rear_axle_to_cg_m: float,
                 min_speed_mps: float = 0.0, dynamics: CpmDynamics | None = None, gains: TrackerGains | None = None):
        """wheelbase_m, rear_axle_to_cg_m: the controller model's geometry (for the steering-angle equivalent)."""
        self.dyn = dynamics or CpmDynamics()
        self.gains = gains or TrackerGains()
        self.h = h_s
        self.min_speed = min_speed_mps
        self.geometry = (wheelbase_m, rear_axle_to_cg_m)
        m = len(starts)
        self.s = np.zeros((4, m))
        self.s[:3] = np.asarray(starts, dtype=float)[:, :3].T
        self.pipeline = np.zeros((INPUT_DELAY_TICKS, 2, m))  # [throttle, servo], oldest first
        self.pipeline[:, 1] = -self.dyn.p[8]  # the servo at straight ahead

    @property
    def outputs(self) -> np.ndarray:
        """The controller's last outputs that it compensates for, oldest first (the newest of the pipeline)."""
        return self.pipeline[-COMPENSATION_TICKS:]

    @property
    def servo(self) -> np.ndarray:
        """The servo position in effect now."""
        return self.pipeline[0, 1]

    def steering_equivalent(self) -> np.ndarray:
        """(M,) the bicycle-model steering angle with the same path curvature as the servo in effect (for the log)."""
        wheelbase, l_r = self.geometry  # bicycle: curvature = sin(beta) / l_r, tan(beta) = l_r / L tan(delta)
        kappa = self.dyn.curvature(self.servo)
        if l_r <= 0:
            return np.arctan(wheelbase * kappa)
        return np.arctan(wheelbase / l_r * np.tan(np.arcsin(np.clip(kappa * l_r, -1.0, 1.0))))

    def predict(self, measured: np.ndarray) -> np.ndarray:
        """The state (4, M) after the outputs still in the pipeline that the controller knows of (its delay
        compensation), from a measured state (4, M)."""
        s = measured.copy()
        for throttle, servo in self.outputs:  # explicit Euler, as the vehicle's own prediction does
            s = s + self.h * self.dyn.rhs(s, throttle, servo)
        return s

    def control(self, measured: np.ndarray, ref: np.ndarray, ref_speed: np.ndarray, ref_accel: np.ndarray,
                ref_curvature: np.ndarray, braking: np.ndarray, brake_decel: np.ndarray) -> None:
        """One tick of every mid-level controller: measured (4, M); the reference at the predicted instant:
        positions and direction of motion ref (3, M) [x, y, heading], speed, acceleration, curvature (M,);
        braking (M,) bool: no trajectory, stop at brake_decel (M,) with the servo held."""
        g, dyn = self.gains, self.dyn
        s = self.predict(measured)
        servo_now = self.outputs[-1, 1]
        heading = s[YAW] + dyn.slip(servo_now)
        dx, dy = ref[0] - s[X], ref[1] - s[Y]
        c, sn = np.cos(ref[2]), np.sin(ref[2])
        along = dx * c + dy * sn  # >0: the reference is ahead
        cross = -dx * sn + dy * c  # >0: the reference is to the left
        head_err = np.remainder(ref[2] - heading + np.pi, 2 * np.pi) - np.pi
        # (backwards, the heading term damps with the opposite sign: the path is run through the other way)
        kappa = ref_curvature + g.lateral_per_m2 * cross + np.where(ref_speed < 0, -1.0, 1.0) * g.heading_per_m * head_err
        servo = np.clip(dyn.servo_for_curvature(kappa), -1.0, 1.0)
        v_target = ref_speed + g.position_per_s * along
        v_target = np.where(ref_speed >= 0, np.maximum(v_target, max(self.min_speed, 0.0)), v_target)
        accel = ref_accel + g.speed_per_s * (v_target - s[V])
        # braking (no trajectory): towards rest at the given deceleration, never past it, steering held
        brake = -np.sign(s[V]) * np.minimum(brake_decel, np.abs(s[V]) / self.h)
        accel = np.where(braking, brake, accel)
        servo = np.where(braking, servo_now, servo)
        throttle = dyn.throttle_for_acceleration(accel, s[V])
        at_rest = braking & (np.abs(s[V]) < 1e-6)
        throttle = np.where(at_rest, 0.0, throttle)
        self.pipeline = np.concatenate([self.pipeline[1:], np.array([throttle, servo])[None]])

    def advance(self) -> None:
        """Integrate one tick with the inputs that reach the actuators now."""
        throttle, servo = self.pipeline[0]
        self.s = self.dyn.step(self.s, throttle, servo, self.h)
        # the motor does not drive a vehicle backwards out of a stop that the controller brakes to: a brake
        # command at rest is no drive command (the identified model has no static friction)
        self.s[V] = np.where((np.abs(self.s[V]) < 1e-4) & (np.abs(throttle) < 1e-3), 0.0, self.s[V])


class Localization:
    """A positioning's error: poses with uniform noise, seeded (the latency is the plant's: it keeps the history)."""

    def __init__(self, seed: int | tuple[int, ...], noise_m: float, noise_rad: float):
        self.rng = np.random.default_rng(seed)
        self.noise_m, self.noise_rad = noise_m, noise_rad

    def noisy(self, poses: np.ndarray) -> np.ndarray:
        """poses (M, >=3) with noise on x, y, yaw (a copy)."""
        out = np.array(poses, dtype=float)
        m = len(out)
        if self.noise_m > 0:
            out[:, :2] += self.rng.uniform(-self.noise_m, self.noise_m, (m, 2))
        if self.noise_rad > 0:
            out[:, 2] += self.rng.uniform(-self.noise_rad, self.noise_rad, m)
        return out
