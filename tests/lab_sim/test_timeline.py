"""The simulated time line: activations handed out together (Timeline.concurrent) make the run of one at a time."""

from __future__ import annotations

import zlib
from types import SimpleNamespace

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from common import codec
from common.activation import Activation, Answer, Part
from common.config import build_config
from common.messages import AgentMetrics, Command, PlanMessage, VehicleStates
from common.nodes import Node
from lab_sim.timeline import Timeline

DT_NS = 200_000_000


class _Core:
    """What the time line needs of the lab core: the plant's size, the targets, the period; commands are noted."""

    def __init__(self, n: int):
        self.n, self.dt_ns = n, DT_NS
        self.plant = SimpleNamespace(states=np.zeros((n, 5)))
        self.applied: list[tuple[int, int]] = []

    def state_targets(self) -> list[Node]:
        return [Node.agent(i) for i in range(self.n)]

    def apply_command(self, cmd, at_ns: int) -> None:
        self.applied.append((cmd.vehicle_id, at_ns))

    def add_metrics(self, node, m) -> None:
        pass


class _Agent:
    """A controller whose answers depend only on what it got: on a state list it sends to everyone; on a message
    it sends on to everyone with a chance drawn from the message (up to ``budget`` sends), at a solver effort drawn
    from it too."""

    def __init__(self, i: int, n: int, budget: int):
        self.i, self.n, self.budget, self.effort, self.sent = i, n, budget, 0.0, 0

    def _send(self, step: int) -> list[PlanMessage]:
        self.sent += 1
        return [PlanMessage(sender=self.i, step=step, outer=0, round=self.sent, phase=0,
                            vehicle_ids=np.arange(self.n), plans=np.zeros((1, 2, 5)))]

    def activate(self, act: Activation) -> list[Part]:
        if act.kind == "state":
            step = codec.decode(act.payload, VehicleStates).step
            self.effort += 100
            return [Part(self._send(step), self.effort, begins_step=step)]
        if act.kind != "plan":
            return []
        draw = zlib.crc32(act.payload + bytes([self.i]))
        if draw % 3 == 0 or self.sent >= self.budget:
            return []  # kept, nothing to do
        self.effort += draw % 2000
        result = None
        if draw % 5 == 0:  # decided: its command goes to the vehicle
            command = Command(sender=self.i, step=0, vehicle_id=self.i, start_time_ns=0, dt_ns=DT_NS, inputs=np.zeros((3, 2)))
            result = Answer((command,), AgentMetrics(sender=self.i, step=0, computation_time_ns=0, solver_time_ns=0,
                                                     sync_rounds=1, outer_iterations=1, solver_failures=0, fallback=False,
                                                     deadline_missed=False, inconsistency_m=0.0))
        return [Part(self._send(0), self.effort, result)]


def _run(n: int, overrides: list[str], budget: int, together: bool) -> tuple[list, list, dict]:
    cfg = build_config({}, overrides)
    core = _Core(n)
    tl = Timeline(core, cfg, [Node.agent(i) for i in range(n)])  # type: ignore[arg-type]
    agents = {Node.agent(i): _Agent(i, n, budget) for i in range(n)}
    tl.start_step(VehicleStates(sender="lab", step=0, sim_time_ns=0, states=np.zeros((n, 5))))
    handed: list[tuple] = []
    for k in range(11):
        until = k * DT_NS // 10
        while (act := tl.next(until)) is not None:
            batch = [act, *(tl.concurrent(act, until) if together else ())]
            assert len({a.node for a in batch}) == len(batch)  # one per controller
            answers = [agents[a.node].activate(a) for a in batch]  # as if all ran at once
            for a, parts in zip(batch, answers):
                handed.append((a.node.vehicle, a.kind, a.start_ns, a.payload))
                tl.finish(a, parts)
    return handed, core.applied, tl.relay.stats.summary()


@settings(max_examples=40, deadline=None)
@given(n=st.integers(2, 6), eth_ms=st.sampled_from([0.0, 1.0, 5.0, 20.0]), jitter=st.sampled_from([0.0, 0.5]),
       base_ms=st.sampled_from([0.0, 0.5, 3.0]), loss=st.sampled_from([0.0, 0.2]), seed=st.integers(0, 5),
       budget=st.integers(1, 6))
def test_activations_handed_out_together_make_the_run_of_one_at_a_time(n, eth_ms, jitter, base_ms, loss, seed, budget):
    overrides = [f"network.eth.delay_ms={eth_ms}", f"network.eth.jitter_ms={eth_ms * jitter}", f"network.eth.loss={loss}",
                 "network.wifi.delay_ms=2", f"network.seed={seed}", f"sim.compute_base_ms={base_ms}"]
    one_at_a_time = _run(n, overrides, budget, together=False)
    together = _run(n, overrides, budget, together=True)
    assert together == one_at_a_time
    assert one_at_a_time[0]  # something happened


def test_activations_of_one_controller_or_due_after_what_another_sends_are_not_handed_out_together():
    cfg = build_config({}, ["network.eth.delay_ms=0", "sim.compute_base_ms=3"])
    tl = Timeline(_Core(3), cfg, [Node.agent(i) for i in range(3)])  # type: ignore[arg-type]
    tl.start_step(VehicleStates(sender="lab", step=0, sim_time_ns=0, states=np.zeros((3, 5))))
    first = tl.next(DT_NS)
    rest = tl.concurrent(first, DT_NS)
    assert {a.node for a in [first, *rest]} == {Node.agent(i) for i in range(3)}  # the three state lists, at 0
    # the copies of the state lists (lab.wifi_copies) are the same controllers': not in the batch, and not handed
    # out at all once each controller has begun the step
    for a in [first, *rest]:
        tl.finish(a, [Part([], 0.0, begins_step=0)])
    later = []
    while (a := tl.next(DT_NS)) is not None:
        later.append((a.node.vehicle, a.kind))
        tl.finish(a, [])
    assert sorted(later) == [(0, "tick"), (1, "tick"), (2, "tick")]  # the undecided steps' deadlines only
