"""Closed-loop behaviour: head-on encounter, CMPC vs SCDMPC agreement, a small formation run."""

import time
from types import SimpleNamespace

import numpy as np
import pytest

from agent.controller import Status
from common import codec
from common.config import build_config
from common.messages import PHASE_COMMIT, PlanMessage, VehicleStates
from common.nodes import Node
from common.scenario import Scenario, formation
from deploy.inprocess import InProcessBus, TimedBus, simulate


def _head_on(cfg):
    # two vehicles driving at each other on (almost) the same line: a 2 cm offset breaks the symmetry
    return Scenario(area_m=(4.0, 4.0), starts=((0.6, 2.0, 0.0), (3.4, 2.02, np.pi)),
                    goals=((3.4, 2.0, 0.0), (0.6, 2.02, np.pi)), approach_m=0.0, seed=0, source="head-on")


@pytest.mark.parametrize("controller", ["scdmpc", "cmpc"])
def test_head_on_both_vehicles_yield(controller):
    cfg = build_config({}, ["sim.duration_s=20"])
    out = simulate(_head_on(cfg), cfg, controller)
    s = out.summary
    assert s["reached_formation"] and s["collisions"] == 0
    assert s["min_distance_m"] >= cfg.controller.safety_distance_m - 0.01
    lateral = out.trajectory[:, :, 1] - np.array([2.0, 2.02])  # (steps, 2) offsets from the own line
    dev0, dev1 = lateral[:, 0], lateral[:, 1]
    assert np.abs(dev0).max() > 0.05 and np.abs(dev1).max() > 0.05, "both must yield, not only one"
    # they pass each other on opposite sides of the line
    k = int(np.argmin(np.abs(out.trajectory[:, 0, 0] - out.trajectory[:, 1, 0])))
    assert np.sign(dev0[k]) != np.sign(dev1[k])


def test_scdmpc_equals_cmpc_when_fully_coupled_with_uniform_weights():
    cfg = build_config({}, ["coupling.radius_m=100", "coupling.obstacle_radius_m=100", "coupling.max_degree=2",
                            "controller.neighbour_weight=1.0", "controller.variant=paper"])
    sc = formation(3, 2, cfg)
    a = simulate(sc, cfg, "scdmpc")
    b = simulate(sc, cfg, "cmpc")
    assert a.summary["reached_formation"] and b.summary["reached_formation"]
    steps = min(len(a.trajectory), len(b.trajectory))
    gap = np.hypot(*(a.trajectory[:steps, :, :2] - b.trajectory[:steps, :, :2]).transpose(2, 0, 1))
    assert gap.max() < 0.01
    assert a.summary["path_deviation_m"] == pytest.approx(b.summary["path_deviation_m"], rel=0.01)
    assert a.summary["outer_iterations_max"] == 1 and a.summary["fallbacks"] == 0


@pytest.mark.parametrize("controller", ["scdmpc", "cmpc"])
def test_four_vehicle_formation(controller):
    cfg = build_config({}, [])
    s = simulate(formation(4, 1, cfg), cfg, controller).summary
    assert s["reached_formation"] and s["collisions"] == 0
    assert s["min_distance_m"] >= cfg.controller.safety_distance_m - 0.01
    assert s["max_inconsistency_m"] <= 1e-3
    assert s["safety_violations"] == 0


def test_deterministic_for_a_seed():
    cfg = build_config({}, ["sim.duration_s=3"])
    timing = {"max_computation_time_ms", "p50_computation_time_ms", "p99_computation_time_ms", "max_solver_time_ms"}
    a = simulate(formation(3, 7, cfg), cfg, "scdmpc")
    b = simulate(formation(3, 7, cfg), cfg, "scdmpc")
    assert np.array_equal(a.trajectory, b.trajectory)
    assert {k: v for k, v in a.summary.items() if k not in timing} == {k: v for k, v in b.summary.items() if k not in timing}


@pytest.mark.parametrize("family, n", [("corridor", 2), ("crossing", 4), ("swap", 4), ("random", 3)])
@pytest.mark.parametrize("variant", ["paper", "committed"])
def test_small_instance_of_each_family_in_closed_loop(family, n, variant):
    from common.families import family_scenario

    cfg = build_config({}, ["sim.duration_s=30", f"controller.variant={variant}"])
    s = simulate(family_scenario(family, n, 1, cfg), cfg, "scdmpc").summary
    assert s["reached_formation"] and s["collisions"] == 0 and s["deadlocks"] == 0
    assert s["min_distance_m"] >= cfg.controller.safety_distance_m - 0.01


NETWORK = ["network.eth.delay_ms=50", "network.eth.jitter_ms=10", "network.wifi.delay_ms=30",
           "network.wifi.jitter_ms=6", "network.eth.loss=0.05", "network.wifi.loss=0.05"]


@pytest.mark.parametrize("controller", ["scdmpc", "cmpc"])
def test_modelled_timing_is_deterministic_to_the_last_digit(controller):
    """Delays, jitter, loss and computation on the simulated time line: two runs give identical summaries
    (computation times included: they are modelled, not measured)."""
    cfg = build_config({}, ["sim.duration_s=4", *NETWORK])
    a = simulate(formation(3, 5, cfg), cfg, controller)
    b = simulate(formation(3, 5, cfg), cfg, controller)
    assert a.summary == b.summary and np.array_equal(a.trajectory, b.trajectory)
    net = a.summary["network"]
    assert sum(net["messages_dropped"].values()) > 0 and net["wifi_delay_ms"]["p50"] == pytest.approx(30, abs=8)


def test_auto_timing_is_ideal_without_delays_and_modelled_with_any():
    from common.config import timing_of

    assert timing_of(build_config({}, [])) == "ideal"
    assert timing_of(build_config({}, ["network.eth.loss=0.01"])) == "modelled"
    assert timing_of(build_config({}, ["network.eth.loss=0.01", "sim.timing=ideal"])) == "ideal"
    assert timing_of(build_config({}, ["sim.timing=modelled"])) == "modelled"


def test_a_delay_longer_than_the_deadline_is_a_deadline_miss_on_the_simulated_time_line():
    """WiFi 120 ms each way: no command can reach its vehicle within the 200 ms period (deadline 180 ms after
    the send, less 120): every timed step misses, on any machine. Step 0 is untimed by default (decided
    before the clock starts, as in the real-time lab); without that the vehicles never leave their start."""
    cfg = build_config({}, ["sim.duration_s=2", "network.wifi.delay_ms=120"])
    s = simulate(formation(2, 1, cfg), cfg, "cmpc").summary
    assert s["deadline_misses"] == 9 and s["collisions"] == 0
    cfg = build_config({}, ["sim.duration_s=2", "network.wifi.delay_ms=120", "lab.untimed_first_step=false"])
    out = simulate(formation(2, 1, cfg), cfg, "cmpc")
    assert out.summary["deadline_misses"] == 10 and np.abs(out.trajectory - out.trajectory[0]).max() == 0.0


@pytest.mark.parametrize("controller, seed, path_deviation_m, min_distance_m, steps", [
    ("cmpc", 2, 0.26916433807729334, 0.26769925254879534, 36),
])
def test_the_ideal_plant_reproduces_the_runs_made_before_the_cpm_plant_existed(controller, seed, path_deviation_m,
                                                                               min_distance_m, steps):
    """`lab.plant = ideal` is the plant the paper's reproduction ran on: the figures are those of commit fd0b10f
    (before `lab_sim/cpm.py`), to the rounding of the machine, with that code's steering limit of 0.6 rad. (The
    committed variant's row, seed 1, was dropped when its liveness measures for dense fleets changed its decisions:
    docs/controller.md item 6.)"""
    cfg = build_config({}, ["lab.plant=ideal", "vehicle.max_steering_rad=0.6"])
    summary = simulate(formation(4, seed, cfg), cfg, controller).summary
    assert summary["steps"] == steps
    assert summary["path_deviation_m"] == pytest.approx(path_deviation_m, rel=1e-9)
    assert summary["min_distance_m"] == pytest.approx(min_distance_m, rel=1e-9)


def test_the_summary_says_how_far_the_vehicles_were_from_their_commands():
    """0 on the ideal plant (the vehicle is its command's trajectory); on the µCar a few millimetres, never as far
    as the committed variant's plan tolerance."""
    for plant, lo, hi in (("ideal", 0.0, 0.0), ("cpm", 1e-4, 0.03)):
        cfg = build_config({}, [f"lab.plant={plant}"])
        s = simulate(formation(2, 1, cfg), cfg, "scdmpc").summary
        assert s["reached_formation"] and lo <= s["mean_tracking_error_m"] <= s["max_tracking_error_m"] <= hi, s


@pytest.mark.slow
def test_a_vehicle_a_few_centimetres_off_its_plan_in_a_full_lock_turn_keeps_it():
    """The µCar turns right less tightly than the controllers' model: in a swap of 8 a vehicle gets centimetres off
    its plan at full lock. Within `controller.plan_tolerance_m` it keeps its plan in everyone's constraints (voided at
    3 cm, it braked off the agreed plan and its follower ran into it: 4 collision steps, 0.118 m, docs/plant.md). How
    far a vehicle gets off depends on the closed loop's numerics and on where plans start (seed 4: more than 3 cm in
    an earlier install, 2.1 cm with the packages of 2026-12-18; since plans start on the committed plans, 2.2 cm in
    seed 5), so the case is the first of a few seeds with more than 2 cm."""
    from common.families import family_scenario

    cfg = build_config({}, ["sim.duration_s=30", "vehicle.max_steering_rad=0.6"])  # plans the µCar cannot follow
    for seed in (4, 11, 9, 5):
        s = simulate(family_scenario("swap", 8, seed, cfg), cfg, "scdmpc").summary
        if s["max_tracking_error_m"] > 0.02:
            break
    assert s["max_tracking_error_m"] > 0.02, "a case with the large deviation it is about"
    assert s["reached_formation"] and s["collisions"] == 0
    assert s["min_distance_m"] >= cfg.controller.safety_distance_m - 0.01


class _Timed:
    """A controller that works ``work_s`` when its step begins, then sends one message to ``to`` and decides,
    or (``waits_for``) decides when that sender's message comes."""

    def __init__(self, i: int, work_s: float = 0.0, to: tuple[int, ...] = (), waits_for: int | None = None):
        self.node, self.i, self.work_s, self.to, self.waits_for = Node.agent(i), i, work_s, to, waits_for
        self.result, self.got = None, []

    def begin_step(self, states, deadline_ns=None):
        self.step = states.step
        until = time.perf_counter() + self.work_s
        while time.perf_counter() < until:  # busy: the bus times the controller's own work
            pass
        if self.waits_for is not None:
            return []
        self.result = "decided"
        return [PlanMessage(sender=self.i, step=states.step, outer=0, round=0, phase=PHASE_COMMIT,
                            vehicle_ids=np.array(sorted((self.i, *self.to)), dtype=np.int64),
                            plans=np.zeros((1, 2, 5)), final=True)] if self.to else []

    def receive(self, msg):
        self.got.append(msg.sender)
        return []

    def status(self):
        return Status(step=self.step, decided=self.result is not None, phase="commit", round=0, outer=0,
                      neighbours=(), waiting_for=())

    def advance(self, now_ns=None):
        if self.result is None and self.waits_for in self.got:
            self.result = "decided"
        return []


def test_an_agents_virtual_time_waits_for_the_messages_it_needs_not_for_every_message_on_the_way():
    # agent 2 needs agent 1's message (sent at once); agent 0's comes to it too, after 80 ms of work
    slow, fast, waiting = _Timed(0, 0.08, to=(2,)), _Timed(1, 0.0, to=(2,)), _Timed(2, waits_for=1)
    states = VehicleStates(sender="lab", step=0, sim_time_ns=0, states=np.zeros((3, 5)))
    results, clocks_ms = InProcessBus([slow, fast, waiting]).run_step(states)
    assert results == ["decided"] * 3 and sorted(waiting.got) == [0, 1]  # it got both
    assert clocks_ms[0] >= 80.0
    assert clocks_ms[2] < 40.0  # decided on agent 1's message (delivered a round at a time: >= 80 ms)


class _Undecided:
    """A controller whose step ``step`` stays undecided; it records what it receives and when it is advanced."""

    solver_effort = 0.0

    def __init__(self, i: int, step: int):
        self.node, self.vehicles, self.step, self.result = Node.agent(i), (i,), step, None
        self.got, self.advanced = [], []

    def status(self):
        return Status(step=self.step, decided=False, phase="sync", round=0, outer=0, neighbours=(0,), waiting_for=(0,))

    def receive(self, msg):
        self.got.append(msg.step)
        return []

    def advance(self, now_ns=None):
        self.advanced.append(now_ns)
        return []


def test_the_modelled_bus_advances_a_controller_only_on_messages_that_can_let_its_step_advance():
    # as the agent's shell (agent.controller.advances_on): a message of its step or of the step before advances
    # it; one of an older step (overtaken on a jittery link) is kept and charges no computation
    cfg = build_config()
    ctrl = _Undecided(1, step=5)
    bus = TimedBus([ctrl], SimpleNamespace(plant=SimpleNamespace(states=np.zeros((2, 5)))), cfg)  # type: ignore[arg-type]
    for step in (3, 4, 5):
        msg = PlanMessage(sender=0, step=step, outer=0, round=0, phase=PHASE_COMMIT, vehicle_ids=np.array([0, 1]),
                          plans=np.zeros((1, 2, 5)), final=True)
        (d,) = bus.timeline.relay.fabric(0, [1], 2, codec.encode(msg), 1000 * step, 1000 * step)
        bus.timeline._push(d.due_ns, "plan", 0, d)
    bus.run_until(10**12)
    assert ctrl.got == [3, 4, 5]  # every message is taken
    assert len(ctrl.advanced) == 2  # the step's own and the previous step's, not step 3's
    assert bus.timeline.compute_ns[0] == 2 * round(cfg.sim.compute_base_ms * 1e6)  # two activations charged


def test_the_in_process_agents_build_each_solver_when_first_needed_and_no_step_is_charged_for_it(monkeypatch):
    import agent.protocol as protocol

    build_s = 0.4  # every solver takes this much longer to build than it does
    made: list[tuple[int, int]] = []
    original = protocol.MultiVehicleOcp.__init__

    def slow_build(self, *args, **kwargs):
        original(self, *args, **kwargs)
        made.append((self.m, self.k_obs))
        time.sleep(build_s)

    monkeypatch.setattr(protocol.MultiVehicleOcp, "__init__", slow_build)
    cfg = build_config({}, ["sim.duration_s=6"])
    out = simulate(_head_on(cfg), cfg, "scdmpc")
    assert made and len(made) == len(set(made)), "each solver is built once"
    # two vehicles alone never need the solvers with obstacle slots: only what a step asked for was built
    assert len(made) < len(protocol.SolverBank.fleet_problems(cfg, 2))
    assert out.summary["max_computation_time_ms"] < 1e3 * build_s, "no step is charged for a build"
