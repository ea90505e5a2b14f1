"""The plant follows timed input sequences and stops a vehicle whose commands stop."""

import numpy as np
import pytest

from common.config import VehicleConfig
from common.messages import Command
from common.model import VehicleModel
from lab_sim.plant import Plant

MODEL = VehicleModel(VehicleConfig())
DT = 200_000_000


def _plant(n=1):
    return Plant(MODEL, np.array([[0.0, 0.0, 0.0]] * n), 0.02, 1.0)


def test_follows_the_input_sequence_in_time():
    plant = _plant()
    inputs = np.array([[0.1, 0.0], [0.2, 0.0], [0.3, 0.0]])
    plant.apply(Command(sender=0, step=0, vehicle_id=0, start_time_ns=0, dt_ns=DT, inputs=inputs), 0)
    plant.advance(0, 3 * DT)
    assert plant.states[0, 0] == pytest.approx(0.2 * (0.1 + 0.2 + 0.3), abs=1e-9)


def test_stops_after_the_command_timeout_and_rejects_older_steps():
    plant = _plant()
    plant.apply(Command(sender=0, step=5, vehicle_id=0, start_time_ns=0, dt_ns=DT, inputs=np.tile([0.5, 0.0], (15, 1))), 0)
    assert not plant.apply(Command(sender=0, step=4, vehicle_id=0, start_time_ns=0, dt_ns=DT,
                                   inputs=np.zeros((15, 2))), 0)
    plant.advance(0, 1_000_000_000)
    assert plant.states[0, 3] == pytest.approx(0.5)
    plant.advance(1_000_000_000, 2_000_000_000)  # no new command: brake at the acceleration limit
    assert plant.states[0, 3] == 0.0 and plant.stopped[0]


def test_invalid_vehicle_is_rejected():
    assert not _plant().apply(Command(sender=0, step=0, vehicle_id=3, start_time_ns=0, dt_ns=DT,
                                      inputs=np.zeros((2, 2))), 0)


def test_a_command_after_its_first_period_is_refused_and_the_vehicle_stays_on_its_plan():
    plant = _plant()
    first = Command(sender=0, step=0, vehicle_id=0, start_time_ns=0, dt_ns=DT, inputs=np.tile([0.2, 0.0], (15, 1)))
    assert plant.apply(first, 0)
    late = Command(sender=0, step=1, vehicle_id=0, start_time_ns=DT, dt_ns=DT, inputs=np.tile([0.8, 0.0], (15, 1)))
    assert not plant.apply(late, 2 * DT + 1)  # after its first period [DT, 2 DT]
    assert plant.apply(late, 2 * DT)  # ... at its end still in time
    assert list(plant.following(2 * DT)) == [1]


def test_following_says_which_command_each_vehicle_follows():
    plant = _plant(3)
    plant.apply(Command(sender=0, step=4, vehicle_id=0, start_time_ns=0, dt_ns=DT, inputs=np.zeros((15, 2))), 0)
    plant.apply(Command(sender=1, step=2, vehicle_id=1, start_time_ns=0, dt_ns=DT, inputs=np.zeros((2, 2))), 0)
    # vehicle 0 follows step 4's command; vehicle 1's ran out after 2 periods; vehicle 2 never had one
    assert list(plant.following(DT)) == [4, 2, -1]
    assert list(plant.following(3 * DT)) == [4, -1, -1]
    assert list(plant.following(int(1.5e9))) == [-1, -1, -1]  # after the 1 s command timeout: braking by itself


def test_a_copy_of_the_command_in_force_is_refused_and_the_first_copy_stays_in_force():
    plant = _plant()
    first = Command(sender=0, step=3, vehicle_id=0, start_time_ns=0, dt_ns=DT, inputs=np.tile([0.5, 0.0], (15, 1)))
    assert plant.apply(first, 10_000_000)
    assert not plant.apply(first, 30_000_000)  # the second copy (lab.wifi_copies): nothing changes
    assert plant.received_ns[0] == 10_000_000 and plant.commands[0] is first
