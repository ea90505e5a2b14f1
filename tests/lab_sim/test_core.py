"""The lab core on hand-built steps: state lists, answers, the plant in closed form, records, liveness, the relay."""

import numpy as np
import pytest

from common.config import build_config
from common.messages import AgentMetrics, Command
from common.nodes import CENTRAL, LAB, Node
from common.scenario import Scenario
from lab_sim.core import CommandDelivery, Dropped, LabCore, PlanDelivery, Relay, StateDelivery
from lab_sim.network import NetworkModel

CFG = build_config({}, ["lab.plant=ideal"])  # the bookkeeping, on the plant that moves in closed form
N_P = CFG.controller.horizon_steps
DT_NS = int(CFG.controller.dt_s * 1e9)


def _core(controller="scdmpc", starts=((0.5, 0.5, 0.0), (0.5, 2.0, 0.0)), goals=((3.0, 0.5, 0.0), (3.0, 2.0, 0.0)),
          cfg=CFG):
    core = LabCore(cfg, Scenario((4.0, 4.0), tuple(starts), tuple(goals), 0.0, 1, "test"), controller)
    for node in core.nodes:
        core.agent_up(node)
    return core


def _command(sender, vehicle, step, speed, start_ns):
    inputs = np.tile([speed, 0.0], (N_P, 1))
    plan = np.zeros((N_P + 1, 5))
    return Command(sender=sender, step=step, vehicle_id=vehicle, start_time_ns=start_ns, dt_ns=DT_NS, inputs=inputs,
                   plan=plan)


def _metrics(sender, step, **kw):
    base = dict(sender=sender, step=step, computation_time_ns=1, solver_time_ns=1, sync_rounds=2, outer_iterations=1,
                solver_failures=0, fallback=False, deadline_missed=False, inconsistency_m=0.0, neighbours=())
    base.update(kw)
    return AgentMetrics(**base)


def test_a_step_answered_by_every_agent_moves_the_plant_in_closed_form():
    core = _core()
    msg = core.begin_step(0)
    assert msg.sender == LAB.wire and msg.step == 0 and msg.sim_time_ns == 0
    assert msg.controlled_mask().all() and np.allclose(msg.states[:, :3], [[0.5, 0.5, 0], [0.5, 2.0, 0]])
    assert core.missing(0) == [Node.agent(0), Node.agent(1)]
    for i, v in ((0, 0.4), (1, 0.2)):
        assert core.apply_command(_command(i, i, 0, v, 0), 0)
        assert not core.answered(0)  # a command without metrics is not an answer
        core.add_metrics(Node.agent(i), _metrics(i, 0))
    assert core.answered(0)
    done = core.finish_step(core.advance_plant())
    # straight ahead at the commanded speed (the state carries the input): x advances by v dt
    assert done.record.end_states[:, 0] == pytest.approx([0.5 + 0.4 * 0.2, 0.5 + 0.2 * 0.2], abs=1e-12)
    assert done.record.substates.shape == (CFG.sim.plant_substeps, 2, 5)
    assert done.record.counted == (0, 1) and not done.record.deadline_missed
    assert not done.reached and not done.over
    assert core.metrics.steps == 1 and core.metrics.deadline_misses == 0


def test_a_vehicle_without_a_plan_counts_its_start_state_and_a_late_step_is_a_miss():
    core = _core()
    core.begin_step(0)
    core.apply_command(_command(0, 0, 0, 0.3, 0), 0)
    core.add_metrics(Node.agent(0), _metrics(0, 0))
    assert core.missing(0) == [Node.agent(1)]
    done = core.finish_step(core.advance_plant(), deadline_missed=True)
    assert np.allclose(done.record.plans[1], np.repeat(done.record.states[1:2], N_P + 1, axis=0))
    assert done.record.counted == (0,) and done.record.deadline_missed
    assert core.metrics.deadline_misses == 1


def test_late_metrics_of_an_earlier_step_do_not_count():
    core = _core()
    core.begin_step(0)
    core.finish_step(core.advance_plant())
    core.begin_step(1)
    core.add_metrics(Node.agent(0), _metrics(0, 0, fallback=True))
    assert core.missing(1) == [Node.agent(0), Node.agent(1)]
    done = core.finish_step(core.advance_plant())
    assert done.counted == [] and core.metrics.fallbacks == 0


def test_a_lost_agent_is_uncontrolled_and_its_vehicle_brakes():
    core = _core()
    core.begin_step(0)
    core.apply_command(_command(1, 1, 0, 0.5, 0), 0)
    assert core.agent_lost(Node.agent(1)) and not core.agent_lost(Node.agent(1))
    assert core.expected() == [Node.agent(0)] and core.state_targets() == [Node.agent(0)]
    core.advance_plant()
    msg = core.begin_step(1)
    assert list(msg.controlled_mask()) == [True, False]
    assert not core.apply_command(_command(1, 1, 1, 0.5, DT_NS), DT_NS)  # ignored from now on
    core.agent_lost(Node.agent(0))
    assert core.all_gone


def test_an_agent_lost_and_back_within_one_step_is_in_that_step_record_and_counts_as_a_rejoin():
    """A frozen agent can lose its lease and be re-admitted before the step it stalled ends (its neighbours still
    wait for it): the record says it was lost, so the rejoin is counted (found as a flaky fleet test)."""
    core = _core()
    core.begin_step(0)
    core.agent_lost(Node.agent(1))
    assert core.agent_up(Node.agent(1))
    first = core.finish_step(core.advance_plant()).record
    core.begin_step(1)
    second = core.finish_step(core.advance_plant()).record
    assert first.lost == (1,) and second.lost == () and core.metrics.agent_rejoins == 1


def test_a_lost_vehicle_follows_its_command_to_its_end_then_brakes_and_one_without_a_valid_command_brakes_at_once():
    """Closed form: a lost vehicle ignores the command timeout (1 s = 5 periods) and drives its whole command (N_P
    periods at 0.5 m/s), refusing new commands; then its speed falls by decel * h every sub-step, to rest."""
    core = _core()
    cfg, h = core.cfg, core.cfg.controller.dt_s / core.cfg.sim.plant_substeps
    core.begin_step(0)
    core.apply_command(_command(1, 1, 0, 0.5, 0), 0)
    x0 = core.plant.states[1, 0]
    core.agent_lost(Node.agent(1))  # mid-step 0: the state list of step 0 said controlled
    for k in range(N_P):
        core.advance_plant()
        msg = core.begin_step(k + 1)
        assert not msg.controlled_mask()[1]
        assert msg.command_steps[1] == (0 if k + 1 < N_P else -1)  # on its command to its end
        assert not core.apply_command(_command(1, 1, k + 1, 0.8, (k + 1) * DT_NS), (k + 1) * DT_NS)
    assert core.plant.states[1, 0] == pytest.approx(x0 + N_P * 0.5 * cfg.controller.dt_s, abs=1e-9)
    decel, speeds = cfg.sim.stop_deceleration_mps2, []
    v = 0.5
    while v > 0:
        v = max(v - decel * h, 0.0)
        speeds.append(v)
    periods = -(-len(speeds) // cfg.sim.plant_substeps)
    start = core.plant.states[1].copy()
    for k in range(N_P, N_P + periods):
        core.begin_step(k)
        core.advance_plant()
    assert core.plant.states[1, 3] == 0.0
    assert core.plant.states[1, 0] == pytest.approx(start[0] + h * sum(speeds), abs=1e-9)
    # the model's emergency braking (what the agents predict for a lost vehicle without a plan) is exactly this
    predicted = core.plant.model.emergency_braking(start, decel, cfg.controller.dt_s, cfg.sim.plant_substeps, periods)
    assert predicted[-1] == pytest.approx(core.plant.states[1], abs=1e-9)
    # a vehicle whose command had timed out when its agent died brakes at once
    core = _core(cfg=build_config({}, ["controller.variant=paper", "sim.command_timeout_s=1.0", "lab.plant=ideal"]))
    core.begin_step(0)
    core.apply_command(_command(1, 1, 0, 0.5, 0), 0)
    for k in range(6):  # 1.2 s > the 1 s timeout
        core.begin_step(k)
        core.advance_plant()
    core.agent_lost(Node.agent(1))
    assert core.begin_step(6).command_steps[1] == -1 and core.plant.commands[1] is None


def test_an_agent_back_before_its_braking_time_keeps_its_vehicle_going():
    core = _core()
    core.begin_step(0)
    core.apply_command(_command(1, 1, 0, 0.5, 0), 0)
    core.agent_lost(Node.agent(1))
    core.advance_plant()
    core.begin_step(1)
    assert core.agent_up(Node.agent(1))  # back within the period
    core.advance_plant()
    assert core.begin_step(2).command_steps[1] == 0 and core.plant.states[1, 3] == 0.5
    # back after the timeout: still on its command (the timeout counts from its return) until a new one comes
    core = _core(cfg=build_config({}, ["controller.variant=paper", "sim.command_timeout_s=1.0", "lab.plant=ideal"]))
    core.begin_step(0)
    core.apply_command(_command(1, 1, 0, 0.5, 0), 0)
    core.agent_lost(Node.agent(1))
    for k in range(7):  # 1.4 s > the 1 s timeout
        core.begin_step(k)
        core.advance_plant()
    assert core.agent_up(Node.agent(1))
    assert core.begin_step(7).command_steps[1] == 0 and core.plant.states[1, 3] == 0.5


def test_the_central_controller_answers_for_every_vehicle():
    core = _core("cmpc")
    assert core.nodes == [CENTRAL]
    core.begin_step(0)
    core.apply_command(_command(-1, 0, 0, 0.1, 0), 0)
    core.add_metrics(CENTRAL, _metrics(-1, 0))
    assert core.missing(0) == [CENTRAL]  # vehicle 1's command is missing
    core.apply_command(_command(-1, 1, 0, 0.1, 0), 0)
    assert core.answered(0)
    assert core.finish_step(core.advance_plant()).record.counted == (-1,)
    assert core.metrics_problem(Node.agent(0), _metrics(0, 0)) is not None  # not a controller of this run
    assert core.metrics_problem(CENTRAL, _metrics(-1, 0)) is None


def test_formation_reached_ends_the_run_unless_configured_otherwise():
    at_goal = ((3.0, 0.5, 0.0), (3.0, 2.0, 0.0))
    for stop, over in ((True, True), (False, False)):
        cfg = build_config({}, [f"sim.stop_at_formation={str(stop).lower()}"])
        core = _core(starts=at_goal, goals=at_goal, cfg=cfg)
        core.begin_step(0)
        done = core.finish_step(core.advance_plant())
        assert done.reached and done.over == over
        assert core.metrics.reached_at_s == pytest.approx(CFG.controller.dt_s)


def test_plant_substeps_in_parts_equal_one_whole_step():
    a, b = _core(), _core()
    for core in (a, b):
        core.begin_step(0)
        core.apply_command(_command(0, 0, 0, 0.6, 0), 0)
    whole = a.advance_plant()
    parts = [s for k in range(CFG.sim.plant_substeps) for s in b.advance_plant(1, k)]
    assert np.array_equal(np.array(whole), np.array(parts))


def test_command_problems_are_named():
    core = _core()
    cmd = _command(0, 0, 0, 0.1, 0)
    assert "step 0 at step -1" in core.command_problem(0, cmd)  # before its state list went out
    core.begin_step(0)
    assert core.command_problem(0, cmd) is None
    assert "vehicle 0 on the key of 1" in core.command_problem(1, cmd)
    assert core.command_problem(None, cmd) is not None
    assert "step 1 at step 0" in core.command_problem(0, _command(0, 0, 1, 0.1, DT_NS))  # common/sanity.py


# -- the relay ---------------------------------------------------------------------------------------
def _relay(overrides=()):
    return Relay(NetworkModel(build_config({}, list(overrides)).network))


def test_relay_fans_a_plan_out_to_the_sub_graph_after_the_link_delay():
    relay = _relay(["network.eth.delay_ms=5"])
    out = relay.fabric(1, [0, 1, 2, 9], 3, b"x", sent_ns=1_000, now_ns=2_000)
    assert [(d.src, d.dst, d.link) for d in out] == [(Node.agent(1), Node.agent(0), "eth:1->0"),
                                                      (Node.agent(1), Node.agent(2), "eth:1->2")]
    assert all(isinstance(d, PlanDelivery) and d.due_ns == 1_000 + 5_000_000 for d in out)
    relay.delivered(out[0], 1_000 + 6_000_000)
    assert relay.stats.relayed == 1
    assert relay.stats.delays["eth"].summary()["mean"] == pytest.approx(6.0)


def test_relay_never_delivers_before_the_message_arrived_and_loses_by_probability():
    relay = _relay()
    (d,) = relay.state_list([Node.agent(0)], b"s", now_ns=50)
    assert isinstance(d, StateDelivery) and d.due_ns == 50 and d.src == LAB
    cmd = _command(0, 0, 0, 0.1, 0)
    late = relay.command(cmd, b"c", sent_ns=10, now_ns=99)
    assert isinstance(late, CommandDelivery) and late.due_ns == 99 and late.command is cmd and late.kind == "wifi"
    lossy = _relay(["network.wifi.loss=1", "network.eth.loss=1"])
    assert isinstance(lossy.command(cmd, b"c", 0, 0), Dropped)
    assert all(isinstance(x, Dropped) and x.cause == "eth" for x in lossy.fabric(0, [0, 1], 2, b"x", 0, 0))
    assert lossy.stats.dropped["wifi"] == 1 and lossy.stats.dropped["eth"] == 1
    dropped = lossy.unmatched(d)
    assert dropped.cause == "unmatched" and lossy.stats.dropped["unmatched"] == 1


def test_a_state_list_goes_out_in_copies_each_delayed_and_lost_on_its_own():
    relay = _relay(["network.wifi.loss=0.5", "network.wifi.delay_ms=10", "network.wifi.jitter_ms=3"])
    targets = [Node.agent(0), Node.agent(1)]
    both_lost, trials, dues = 0, 4000, set()
    for _ in range(trials):
        out = relay.state_list(targets, b"s", now_ns=0, copies=2)
        assert [d.dst for d in out] == [targets[0], targets[0], targets[1], targets[1]]
        both_lost += all(isinstance(d, Dropped) for d in out[:2])
        dues.update(d.due_ns for d in out if isinstance(d, StateDelivery))
    assert abs(both_lost / trials - 0.25) < 0.03  # lost for its receiver only when both copies are
    assert len(dues) > trials  # each copy draws its own delay
