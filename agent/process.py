"""The agent process: one per vehicle (or one central CMPC process), a thin shell around the core.

It opens its own Zenoh session (client of the lab's router at the run spec's endpoint, with its own
credential, multicast scouting off), declares a liveliness token, subscribes to its vehicle's state key and to the
per-link keys of its *current* coupling neighbours only (declared and undeclared as the graph
changes), and drives the same controller as ``scdmpc sim`` (:func:`agent.factory.make_controller`)
through the one interface of :mod:`agent.controller`: no branch on which controller it is.
Callbacks only enqueue; the main thread does the work. The session is closed
on every exit path; SIGTERM and SIGINT end the process cleanly, and so does the death of the
launcher (parent process).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import signal
import sys
import time
from dataclasses import replace
from typing import Any

from agent.committed import AlikeGate, CommittedAgent
from agent.controller import Controller, activate, advances_on, end_superseded, is_new_state_list
from agent.factory import make_controller
from common import codec, sanity
from common.access import Credential, user_of
from common.activation import KINDS, Activation, answer_deadline_ns
from common.config import fleet_modelled
from common.errors import CodecError, ConfigError, ScdmpcError
from common.keys import Keys
from common.messages import ActivationEvent, ActivationPart, PlanMessage, VehicleStates
from common.nodes import CENTRAL, Node
from common.runspec import RunSpec, process_input
from common.transport import Inbox, open_session, reliable_publisher, stamp_now


class _StartAborted(Exception):
    """Raised from the build's progress callback when the agent is told to stop while it starts."""


class AgentShell:
    """Wires one controller (an SCDMPC agent or the central CMPC) to Zenoh."""

    def __init__(self, spec: RunSpec, node: Node, credential: Credential | None = None, solvers: object | None = None):
        """solvers: the fleet's :class:`agent.protocol.SolverBank`, built already (an agent forked by
        :mod:`agent.forkhost`); None: this process builds its own."""
        self.spec, self.cfg, self.credential = spec, spec.cfg, credential
        self.solvers = solvers
        self.keys = Keys(spec.run_id)
        self.node = node
        self.inbox = Inbox.for_config(self.cfg.lab.agent_inbox_capacity, self.cfg.lab)
        self.malformed = 0
        self.stop = False
        self.parent_pid = os.getppid()
        self.link_subs: dict[int | str, Any] = {}
        self.direct = self.cfg.lab.network == "direct"
        self.limits = sanity.Limits.of(self.cfg, spec.scenario)
        self._link_pubs: dict[int, Any] = {}
        self.subscription_changes = 0
        self.core: Controller  # built in run(), once the session is open (see build)
        self.build_s = 0.0
        self.period_ns = int(self.cfg.controller.dt_s * self.cfg.lab.time_scale * 1e9)
        self._sent = True  # the current step's result has been sent (or there is no step yet)
        self._recv_ns = 0
        self.modelled = fleet_modelled(self.cfg)  # the lab's time line drives this agent (ActivationEvent)
        self.alike_gate: AlikeGate | None = None  # real time, committed variant: has it the time to solve alike?

    def _say(self, text: str) -> None:
        print(f"[agent {self.node.name} {time.strftime('%H:%M:%S')}] {text}", file=sys.stderr, flush=True)

    def build(self, session: Any) -> None:
        """Build the controller (its solvers: seconds to a minute), telling the launcher after each solver on the
        startup key, so that it waits for a slow start-up that progresses and not for one that hangs."""
        pub = session.declare_publisher(self.keys.startup(self.node))
        t0 = time.perf_counter()

        def on_built(done: int, total: int) -> None:
            if self.stop or os.getppid() != self.parent_pid:
                raise _StartAborted  # a stop (or the launcher's end) during start-up: do not build the rest
            pub.put(json.dumps({"built": done, "of": total}).encode())

        try:
            self.core = make_controller(self.spec.controller, self.node, self.spec.scenario.paths(self.cfg), self.cfg,
                                        solvers=self.solvers, on_built=on_built)
        finally:
            pub.undeclare()
        self.build_s = time.perf_counter() - t0
        if self.cfg.lab.clock == "realtime" and isinstance(self.core, CommittedAgent):
            self.alike_gate = self._alike_gate()
            self.core.alike_ready = self.alike_gate.ready

    def run(self) -> int:
        with open_session(self.spec.client_config(self.credential)) as session:
            self.session = session
            k = self.keys
            try:
                self.build(session)
            except _StartAborted:
                self._say("stopped while building the solvers")
                return 0
            state_sub = session.declare_subscriber(k.event(self.node) if self.modelled else k.state(self.node),
                                                   self.inbox.handler("event" if self.modelled else "state"))
            if self.direct and self.node.is_agent:
                self._subscribe(set())  # every link into this agent, before its token says it is up
            alive_sub = session.liveliness().declare_subscriber(k.all_agents_alive(), self.inbox.handler("alive"))
            # the lab's token: an agent started by hand (a restart) has no launcher to stop it when the run ends
            lab_sub = session.liveliness().declare_subscriber(k.lab_alive(), self.inbox.handler("lab"))
            self.pub_plan = reliable_publisher(session, k.egress(self.node)) if self.node.is_agent else None
            self.pub_metrics = reliable_publisher(session, k.metrics(self.node))
            self.pub_cmd = {j: reliable_publisher(session, k.command(j)) for j in self.core.vehicles}
            self.pub_part = reliable_publisher(session, k.part(self.node)) if self.modelled else None
            token = session.liveliness().declare_token(k.agent_alive(self.node))
            self._say(f"up (solvers built in {self.build_s:.2f} s), connected to {self.spec.endpoint}")
            try:
                self._loop()
            finally:
                token.undeclare()
                for sub in [state_sub, alive_sub, lab_sub, *self.link_subs.values()]:
                    with contextlib.suppress(Exception):
                        sub.undeclare()
        self._say(f"stopped (malformed messages dropped: {self.malformed}, inbox overflows: {self.inbox.overflows}, "
                  f"oversized messages dropped: {self.inbox.oversized})")
        return 0

    # -- main loop ----------------------------------------------------------------------------------
    def _loop(self) -> None:
        while not self.stop:
            if os.getppid() != self.parent_pid:
                self._say("launcher is gone; stopping")
                return
            item = self.inbox.get(0.05)
            if item is None:
                self._tick()
                continue
            kind, key, payload, sent, recv, sample_kind = item
            if kind == "event":
                self._on_event(key, payload)
                continue
            if kind == "state":
                self._on_state(key, payload, recv, sent)
            elif kind == "plan":
                self._on_plan(key, payload)
            elif kind == "alive" and "DELETE" in sample_kind and not self.modelled:  # modelled: the lab's time line
                self._on_lost(key)
            elif kind == "lab" and "DELETE" in sample_kind:
                self._say("the lab is gone (its liveliness token); stopping")
                return
            self._tick()

    def _on_event(self, key: str, payload: bytes) -> None:
        """Modelled timing: run one activation of the lab's time line (:func:`agent.controller.activate`) and send
        what each part produced, then the part itself (the lab charges it and sends it on). The commands go once:
        the lab's time line makes the WiFi copies."""
        try:
            ev = codec.decode(payload, ActivationEvent)
            if ev.kind not in KINDS:
                raise CodecError(f"an activation of kind {ev.kind!r}, expected one of {', '.join(KINDS)}")
            parts = activate(self.core, Activation(self.node, ev.kind, ev.start_ns, ev.payload.tobytes(),
                                                   ev.deadline_ns if ev.deadline_ns >= 0 else None, ev.step))
        except CodecError as exc:
            self._refused(key, str(exc))
            ev, parts = None, []
        step = self.core.status().step
        if not parts:
            self.pub_part.put(codec.encode(ActivationPart(  # type: ignore[union-attr]
                sender=int(self.node.wire), step=step, seq=ev.seq if ev is not None else -1, part=0, last=True,
                empty=True, messages=0, commands=0, metrics=0, effort=self.core.solver_effort)))
            return
        for n, part in enumerate(parts):
            if part.begins_step is not None:
                self._sent = False
            self._publish(part.messages)
            result, commands, metrics = part.result, 0, 0
            if result is not None and not self._sent:
                for cmd in result.commands:
                    self.pub_cmd[cmd.vehicle_id].put(codec.encode(cmd), attachment=stamp_now())
                self.pub_metrics.put(codec.encode(result.metrics), attachment=stamp_now())
                self._sent, commands, metrics = True, len(result.commands), 1
            self.pub_part.put(codec.encode(ActivationPart(  # type: ignore[union-attr]
                sender=int(self.node.wire), step=step, seq=ev.seq, part=n, last=n == len(parts) - 1,  # type: ignore[union-attr]
                empty=False, messages=len(part.messages), commands=commands, metrics=metrics, effort=part.effort,
                begins_step=-1 if part.begins_step is None else part.begins_step)))

    def _tick(self) -> None:
        """Let the protocol notice its deadline (not with modelled timing: the lab's time line says when)."""
        if self.modelled:
            return
        before = self.core.status()
        if before.decided or before.step < 0 or self._sent:
            return
        self._publish(self.core.advance(time.time_ns()))
        result = self.core.result
        if result is not None and result.metrics.deadline_missed:
            self._say(f"step {before.step}: deadline passed while waiting for {list(before.waiting_for)} "
                      f"(outer {before.outer}, {before.phase} round {before.round})")
        self._maybe_finish()

    def _on_state(self, key: str, payload: bytes, recv_ns: int, sent_ns: int | None = None) -> None:
        status = self.core.status()
        try:
            msg = codec.decode(payload, VehicleStates)
            if msg.sender == "lab" and not is_new_state_list(status, msg):
                return  # a copy or an overtaken list: dropped (a forged one goes on to be refused)
            problem = sanity.states_problem(msg, status.step, self.limits)
            if problem:
                raise CodecError(problem)
        except CodecError as exc:
            return self._refused(key, str(exc))
        ending = end_superseded(self.core, status)  # a newer state list came before this step ended
        if ending is not None:
            self._publish(ending)
            self._maybe_finish()
        self._recv_ns = recv_ns
        self._sent = False
        self._subscribe(set(self.core.neighbours_at(msg)))  # before solving, so neighbours' messages find us
        self._publish(self.core.begin_step(msg, self._deadline(msg.step, recv_ns, sent_ns)))
        self._maybe_finish()

    def _deadline(self, step: int, recv_ns: int, sent_ns: int | None) -> int:
        if self.cfg.lab.clock == "realtime" and (step > 0 or not self.cfg.lab.untimed_first_step):
            return answer_deadline_ns(self.period_ns, self.cfg.controller.deadline_fraction,
                                      recv_ns if sent_ns is None else sent_ns, recv_ns)
        return recv_ns + int(self.cfg.lab.step_timeout_s * 1e9)  # the lab waits, but a lost message must not stall us

    def _subscribe(self, neighbours: set[int]) -> None:
        """Listen on the links from the current neighbours (fabric). Direct mode: on every link into this agent, once,
        as there is no relay to hold a message for a receiver that subscribes late; senders put only on the links
        to their sub-graph, so it still hears only what is addressed to it."""
        if self.direct:
            if not self.link_subs:
                self.link_subs["*"] = self.session.declare_subscriber(f"{self.keys.prefix}/eth/*/{self.node.name}",
                                                                      self.inbox.handler("plan"))
            return
        for q in list(self.link_subs):
            if q not in neighbours:
                self.link_subs.pop(q).undeclare()
                self.subscription_changes += 1
        for q in sorted(neighbours - set(self.link_subs)):
            self.link_subs[q] = self.session.declare_subscriber(self.keys.link(q, self.node),
                                                                self.inbox.handler("plan"))
            self.subscription_changes += 1

    def _on_plan(self, key: str, payload: bytes) -> None:
        try:
            msg = codec.decode(payload, PlanMessage)
            ends = self.keys.link_ends(key)
            problem = sanity.plan_problem(msg, ends[0] if ends else None, self.core.status().step, self.limits)
            if problem:
                raise CodecError(problem)
            if msg.phase == 0 and (msg.plans.shape[1:] != (self.cfg.controller.horizon_steps + 1, 5)
                                   or len(msg.plans) != len(msg.vehicle_ids)):  # the codec refuses plans not 3-D
                raise CodecError(f"plans of shape {msg.plans.shape} for {len(msg.vehicle_ids)} vehicles")
        except CodecError as exc:
            return self._refused(key, str(exc))
        self._publish(self.core.receive(msg))  # an answer (a commit asked for again) goes out at once
        if advances_on(self.core.status(), msg):
            self._publish(self.core.advance(time.time_ns()))
            self._maybe_finish()

    def _refused(self, key: str, why: str) -> None:
        """A message that failed decoding or :mod:`common.sanity`: counted, the first ten logged, no effect."""
        self.malformed += 1
        if self.malformed <= 10:
            self._say(f"dropped a malformed message on {key}: {why}")

    def _on_lost(self, key: str) -> None:
        node = self.keys.node_of(key)
        status = self.core.status()
        if node is not None and node.is_agent and node.vehicle in status.neighbours and not status.decided:
            self._say(f"neighbour {node.vehicle} is gone; falling back for step {status.step}")
            self._publish(self.core.abort_step("neighbour lost"))
            self._maybe_finish()

    def _publish(self, messages: list[PlanMessage]) -> None:
        """To the fabric (the egress key), or in direct mode on the link to every other agent of the sub-graph."""
        for m in messages:
            payload = codec.encode(m)
            if not self.direct:
                self.pub_plan.put(payload, attachment=stamp_now())  # type: ignore[union-attr]
                continue
            for j in m.vehicle_ids.tolist():
                if j != self.node.vehicle and 0 <= j < self.spec.scenario.n:
                    if j not in self._link_pubs:
                        self._link_pubs[j] = reliable_publisher(self.session, self.keys.link(self.node, j))
                    self._link_pubs[j].put(payload, attachment=stamp_now())

    def _maybe_finish(self) -> None:
        """Send the step's commands and metrics once it is decided (once)."""
        result = self.core.result
        if result is None or self._sent:
            return
        for cmd in result.commands:
            payload = codec.encode(cmd)
            for _ in range(self.cfg.lab.wifi_copies):  # each copy on its own over the WiFi; the plant takes the first
                self.pub_cmd[cmd.vehicle_id].put(payload, attachment=stamp_now())
        elapsed = time.time_ns() - self._recv_ns  # from receiving the state to sending the command
        metrics = replace(result.metrics, computation_time_ns=int(elapsed))
        self.pub_metrics.put(codec.encode(metrics), attachment=stamp_now())
        self._sent = True
        self._observe_time(metrics.step, elapsed)
        if metrics.status != "ok":
            self._say(f"step {metrics.step}: {metrics.status}, fallback sent")

    def _alike_gate(self) -> AlikeGate:
        """Real time, committed variant: an agent on a crowded machine starts led (:meth:`RunSpec.crowded`)."""
        cc = self.cfg.controller
        if self.spec.crowded(self.node):
            self._say(f"{self.spec.colocated(self.node)} agents on this machine: my cluster is led, not solved alike, for "
                      f"the first {cc.committed_alike_holdoff_steps} steps (controller.committed_alike_agents_per_core)")
            return AlikeGate.held(cc.committed_alike_budget, cc.committed_alike_holdoff_steps)
        return AlikeGate(cc.committed_alike_budget, cc.committed_alike_holdoff_steps)

    def _observe_time(self, step: int, elapsed_ns: int) -> None:
        """Real time, committed variant: tell the controller whether it has the time to solve its cluster alike (its
        next commit says so), from how long this step took (an untimed first step does not count)."""
        gate, core = self.alike_gate, self.core
        if gate is None or not isinstance(core, CommittedAgent) or (step == 0 and self.cfg.lab.untimed_first_step):
            return
        was = gate.ready
        core.alike_ready = gate.observe(elapsed_ns, self.period_ns)
        if was and not gate.ready:
            self._say(f"step {step} took {elapsed_ns / 1e6:.0f} ms, over {gate.budget:.0%} of the "
                      f"{self.period_ns / 1e6:.0f} ms period: my cluster is led, not solved alike, for {gate.hold} steps "
                      f"(controller.committed_alike_budget)")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m agent", description="One SCDMPC agent (or the central CMPC) of a fleet run.")
    p.add_argument("--spec", required=True, help="run_spec.json written by scdmpc launch (the credential is read from "
                                                 "credentials/ beside it), or - to read the spec and the credential from "
                                                 "standard input (how the launcher starts it)")
    g = p.add_mutually_exclusive_group(required=True)
    g.add_argument("--id", type=int, help="vehicle / agent id")
    g.add_argument("--central", action="store_true", help="run the central CMPC controller")
    args = p.parse_args(argv)
    node = CENTRAL if args.central else Node.agent(args.id)
    try:
        if args.id is not None and args.id < 0:
            raise ConfigError(f"--id {args.id}: expected a vehicle id >= 0")
        spec, credential = process_input(args.spec, user_of(node))
        if args.id is not None and not 0 <= args.id < spec.scenario.n:
            raise ConfigError(f"--id {args.id}: expected 0..{spec.scenario.n - 1}")
        if args.central != (spec.controller == "cmpc"):
            raise ConfigError(f"the run's controller is {spec.controller}: expected "
                              f"{'--central' if spec.controller == 'cmpc' else '--id I'}")
    except ConfigError as exc:
        print(f"agent: error: {exc}", file=sys.stderr)
        return 2
    return run_agent(spec, node, credential)


def run_agent(spec: RunSpec, node: Node, credential: Credential | None, solvers: object | None = None) -> int:
    """Run one agent (or the central CMPC) until the run ends or SIGTERM / SIGINT; its exit status."""
    shell = AgentShell(spec, node, credential, solvers)

    def on_signal(signum: int, _frame: Any) -> None:
        shell.stop = True

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    try:
        return shell.run()
    except ScdmpcError as exc:  # the session could not be opened
        print(f"agent: error: {exc}", file=sys.stderr)
        return 2
