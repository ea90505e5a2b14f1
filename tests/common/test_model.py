"""The bicycle model against closed-form motion, and numpy vs casadi."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from common.config import VehicleConfig
from common.model import VehicleModel, brake_speed

MODEL = VehicleModel(VehicleConfig())


def test_straight_line_closed_form():
    z0 = np.array([0.5, 1.0, 0.3, 0.0, 0.0])
    z = MODEL.step(z0, np.array([0.6, 0.0]), 2.0, substeps=7)
    assert z[:3] == pytest.approx([0.5 + 1.2 * math.cos(0.3), 1.0 + 1.2 * math.sin(0.3), 0.3], abs=1e-12)
    assert z[3:] == pytest.approx([0.6, 0.0])


@given(st.floats(0.05, 0.8), st.floats(-0.6, 0.6).filter(lambda d: abs(d) > 0.02), st.floats(-3.1, 3.1))
@settings(max_examples=50, deadline=None)
def test_constant_steering_circle_closed_form(v, delta, yaw0):
    p = VehicleConfig()
    beta = math.atan(p.rear_axle_to_cg_m / p.wheelbase_m * math.tan(delta))
    omega = v * math.cos(beta) * math.tan(delta) / p.wheelbase_m
    radius = v / omega  # signed
    t = 1.3
    z = MODEL.step(np.array([1.0, 2.0, yaw0, v, delta]), np.array([v, delta]), t, substeps=200)
    a0, a1 = yaw0 + beta, yaw0 + beta + omega * t
    expected = [1.0 + radius * (math.sin(a1) - math.sin(a0)), 2.0 - radius * (math.cos(a1) - math.cos(a0)), yaw0 + omega * t]
    assert z[:3] == pytest.approx(expected, abs=1e-9)


CASADI_STEPS = {substeps: MODEL.casadi_step(0.2, substeps) for substeps in (1, 3)}


@settings(max_examples=200, deadline=None)
@given(st.lists(st.floats(-5.0, 5.0), min_size=3, max_size=3), st.floats(-0.8, 0.8), st.floats(-0.6, 0.6),
       st.sampled_from([1, 3]))
def test_casadi_step_in_closed_form_matches_the_stage_by_stage_rk4(pose, speed, steer, substeps):
    """The OCP's step (RK4 in closed form) against the numpy RK4 that evaluates every stage, reversing included."""
    z = np.array([*pose, 0.3, -0.1])
    u = np.array([speed, steer])
    got = np.asarray(CASADI_STEPS[substeps](z, u)).ravel()
    assert got == pytest.approx(MODEL.step(z, u, 0.2, substeps), abs=1e-12)


def test_vectorized_pose_step_matches_single():
    poses = np.array([[0.0, 0.0, 0.1], [1.0, 2.0, -2.0]])
    inputs = np.array([[0.5, 0.2], [0.3, -0.4]])
    batch = MODEL.rk4_pose(poses.T, inputs.T, 0.02).T
    for k in range(2):
        assert batch[k] == pytest.approx(MODEL.rk4_pose(poses[k], inputs[k], 0.02))


@given(st.floats(-1.0, 1.0), st.floats(0.001, 0.5))
def test_braking_slows_down_from_either_direction_and_stops_at_zero(v, dv):
    out = brake_speed(v, dv)
    assert abs(out) <= abs(v)
    assert out * v >= 0  # never past zero
    assert abs(out) == pytest.approx(max(abs(v) - dv, 0.0), abs=1e-12)


def test_braking_plan_and_plant_stop_a_reversing_vehicle():
    from agent.protocol import braking_plan
    from common.messages import Command
    from lab_sim.plant import Plant

    model = VehicleModel(VehicleConfig(min_speed_mps=-0.3))
    state = np.array([1.0, 1.0, 0.0, -0.3, 0.0])
    plan = braking_plan(state, model, 10, 0.2)
    assert plan[-1, 3] == 0.0 and np.all(np.diff(plan[:, 3]) >= 0)
    plant = Plant(model, state[None, :], 0.02, 1.0)
    plant.apply(Command(sender=0, step=0, vehicle_id=0, start_time_ns=0, dt_ns=200_000_000, inputs=np.full((1, 2), -0.3)), 0)
    plant.advance(0, 200_000_000)
    plant.advance(200_000_000, 2_000_000_000)  # no valid command after the first period: the plant brakes
    assert plant.states[0, 3] == 0.0


@given(st.integers(1, 6), st.integers(1, 18), st.integers(1, 3), st.integers(0, 2**32 - 1))
@settings(max_examples=60, deadline=None)
def test_rollout_many_equals_stage_by_stage_rk4(m, k, substeps, seed):
    """The loop-free rollout against RK4 stage by stage (``rk4_pose``), for any inputs, reversing included, and
    any number of sub-steps: to the last bit (plans, checks and the closed loop are exactly what they were)."""
    rng = np.random.default_rng(seed)
    z0 = np.column_stack([rng.uniform(0, 4, m), rng.uniform(0, 4, m), rng.uniform(-7, 7, m),
                          rng.uniform(-0.2, 0.5, m), rng.uniform(-0.6, 0.6, m)])
    inputs = np.stack([rng.uniform(-0.3, 0.8, (m, k)), rng.uniform(-0.6, 0.6, (m, k))], axis=-1)
    out = MODEL.rollout_many(z0, inputs, 0.2, substeps)
    assert out.shape == (m, k + 1, 5)
    for j in range(m):
        pose = z0[j, :3].copy()
        assert np.array_equal(out[j, 0], z0[j])
        for step in range(k):
            for _ in range(substeps):
                pose = MODEL.rk4_pose(pose, inputs[j, step], 0.2 / substeps)
            assert np.array_equal(out[j, step + 1, :3], pose)
            assert np.array_equal(out[j, step + 1, 3:], inputs[j, step])
