"""``scdmpc rerun LOG --agent I [--steps A:B]``: re-execute an agent offline and check it against the log.

The log holds everything agent I received (its state lists on WiFi link i, its neighbours'
protocol messages on the Ethernet links q->i, in delivery order) and everything it sent (its
protocol messages, delivered or dropped, its commands and its metrics). The rerun builds the same
:class:`agent.protocol.ScdmpcAgent` (or :class:`agent.cmpc.CentralController` for
``--agent central``) and drives it like the process shell does: a state list begins a step, each
message is received and the protocol advanced. Wall-clock events of the run are inputs too: a
step the agent ended on its deadline, or aborted because a neighbour's liveliness token went, is
ended the same way at the same point. Steps are re-executed from step 0 (warm starts carry over),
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

from common.errors import ConfigError
from common.messages import PHASE_ABORT, AgentMetrics, Command, PlanMessage, VehicleStates
from deploy.mcaplog import LogError
from deploy.report import RunLog, open_run_log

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


def recorded_io(log: RunLog, agent: int | None) -> tuple[list[tuple[int, str, Any]], dict[int, StepOutputs]]:
    """Agent ``agent``'s (None: central) inputs as (delivery ns, kind, message) in order, and its outputs per step."""
    keys = log.keys
    name = "central" if agent is None else str(agent)
    inputs: list[tuple[int, str, Any]] = []
    outputs: dict[int, StepOutputs] = {}
    seen: set[bytes] = set()
    for m in log.messages:
        msg = m.message
        if msg is None:
            continue
        if isinstance(msg, VehicleStates) and m.topic == keys.state(name) and m.link == "wifi":
            inputs.append((m.log_ns, "state", msg))
        elif isinstance(msg, PlanMessage) and m.link in ("eth", "dropped") and agent is not None:
            ends = keys.link_ends(m.topic)
            if ends and ends[1] == agent and m.link == "eth":  # delivered to the agent
                inputs.append((m.log_ns, "plan", msg))
            elif ends and ends[0] == agent:  # sent by the agent, delivered or not
                _add_output(outputs, msg, m, seen)
        elif isinstance(msg, Command) and m.link in ("wifi", "dropped") and msg.sender == (-1 if agent is None else agent):
            outputs.setdefault(msg.step, StepOutputs()).commands[msg.vehicle_id] = msg
        elif isinstance(msg, AgentMetrics) and m.topic == keys.metrics(name) and m.link == "sim":
            outputs.setdefault(msg.step, StepOutputs()).metrics = msg
    return inputs, outputs


def _add_output(outputs: dict[int, StepOutputs], msg: PlanMessage, m: Any, seen: set[bytes]) -> None:
    if m.data in seen:  # the same message relayed to several neighbours
        return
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


def rerun(log: RunLog, agent: int | None, steps: tuple[int, int] | None = None, tol: float = 0.0) -> RerunResult:
    """Re-execute agent ``agent`` (None: the central controller) on its recorded inputs; see module docstring."""
    from agent.cmpc import CentralController
    from agent.protocol import ScdmpcAgent, SolverBank
    from common.model import VehicleModel

    cfg, n = log.cfg, log.scenario.n
    central = agent is None
    if central != (log.controller == "cmpc"):
        raise ConfigError(f"--agent {'central' if central else agent}: the run's controller is {log.controller} "
                          f"(use {'--agent central' if log.controller == 'cmpc' else '--agent 0..' + str(n - 1)})")
    if not central and not 0 <= agent < n:  # type: ignore[operator]
        raise ConfigError(f"--agent {agent}: the run has agents 0..{n - 1}")
    inputs, recorded = recorded_io(log, agent)
    if not inputs:
        raise LogError(f"{log.path}: no state list delivered to agent {'central' if central else agent} is in the log")
    lo, hi = steps if steps is not None else (0, 1 << 62)
    paths = log.scenario.paths(cfg)
    notes = list(log.notes)
    if central:
        ctrl = CentralController(paths, cfg)
    else:
        bank = SolverBank(VehicleModel(cfg.vehicle), cfg)
        bank.prebuild(min(n, cfg.coupling.max_degree + 1))
        core = ScdmpcAgent(agent, paths, cfg, bank)  # type: ignore[arg-type]
    ours: dict[int, StepOutputs] = {}
    compared = messages = run = 0
    current = -1

    def collect(step: int, out: list[PlanMessage]) -> None:
        box = ours.setdefault(step, StepOutputs())
        for m in out:
            if len(m.vehicle_ids) > 1:  # a message for nobody is not relayed, so not in the log
                box.messages[(m.outer, m.phase, m.round)] = m

    def finish_if_done(step: int) -> None:
        if not central and core.result is not None and ours.setdefault(step, StepOutputs()).metrics is None:
            box = ours[step]
            box.commands[core.result.command.vehicle_id] = core.result.command
            box.metrics = core.result.metrics

    def wall_events() -> None:
        """End the current step the way the run did on a wall-clock event (deadline, lost neighbour).

        The run's agent sent some rounds' messages and then gave up; the rerun gives up as soon as
        it has sent the same ones (inputs it buffered meanwhile change nothing it reports).
        """
        if central or current < 0 or core.result is not None:
            return
        rec = recorded.get(current)
        if rec is None or rec.metrics is None:
            return
        status = rec.metrics.status
        if status != "deadline" and status not in ABORT_STATUSES:
            return
        sent = set(ours.get(current, StepOutputs()).messages)
        if not {k for k in rec.messages if k[1] != PHASE_ABORT} <= sent:
            return
        if status == "deadline":
            collect(current, core.advance(now_ns=1))  # the step began with deadline 0: it has passed
        else:
            collect(current, core.abort_step(status))
        finish_if_done(current)

    def check(step: int) -> Divergence | None:
        nonlocal compared, messages
        if not lo <= step < hi:
            return None
        compared += 1
        rec, mine = recorded.get(step, StepOutputs()), ours.get(step, StepOutputs())
        messages += len(mine.messages) + len(mine.commands)
        return _compare_step(step, rec, mine, tol)

    for _t_ns, kind, msg in inputs:
        wall_events()
        if kind == "state":
            if msg.step >= hi:
                break
            if current >= 0:
                if not central and core.result is None:
                    collect(current, core.abort_step("superseded"))
                    finish_if_done(current)
                d = check(current)
                if d:
                    return RerunResult(_name(agent), run, compared, messages, d, notes)
            current = msg.step
            run += 1
            if central:
                results = ctrl.step(msg)
                box = ours.setdefault(current, StepOutputs())
                for r in results:
                    box.commands[r.command.vehicle_id] = r.command
                box.metrics = results[0].metrics
                continue
            rec = recorded.get(current)
            timed_out = rec is not None and rec.metrics is not None and rec.metrics.status == "deadline"
            collect(current, core.begin_step(msg, 0 if timed_out else None))
            finish_if_done(current)
            wall_events()
        elif not central:
            core.receive(msg)
            if core.result is None and msg.step == core.step:
                collect(current, core.advance())
                finish_if_done(current)
    wall_events()
    if current >= 0 and current < hi:
        d = check(current)
        if d:
            return RerunResult(_name(agent), run, compared, messages, d, notes)
    if compared == 0:
        notes.append(f"no step of the range {lo}:{hi} is in the log")
    return RerunResult(_name(agent), run, compared, messages, None, notes)


def _name(agent: int | None) -> str:
    return "central" if agent is None else f"agent {agent}"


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
    if args.agent == "central":
        agent = None
    elif args.agent.isdigit():
        agent = int(args.agent)
    else:
        raise ConfigError(f"--agent: expected an agent id or central, got {args.agent!r}")
    try:
        log = open_run_log(args.log)
        result = rerun(log, agent, args.steps, args.tolerance)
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
