"""The lab's shell of the simulated time line: assembling a controller's answer to one activation."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np

from common.messages import ActivationPart, AgentMetrics, Command, PlanMessage
from common.nodes import Node
from lab_sim.modelled import ModelledShell

NODE = Node.agent(1)


def _part(seq: int, part: int = 0, last: bool = True, messages: int = 0, commands: int = 0, metrics: int = 0,
          begins: int = -1, empty: bool = False) -> ActivationPart:
    return ActivationPart(sender=1, step=3, seq=seq, part=part, last=last, empty=empty, messages=messages,
                          commands=commands, metrics=metrics, effort=float(seq), begins_step=begins)


def _msg(step: int) -> PlanMessage:
    return PlanMessage(sender=1, step=step, outer=0, round=0, phase=3, vehicle_ids=np.array([0, 1]),
                       plans=np.zeros((1, 16, 5)))


def _cmd(step: int) -> Command:
    return Command(sender=1, step=step, vehicle_id=1, start_time_ns=0, dt_ns=1, inputs=np.zeros((15, 2)))


def _metrics(step: int) -> AgentMetrics:
    return AgentMetrics(sender=1, step=step, computation_time_ns=0, solver_time_ns=0, sync_rounds=1, outer_iterations=1,
                        solver_failures=0, fallback=False, deadline_missed=False, inconsistency_m=0.0)


def test_an_answer_is_complete_only_with_its_last_part_and_everything_its_parts_count():
    shell = ModelledShell(SimpleNamespace(timeline=None))
    shell.take(NODE, "parts", _part(7, part=1, last=True, messages=1, commands=1, metrics=1, begins=4))
    assert shell._assemble(NODE, 7) is None  # what it counts has not arrived
    shell.take(NODE, "messages", _msg(3))
    shell.take(NODE, "messages", _msg(4))
    shell.take(NODE, "commands", _cmd(3))
    shell.take(NODE, "metrics", _metrics(3))
    assert shell._assemble(NODE, 7) is None  # part 0 (the end of step 3) is still missing
    shell.take(NODE, "parts", _part(7, part=0, last=False, messages=1, commands=1, metrics=1))
    assert shell._assemble(NODE, 7) is None  # part 1's command and metrics are missing
    shell.take(NODE, "commands", _cmd(4))
    shell.take(NODE, "metrics", _metrics(4))
    ending, begun = shell._assemble(NODE, 7)
    assert [m.step for m in ending.messages] == [3] and ending.result.metrics.step == 3 and ending.begins_step is None
    assert [m.step for m in begun.messages] == [4] and begun.result.commands[0].step == 4 and begun.begins_step == 4
    assert all(not v for v in shell.pending[NODE].values())  # all taken


def test_a_late_answer_to_an_activation_given_up_is_dropped_with_what_it_counts():
    shell = ModelledShell(SimpleNamespace(timeline=None))
    shell.take(NODE, "messages", _msg(2))  # activation 5's output, then its part: the lab had given up waiting
    shell.take(NODE, "parts", _part(5, messages=1))
    shell.take(NODE, "parts", _part(6, empty=True))
    assert shell._assemble(NODE, 6) == []  # 6 changed nothing
    assert all(not v for v in shell.pending[NODE].values())
    shell.take(NODE, "messages", _msg(3))
    shell.take(NODE, "parts", _part(8, messages=1))
    (part,) = shell._assemble(NODE, 8)
    assert [m.step for m in part.messages] == [3] and part.result is None and part.effort == 8.0
