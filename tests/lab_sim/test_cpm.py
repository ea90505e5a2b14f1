"""The CPM Lab plant: the identified µCar reproduces its published figures, the mid-level controller tracks the
commanded trajectory, the positioning has the configured noise and latency, and the agents undo the latency."""

import numpy as np
import pytest

from agent.controller import states_at_step
from common.config import VehicleConfig, build_config
from common.geometry import colliding_pairs
from common.messages import Command, VehicleStates
from common.model import SPEED, VehicleModel
from lab_sim.cpm import INPUT_DELAY_TICKS, CpmDynamics, CpmVehicles
from lab_sim.plant import CpmPlant, Plant, make_plant

MODEL = VehicleModel(VehicleConfig())
DYN = CpmDynamics()
DT_NS = 200_000_000
H = 0.02


def _drive(throttle, servo, seconds, v0=0.0, h=0.001):
    s = np.array([[0.0], [0.0], [0.0], [v0]])
    out = [s[:, 0].copy()]
    for _ in range(int(round(seconds / h))):
        s = DYN.step(s, np.array([throttle]), np.array([servo]), h)
        out.append(s[:, 0].copy())
    return np.array(out)


def test_the_speed_follows_the_throttle_with_the_identified_lag_of_0_46_s():
    """From rest at a constant throttle the speed reaches 1 - 1/e of its final value after the time constant the
    CPM Lab identified (about 0.46 s), whatever the throttle."""
    for throttle in (0.2, 0.5):
        trace = _drive(throttle, -DYN.p[8], 4.0)
        v = trace[:, 3]
        final = v[-1]
        t63 = np.flatnonzero(v >= (1 - np.exp(-1)) * final)[0] * 0.001
        assert t63 == pytest.approx(0.457, abs=0.005)
        assert abs(trace[:, 2]).max() < 1e-12  # the servo's offset undone: the yaw stays (it moves at the slip p10)


@pytest.mark.parametrize("servo, radius_m", [(1.0, 0.232), (-1.0, 0.252)])
def test_full_lock_turns_with_the_published_radius_left_and_right(servo, radius_m):
    """At full lock the µCar turns on a circle of 0.232 m to the left and 0.252 m to the right (the identified
    asymmetry); measured as the circle through three points of the simulated path."""
    trace = _drive(0.0, servo, 3.0, v0=0.3)  # rolling out: the radius does not depend on the speed
    a, b, c = trace[0, :2], trace[400, :2], trace[800, :2]
    ab, bc, ca = np.linalg.norm(a - b), np.linalg.norm(b - c), np.linalg.norm(c - a)
    area2 = abs((b - a)[0] * (c - a)[1] - (b - a)[1] * (c - a)[0])
    assert ab * bc * ca / (2 * area2) == pytest.approx(radius_m, abs=0.001)


def test_at_full_lock_the_vehicle_slips_by_0_19_rad_and_loses_15_percent_of_its_ground_speed():
    trace = _drive(0.0, 1.0, 0.2, v0=0.3)
    step = trace[101, :2] - trace[99, :2]
    assert np.arctan2(step[1], step[0]) - trace[100, 2] == pytest.approx(0.19, abs=0.005)
    assert np.linalg.norm(step) / 0.002 / trace[100, 3] == pytest.approx(0.85, abs=0.005)


def test_an_input_takes_effect_four_ticks_late():
    cars = CpmVehicles(np.zeros((1, 3)), H, 0.15, 0.075)
    for tick in range(INPUT_DELAY_TICKS + 1):
        cars.pipeline[-1] = np.array([[1.0], [0.0]])  # full throttle, commanded at every tick from the first
        assert (cars.s[3, 0] > 0) == (tick > INPUT_DELAY_TICKS - 1), tick
        cars.advance()
        cars.pipeline = np.concatenate([cars.pipeline[1:], cars.pipeline[-1:]])


def _plan(inputs, start=(0.5, 0.5, 0.0)):
    z0 = np.array([*start, 0.0, 0.0])
    return Command(sender=0, step=0, vehicle_id=0, start_time_ns=0, dt_ns=DT_NS, inputs=inputs,
                   plan=MODEL.rollout(z0, inputs, 0.2, 10))


def _track(plant, cmd, periods):
    plant.apply(cmd, 0)
    ref = plant.references[0]
    errors = []
    for i in range(periods * 10):
        plant.advance(i * 20_000_000, 20_000_000)
        errors.append(np.hypot(*(plant.states[0, :2] - ref[min(i + 1, len(ref) - 1), :2])))
    return np.array(errors)


def test_the_mid_level_controller_tracks_the_commanded_trajectory_not_its_inputs():
    """A plan that accelerates at the limit, turns both ways and stops: the µCar, with its lag, delay and other
    steering, stays within 15 mm of where the controller's model puts it, and ends within 5 mm of the plan's end;
    replaying the inputs instead (the speed lag alone) leaves it several centimetres behind."""
    k = np.arange(15)
    speed = np.minimum(np.minimum(0.128 * (k + 1), 0.5), 0.128 * (14 - k))
    steer = 0.3 * np.sin(k / 2.0)
    cmd = _plan(np.column_stack([speed, steer]))
    errors = _track(CpmPlant(MODEL, np.array([[0.5, 0.5, 0.0]]), H, 3.0), cmd, 16)
    assert errors.max() < 0.015 and errors[-1] < 0.005, (errors.max(), errors[-1])
    # the inputs alone: the speed lags the command by 0.46 s
    v, lagged = 0.0, []
    for u in np.repeat(speed, 10):
        v += (u - v) * H / 0.457
        lagged.append(v)
    assert (np.cumsum(np.repeat(speed, 10)) - np.cumsum(lagged)).max() * H > 0.05


def test_the_positioning_adds_seeded_noise_within_its_bounds_and_reports_poses_as_old_as_its_latency():
    def plant(seed, noise=0.002, latency=0.02):
        return CpmPlant(MODEL, np.array([[0.5, 0.5, 0.0], [2.0, 2.0, 1.0]]), H, 3.0, seed=seed, noise_m=noise,
                        noise_rad=0.01, latency_s=latency)

    a, b, c = plant(3), plant(3), plant(4)
    ma, mb, mc = a.measured(), b.measured(), c.measured()
    assert np.array_equal(ma, mb) and not np.array_equal(ma, mc)
    assert np.abs(ma[:, :2] - a.states[:, :2]).max() <= 0.002 and np.abs(ma[:, 2] - a.states[:, 2]).max() <= 0.01
    quiet = plant(0, noise=0.0)
    quiet.positioning.noise_rad = 0.0
    cmd = _plan(np.tile([0.4, 0.0], (15, 1)))
    quiet.apply(cmd, 0)
    trail = [quiet.states.copy()]
    for i in range(30):
        trail += quiet.advance(i * 20_000_000, 20_000_000)
    assert trail[-1][0, SPEED] > 0.3
    assert np.allclose(quiet.measured()[:, :3], trail[-2][:, :3], atol=1e-12)  # one 50 Hz period old
    assert quiet.pose_age_ns == 20_000_000


def test_an_agent_moves_a_pose_on_by_its_age_with_the_inputs_in_force():
    states = np.array([[1.0, 2.0, 0.0, 0.5, 0.0], [0.0, 0.0, np.pi / 2, 0.2, 0.0]])
    msg = VehicleStates(sender="lab", step=3, sim_time_ns=600_000_000, states=states, pose_age_ns=20_000_000)
    now = states_at_step(msg, MODEL)
    assert now.pose_age_ns == 0
    assert np.allclose(now.states[:, :2], [[1.01, 2.0], [0.0, 0.004]], atol=1e-12)  # straight: x + v t
    fresh = VehicleStates(sender="lab", step=3, sim_time_ns=0, states=states)
    assert states_at_step(fresh, MODEL) is fresh


def test_the_ideal_plant_is_the_controller_model_with_exact_states():
    ideal = make_plant(build_config({}, ["lab.plant=ideal"]), np.array([[0.5, 0.5, 0.0]]))
    assert type(ideal) is Plant and ideal.pose_age_ns == 0
    assert np.array_equal(ideal.measured(), ideal.states)
    cpm = make_plant(build_config({}, []), np.array([[0.5, 0.5, 0.0]]))
    assert isinstance(cpm, CpmPlant) and cpm.pose_age_ns == 20_000_000


def test_the_footprint_ahead_of_the_pose_decides_a_close_head_on_pair():
    """Head to head 0.23 m apart (centres of the poses): footprints centred at the poses leave 1 cm; centred
    6 mm ahead of them, they overlap by 2 mm."""
    poses = np.array([[0.0, 0.0, 0.0], [0.23, 0.0, np.pi]])
    assert colliding_pairs(poses, 0.22, 0.107) == []
    assert colliding_pairs(poses, 0.22, 0.107, 0.006) == [(0, 1)]


def test_a_reversing_plan_is_tracked_too():
    """Reversing allowed (vehicle.min_speed_mps < 0): the heading feedback damps the other way round, and a plan
    that backs up on a curve is tracked within 15 mm (without that, the error grows along the path)."""
    model = VehicleModel(VehicleConfig(min_speed_mps=-0.3))
    k = np.arange(15)
    inputs = np.column_stack([-np.minimum(np.minimum(0.128 * (k + 1), 0.3), 0.128 * (14 - k)), 0.3 * np.sin(k / 2)])
    z0 = np.array([2.0, 2.0, 0.3, 0.0, 0.0])
    cmd = Command(sender=0, step=0, vehicle_id=0, start_time_ns=0, dt_ns=DT_NS, inputs=inputs,
                  plan=model.rollout(z0, inputs, 0.2))
    errors = _track(CpmPlant(model, np.array([[2.0, 2.0, 0.3]]), H, 3.0), cmd, 15)
    assert errors.max() < 0.015, errors.max()
