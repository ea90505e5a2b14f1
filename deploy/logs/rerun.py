"""``scdmpc rerun LOG --agent I [--steps A:B]``: re-execute an agent offline and check it against the log.

The log holds everything agent I received (its state lists on WiFi link i, its neighbours'
protocol messages on the Ethernet links q->i, in delivery order) and everything it sent (its
protocol messages, delivered or dropped, its commands and its metrics). The rerun builds the same
controller (:func:`agent.factory.make_controller`: the SCDMPC agent, or the central CMPC for
``--agent central``) and drives it through the same interface as the process shell: a state list begins a step, each
message is received and the protocol advanced. Wall-clock events of the run are inputs too: a
step the agent ended on its deadline, or aborted because a neighbour's liveliness token went, is
ended the same way at the same point, and so is a real-time agent's judgement of its time (whether it could solve its
cluster alike, which its commit of the step reports: ``PlanMessage.alike_ready``). A run with modelled timing (:mod:`lab_sim.modelled`) recorded the events
of its simulated time line instead (``P/timeline/<node>/event``): the rerun hands the controller those, in order,
through :func:`agent.controller.activate`, as the agent process did. Steps are re-executed from step 0 (warm starts carry over),
outputs are compared in the chosen range, and the first difference is reported with its step,
protocol round and field. Computation and solver times are not compared.
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np

from agent.committed import CommittedAgent
from agent.controller import Controller, activate, advances_on, end_superseded, is_new_state_list
from agent.factory import make_controller
from common.activation import Activation
from common.errors import ConfigError
from common.messages import (
    PHASE_ABORT,
    PHASE_COMMIT,
    RESEND_PHASES,
    ActivationEvent,
    AgentMetrics,
    Command,
    PlanMessage,
    VehicleStates,
)
from common.nodes import CENTRAL, Node
from deploy.logs.reader import LogError, RunLog, open_run_log

UNTIMED_METRICS = {"computation_time_ns", "solver_time_ns"}
ABORT_STATUSES = {"neighbour lost", "superseded"}


@dataclass
class Divergence:
    step: int
    where: str  # "message outer 0 phase 0 round 1", "command", "metrics"
    field: str
    recorded: Any
    rerun: Any

    def __str__(self) -> str:
        return f"step {self.step}, {self.where}, field {self.field}: recorded {self.recorded}, re-executed {self.rerun}"


@dataclass
class StepOutputs:
    messages: dict[tuple[int, int, int], PlanMessage] = field(default_factory=dict)
    variants: dict[tuple[int, int, int], list[PlanMessage]] = field(default_factory=dict)  # differing copies
    commands: dict[int, Command] = field(default_factory=dict)
    metrics: AgentMetrics | None = None


def _describe(value: Any) -> str:
    if isinstance(value, np.ndarray):
        return f"array{tuple(value.shape)}"
    return repr(value)


def _diff_fields(a: Any, b: Any, skip: set[str], tol: float) -> tuple[str, str, str] | None:
    """First differing field of two message dataclasses: (name, recorded, re-executed)."""
    for f in fields(a):
        if f.name in skip:
            continue
        x, y = getattr(a, f.name), getattr(b, f.name)
        if isinstance(x, np.ndarray) or isinstance(y, np.ndarray):
            x, y = np.asarray(x), np.asarray(y)
            if x.shape != y.shape:
                return f.name, f"shape {x.shape}", f"shape {y.shape}"
            same = np.array_equal(x, y) if tol == 0 else bool(np.allclose(x, y, rtol=0.0, atol=tol))
            if not same:
                diff = np.abs(x.astype(float) - y.astype(float))
                k = np.unravel_index(int(np.argmax(diff)), diff.shape)
                return f.name, f"{x[k]!r} at index {tuple(int(i) for i in k)}", f"{y[k]!r} (max abs difference {diff.max():.3g})"
        elif isinstance(x, float) and isinstance(y, float):
            if (x != y) if tol == 0 else abs(x - y) > tol:
                return f.name, repr(x), repr(y)
        elif x != y:
            return f.name, _describe(x), _describe(y)
    return None


def recorded_io(log: RunLog, node: Node) -> tuple[list[tuple[int, str, Any]], dict[int, StepOutputs]]:
    """Controller ``node``'s inputs as (delivery ns, kind, message) in order, and its outputs per step."""
    keys = log.keys
    inputs: list[tuple[int, str, Any]] = []
    outputs: dict[int, StepOutputs] = {}
    seen: set[bytes] = set()
    for m in log.messages:
        msg = m.message
        if msg is None:
            continue
        if isinstance(msg, VehicleStates) and m.topic == keys.state(node) and m.link == "wifi":
            inputs.append((m.log_ns, "state", msg))
        elif isinstance(msg, PlanMessage) and m.link in ("eth", "dropped") and node.is_agent:
            ends = keys.link_ends(m.topic)
            if ends and ends[1] == node.vehicle and m.link == "eth":  # delivered to the agent
                inputs.append((m.log_ns, "plan", msg))
            elif ends and ends[0] == node.vehicle:  # sent by the agent, delivered or not
                _add_output(outputs, msg, m, seen)
        elif isinstance(msg, Command) and m.link in ("wifi", "dropped") and msg.sender == node.wire:
            outputs.setdefault(msg.step, StepOutputs()).commands[msg.vehicle_id] = msg
        elif isinstance(msg, AgentMetrics) and m.topic == keys.metrics(node) and m.link == "sim":
            outputs.setdefault(msg.step, StepOutputs()).metrics = msg
    return inputs, outputs


def _add_output(outputs: dict[int, StepOutputs], msg: PlanMessage, m: Any, seen: set[bytes]) -> None:
    if m.data in seen or msg.phase in RESEND_PHASES:  # the same message relayed to several neighbours; an answer
        return  # to a request (the network's doing, not the step's) or a request (its step is the one asked about)
    seen.add(m.data)
    out = outputs.setdefault(msg.step, StepOutputs())
    key = (msg.outer, msg.phase, msg.round)
    out.messages.setdefault(key, msg)
    if out.messages[key] is not msg:  # the copies relayed to different neighbours differ: check each
        out.variants.setdefault(key, []).append(msg)


def _compare_step(step: int, rec: StepOutputs, ours: StepOutputs, tol: float) -> Divergence | None:
    for key in sorted(set(rec.messages) | set(ours.messages)):
        where = f"protocol message outer {key[0]} phase {key[1]} round {key[2]}"
        if key not in rec.messages:
            return Divergence(step, where, "(message)", "not sent", "sent")
        if key not in ours.messages:
            return Divergence(step, where, "(message)", "sent", "not sent")
        for variant in [rec.messages[key], *rec.variants.get(key, [])]:
            d = _diff_fields(variant, ours.messages[key], set(), tol)
            if d:
                return Divergence(step, where, *d)
    for vid in sorted(set(rec.commands) | set(ours.commands)):
        if vid not in rec.commands or vid not in ours.commands:
            return Divergence(step, f"command for vehicle {vid}", "(command)",
                              "sent" if vid in rec.commands else "not in the log", "sent" if vid in ours.commands else "not sent")
        d = _diff_fields(rec.commands[vid], ours.commands[vid], set(), tol)
        if d:
            return Divergence(step, f"command for vehicle {vid}", *d)
    if rec.metrics is not None and ours.metrics is not None:
        d = _diff_fields(rec.metrics, ours.metrics, UNTIMED_METRICS, tol)
        if d:
            return Divergence(step, "metrics", *d)
    elif (rec.metrics is None) != (ours.metrics is None):
        return Divergence(step, "metrics", "(metrics)", "present" if rec.metrics else "not in the log",
                          "present" if ours.metrics else "not produced")
    return None


@dataclass
class RerunResult:
    agent: str
    steps_run: int
    steps_compared: int
    messages_compared: int
    divergence: Divergence | None
    notes: list[str]


class _Rerun:
    """Drives one controller over its recorded inputs, as the process shell does, and collects its outputs."""

    def __init__(self, log: RunLog, node: Node, recorded: dict[int, StepOutputs], steps: tuple[int, int], tol: float):
        self.recorded, self.tol = recorded, tol
        self.lo, self.hi = steps
        self.ctrl: Controller = make_controller(log.controller, node, log.scenario.paths(log.cfg), log.cfg)
        self.ours: dict[int, StepOutputs] = {}
        self.compared = self.messages = self.steps_run = 0
        self.current = -1

    def collect(self, out: list[PlanMessage], result: Any = False) -> None:
        """Keep what the controller sent in the current step, and its result once there (``result``: the one it
        had then, default: its result now)."""
        box = self.ours.setdefault(self.current, StepOutputs())
        for m in out:
            if len(m.vehicle_ids) > 1 and m.phase not in RESEND_PHASES:  # a message for nobody is not relayed
                box.messages[(m.outer, m.phase, m.round)] = m
        result = self.ctrl.result if result is False else result
        if result is not None and box.metrics is None:
            for cmd in result.commands:
                box.commands[cmd.vehicle_id] = cmd
            box.metrics = result.metrics

    def wall_events(self) -> None:
        """End the current step the way the run did on a wall-clock event (deadline, lost neighbour).

        The run's agent sent some rounds' messages and then gave up; the rerun gives up as soon as
        it has sent the same ones (inputs it buffered meanwhile change nothing it reports).
        """
        if self.current < 0 or self.ctrl.result is not None:
            return
        rec = self.recorded.get(self.current)
        if rec is None or rec.metrics is None:
            return
        status = rec.metrics.status
        if status != "deadline" and status not in ABORT_STATUSES:
            return
        sent = set(self.ours.get(self.current, StepOutputs()).messages)
        # what the agent sends when it gives up (the paper variant's abort notice, the committed variant's
        # commit of its kept plan) comes from the event itself, not before it
        given_up = (PHASE_ABORT, PHASE_COMMIT) if status == "deadline" else (PHASE_ABORT,)
        if not {k for k in rec.messages if k[1] not in given_up} <= sent:
            return
        # a step that ended on its deadline began with deadline 0: it has passed
        self.collect(self.ctrl.advance(now_ns=1) if status == "deadline" else self.ctrl.abort_step(status))

    def check(self, step: int) -> Divergence | None:
        if not self.lo <= step < self.hi:
            return None
        self.compared += 1
        rec, mine = self.recorded.get(step, StepOutputs()), self.ours.get(step, StepOutputs())
        self.messages += len(mine.messages) + len(mine.commands)
        return _compare_step(step, rec, mine, self.tol)

    def state_list(self, msg: VehicleStates) -> Divergence | None:
        """A state list ends the current step (superseded if undecided) and begins the next."""
        if self.current >= 0:
            ending = end_superseded(self.ctrl, self.ctrl.status())
            if ending is not None:
                self.collect(ending)
            d = self.check(self.current)
            if d:
                return d
        self.current = msg.step
        self.steps_run += 1
        rec = self.recorded.get(self.current)
        timed_out = rec is not None and rec.metrics is not None and rec.metrics.status == "deadline"
        commit = next((m for k, m in rec.messages.items() if k[1] == PHASE_COMMIT), None) if rec is not None else None
        if commit is not None and isinstance(self.ctrl, CommittedAgent):
            self.ctrl.alike_ready = commit.alike_ready  # a real-time shell's judgement of its time, as the run's agent had it
        self.collect(self.ctrl.begin_step(msg, 0 if timed_out else None))
        self.wall_events()
        return None

    def run(self, inputs: list[tuple[int, str, Any]]) -> Divergence | None:
        for _t_ns, kind, msg in inputs:
            self.wall_events()
            if kind == "state":
                if msg.step >= self.hi:
                    break
                if not is_new_state_list(self.ctrl.status(), msg):
                    continue  # a copy or an overtaken list, as in the shells
                d = self.state_list(msg)
                if d:
                    return d
            else:
                self.ctrl.receive(msg)  # its answers (commits sent again) are not compared: see _add_output
                if advances_on(self.ctrl.status(), msg):  # as the shell
                    self.collect(self.ctrl.advance())
        self.wall_events()
        return self.check(self.current) if 0 <= self.current < self.hi else None

    def run_events(self, node: Node, events: list[ActivationEvent]) -> Divergence | None:
        """Modelled timing: the recorded events of the time line, each run as the agent process ran it."""
        for ev in events:
            if ev.kind == "state" and ev.step >= self.hi:
                break
            act = Activation(node, ev.kind, ev.start_ns, ev.payload.tobytes(), ev.deadline_ns if ev.deadline_ns >= 0 else None,
                             ev.step)
            for part in activate(self.ctrl, act):
                if part.begins_step is not None:
                    if self.current >= 0 and (d := self.check(self.current)):
                        return d
                    self.current = part.begins_step
                    self.steps_run += 1
                self.collect(part.messages, part.result)
        return self.check(self.current) if 0 <= self.current < self.hi else None


def rerun(log: RunLog, node: Node, steps: tuple[int, int] | None = None, tol: float = 0.0) -> RerunResult:
    """Re-execute controller ``node`` (an agent, or CENTRAL for CMPC) on its recorded inputs; see module docstring."""
    n = log.scenario.n
    if (node == CENTRAL) != (log.controller == "cmpc") or (node.is_agent and not 0 <= node.vehicle < n):
        expected = "--agent central" if log.controller == "cmpc" else f"--agent 0..{n - 1}"
        raise ConfigError(f"--agent {node.name}: the run's controller is {log.controller} with {n} vehicles "
                          f"(use {expected})")
    inputs, recorded = recorded_io(log, node)
    events = [m.message for m in log.messages if m.topic == log.keys.event(node) and isinstance(m.message, ActivationEvent)]
    if not inputs:
        raise LogError(f"{log.path}: no state list delivered to {node} is in the log")
    r = _Rerun(log, node, recorded, steps if steps is not None else (0, 1 << 62), tol)
    divergence = r.run_events(node, events) if events else r.run(inputs)
    notes = list(log.notes)
    if r.compared == 0 and divergence is None:
        notes.append(f"no step of the range {r.lo}:{r.hi} is in the log")
    return RerunResult(_name(node), r.steps_run, r.compared, r.messages, divergence, notes)


def _name(node: Node) -> str:
    return "central" if node == CENTRAL else f"agent {node.vehicle}"


def parse_steps(text: str) -> tuple[int, int]:
    try:
        a, b = text.split(":", 1)
        lo = int(a) if a else 0
        hi = int(b) if b else 1 << 62
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected A:B (steps A to B-1, either may be empty), got {text!r}") from None
    if lo < 0 or hi <= lo:
        raise argparse.ArgumentTypeError(f"expected 0 <= A < B, got {text!r}")
    return lo, hi


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("log", type=Path, help="a run.mcap file")
    p.add_argument("--agent", required=True, help="agent id, or `central` for a CMPC run")
    p.add_argument("--steps", type=parse_steps, default=None, metavar="A:B",
                   help="compare steps A..B-1 (re-execution always starts at step 0; default: all)")
    p.add_argument("--tolerance", type=float, default=0.0, metavar="ABS",
                   help="absolute tolerance for numbers (default 0: bit for bit, as on the machine that recorded)")


def cmd_rerun(args: argparse.Namespace) -> int:
    node = Node.parse(args.agent)
    if node is None or not (node.is_agent or node == CENTRAL):
        raise ConfigError(f"--agent: expected an agent id or central, got {args.agent!r}")
    try:
        log = open_run_log(args.log)
        result = rerun(log, node, args.steps, args.tolerance)
    except LogError as exc:
        print(f"scdmpc rerun: error: {exc}", file=sys.stderr)
        return 2
    for note in result.notes:
        print(f"note: {note}", file=sys.stderr)
    if result.divergence is None:
        print(f"{result.agent}: {result.steps_run} steps re-executed, {result.steps_compared} compared "
              f"({result.messages_compared} messages and commands): identical to the log")
        return 0
    print(f"{result.agent}: DIVERGES at {result.divergence}")
    return 1
