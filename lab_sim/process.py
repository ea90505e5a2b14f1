"""The lab simulator process: a thin Zenoh and wall-clock shell around the lab core.

It hosts the Zenoh router of the fleet (agents connect to it as clients, each with its own
credential; the router applies the run's access-control list, :mod:`common.access`), so every
message passes through this process. Zenoh callbacks only put raw samples into one bounded inbox; one thread
does the rest in order: it hands messages to the :class:`~lab_sim.core.Relay` and the
:class:`~lab_sim.core.LabCore`, schedules the typed deliveries they return on the wall clock,
records every delivered or dropped message, and runs the step clock (:mod:`lab_sim.clock`).

* **WiFi** - link ``wifi:i`` delays/drops the state list to agent i and agent i's commands to
  the plant.
* **Ethernet fabric** - each message an agent publishes on its egress key goes to every other
  agent of its sub-graph (the message's ``vehicle_ids``) over link ``eth:q->j``, after the link's
  delay, on key ``P/eth/q/j``. A receiver that has not yet subscribed (it learns its neighbours
  from the same state list) gets the message as soon as it subscribes, within one period; after
  that the message counts as dropped (``unmatched``). In direct mode (``lab.network = direct``) the
  agents put on the link keys themselves; the lab only hears and records those messages.
* **recorder** - every delivered message with send and delivery stamps, dropped ones apart,
  ground truth, step records, metrics, netem changes, derived Foxglove channels.

Malformed messages and messages that fail :mod:`common.sanity` on any key are counted, recorded and
dropped. The vehicle of an agent whose liveliness token disappears is marked uncontrolled in the
state list and drives the plan it follows to its end (:class:`~lab_sim.plant.Plant`).
"""

from __future__ import annotations

import contextlib
import heapq
import itertools
import os
import sys
import threading
import time
from typing import Any

import zenoh

from common import codec
from common.access import Credential, acl_rules, dictionary_file
from common.config import fleet_modelled, fleet_timing
from common.errors import CodecError
from common.keys import Keys
from common.messages import AgentMetrics, Command, PlanMessage
from common.nodes import CENTRAL, LAB, Node, controller_nodes
from common.runspec import RunSpec
from common.transport import STAMP, Inbox, open_session, reliable_publisher, session_config, viewer_publisher
from lab_sim import clock
from lab_sim.core import CommandDelivery, Delivery, Dropped, LabCore, PlanDelivery, Relay, StateDelivery, lab_summary
from lab_sim.modelled import ModelledShell
from lab_sim.netem import NetemService
from lab_sim.network import MALFORMED_KEYS, NetworkModel, eth_link
from lab_sim.recorder import McapRecorder
from lab_sim.timeline import Timeline

MALFORMED_RECORD_BYTES = 256  # of a malformed payload, recorded (the log grows at most this much per message)


class LabProcess:
    """One lab run; :meth:`run` returns the summary when the scenario is over or a stop was requested."""

    def __init__(self, spec: RunSpec, listen: str, credential: Credential | None = None):
        self.spec, self.cfg, self.listen, self.credential = spec, spec.cfg, listen, credential
        self.keys = Keys(spec.run_id)
        self.core = LabCore(self.cfg, spec.scenario, spec.controller, keep_steps=False)
        self.relay = Relay(NetworkModel(self.cfg.network))
        # modelled timing in the simulated clock: the lab runs the simulated time line, and its relay is the time line's
        self.timeline: Timeline | None = None
        if fleet_modelled(self.cfg):
            self.timeline = Timeline(self.core, self.cfg, controller_nodes(spec.controller, spec.scenario.n), keep_log=True)
            self.relay = self.timeline.relay
        self.modelled = ModelledShell(self) if self.timeline is not None else None
        self.inbox = Inbox.for_config(self.cfg.lab.inbox_capacity, self.cfg.lab)
        self.events: list[tuple[int, int, Delivery]] = []  # (due wall ns, seq, delivery) heap
        self._seq = itertools.count()
        self.started = threading.Event()
        self.start_waits = 0  # "wait" controls: the launcher still brings agents up (each restarts the start timeout)
        self.stop_requested = False
        self.foreign = 0  # messages from other processes on the keys only the lab publishes on
        self.stopped_early: dict[str, Any] | None = None  # who asked the run to stop, at which step
        self.parent_pid = os.getppid()
        self._pubs: dict[str, Any] = {}
        self.realtime_t0_ns: int | None = None  # wall time of simulated t = 0 (real time, once started)
        self.stepping_s = 0.0  # wall seconds from the start signal to the run's end

    def say(self, text: str) -> None:
        print(f"[lab {time.strftime('%H:%M:%S')}] {text}", file=sys.stderr, flush=True)

    def pub(self, key: str) -> Any:
        if key not in self._pubs:
            self._pubs[key] = reliable_publisher(self.session, key)
        return self._pubs[key]

    # -- run ------------------------------------------------------------------------------------------
    def run(self) -> dict[str, Any]:
        meta = {"config": self.cfg.to_dict(), "scenario": self.spec.scenario.to_dict(), "run_id": self.spec.run_id,
                "controller": self.spec.controller, "clock": self.cfg.lab.clock, "time_scale": self.cfg.lab.time_scale}
        self.recorder: McapRecorder | None = None
        try:
            with open_session(self.router_config()) as session:
                # the log is opened once the router is up: a lab that cannot start leaves any file there alone
                self.recorder = McapRecorder(self.spec.out_dir / "run.mcap", meta)
                self.session = session
                k = self.keys
                subs = [session.declare_subscriber(key, self.inbox.handler(kind)) for kind, key in
                        (("plan", k.all_egress()), ("command", k.all_commands()), ("metrics", k.all_metrics()),
                         ("control", k.control()), *((("part", k.all_parts()),) if self.modelled else ()))]
                if self.cfg.lab.network == "direct":  # the agents send to each other: the lab listens and records
                    subs.append(session.declare_subscriber(k.all_links(), self.inbox.handler("direct")))
                subs.append(session.liveliness().declare_subscriber(k.all_agents_alive(), self.inbox.handler("alive"),
                                                                    history=True))
                # keys only the lab publishes on: anything there from another process is a forgery, recorded. Not the
                # links: a subscriber of the lab's own would make every link look subscribed (the matching status of
                # a delivery); there access control refuses a forger, and the receiving agent checks the sender.
                subs += [session.declare_subscriber(key, self.inbox.handler("foreign"), allowed_origin=zenoh.Locality.REMOTE)
                         for key in (f"{k.prefix}/wifi/*/state", k.all_events(), k.progress(), k.step_record(), k.truth())]
                self.netem = NetemService(session, k.netem(), self.relay.network,
                                          emulated_eth=self.cfg.lab.network == "fabric")
                self.viewer_pub = viewer_publisher(session, k.step_record())
                token = session.liveliness().declare_token(k.lab_alive())
                self.say(f"router on {self.listen}, run {self.spec.run_id}, {self.core.n} vehicles, "
                         f"{self.spec.controller}, clock {self.cfg.lab.clock}, timing {fleet_timing(self.cfg)}")
                try:
                    clock.run(self)
                finally:
                    token.undeclare()
                    for sub in subs:
                        with contextlib.suppress(Exception):
                            sub.undeclare()
        finally:
            if self.recorder is not None:
                self.recorder.close()
        self.relay.stats.dropped["inbox_full"] = self.inbox.overflows
        self.relay.stats.dropped["oversized"] = self.inbox.oversized
        summary = lab_summary(self.core.metrics, self.spec.scenario.seed, clock=self.cfg.lab.clock,
                              time_scale=self.cfg.lab.time_scale, lost=sorted(self.core.lost), stats=self.relay.stats,
                              network=self.relay.network.cfg, recorded_messages=self.recorder.messages,
                              losses=self.core.losses, timing=fleet_timing(self.cfg))
        summary["stopped_early"] = self.stopped_early
        summary["foreign_messages"] = self.foreign
        return summary

    def router_config(self) -> Any:
        """The router: authenticating every client against the run's credentials and applying the run's access
        control list (:mod:`common.access`), unless the run was made without access control."""
        if not self.cfg.lab.access_control:
            return session_config("router", listen=[self.listen], lease_s=self.cfg.lab.lease_s)
        acl = acl_rules(self.keys, controller_nodes(self.spec.controller, self.spec.scenario.n),
                        direct=self.cfg.lab.network == "direct")
        return session_config("router", listen=[self.listen], credential=self.credential,
                              users=dictionary_file(self.spec.out_dir), acl=acl, lease_s=self.cfg.lab.lease_s)

    def request_stop(self, by: str) -> None:
        """End the run after the current step; the summary says who asked (``stopped_early``)."""
        if not self.stop_requested:
            self.stopped_early = {"by": by, "step": self.core.step}
        self.stop_requested = True

    def sim_now_ns(self) -> int:
        if self.realtime_t0_ns is None:
            return self.core.sim_now_ns
        return int((time.time_ns() - self.realtime_t0_ns) / self.cfg.lab.time_scale)

    # -- the event pump ------------------------------------------------------------------------------
    def pump(self, until_ns: int) -> None:
        """Handle inbox samples and due deliveries until wall time until_ns (or a stop)."""
        while True:
            now = time.time_ns()
            while self.events and self.events[0][0] <= now:
                self._deliver(heapq.heappop(self.events)[2])
            self.housekeeping()
            if now >= until_ns or self.stop_requested:
                return
            wait_ns = min(until_ns, self.events[0][0]) - now if self.events else until_ns - now
            item = self.inbox.get(wait_ns / 1e9)
            if item is not None:
                self._handle(*item)

    def housekeeping(self) -> None:
        """Between messages: serve link changes (``scdmpc netem``) and notice the launcher's end."""
        for change in self.netem.serve(self.sim_now_ns()):
            self.say(f"netem: {change['change']}")
            self.recorder.write_json(self.keys.netem(), change, schema="scdmpc.NetemChange", log_ns=change["time_ns"],
                                     src="netem", dst="lab")
        if os.getppid() != self.parent_pid:
            self.say("launcher is gone; stopping")
            self.request_stop("the launcher is gone")

    def _handle(self, kind: str, key: str, payload: bytes, sent_ns: int | None, recv: int, sample_kind: str) -> None:
        sent = sent_ns if sent_ns is not None else recv
        if kind == "alive":
            node = self.core.node_of(self.keys.node_of(key))
            if node is not None and "DELETE" in sample_kind:
                if self.core.agent_lost(node):
                    self.say(f"agent {node.name} is gone (liveliness token lost) at step {self.core.step}; its vehicle brakes")
            elif node is not None and self.core.agent_up(node):
                self.say(f"agent {node.name} is back (liveliness token) at step {self.core.step}; re-admitted")
        elif kind == "control":
            text = payload.decode(errors="replace").strip()
            if text == "start":
                self.started.set()
            elif text == "wait":  # the launcher still waits for agents that build their solvers
                self.start_waits += 1
            elif text == "stop":
                self.request_stop("a stop on the control key")
            else:
                self.malformed(key, f"unknown control {text[:40]!r}", payload, recv, recv)
        elif kind == "foreign":
            self.foreign += 1
            self.malformed(key, "published by a process other than the lab (a forgery)", payload, sent, recv)
        elif kind == "plan":
            self._on_plan(key, payload, sent, recv)
        elif kind == "direct":
            self._on_direct(key, payload, sent, recv)
        elif kind == "command":
            self._on_command(key, payload, sent, recv)
        elif kind == "metrics":
            self._on_metrics(key, payload, sent, recv)
        elif kind == "part" and self.modelled is not None:
            self.modelled.on_part(key, payload, sent, recv)

    def _on_plan(self, key: str, payload: bytes, sent: int, recv: int) -> None:
        src = self.keys.agent_of(key)
        try:
            msg = codec.decode(payload, PlanMessage)
        except CodecError as exc:
            return self.malformed(key, str(exc), payload, sent, recv)
        problem = self.core.plan_problem(src, msg)
        if problem:
            return self.malformed(key, problem, payload, sent, recv)
        if self.modelled is not None:
            return self.modelled.take(Node.agent(src), "messages", msg)  # type: ignore[arg-type]
        self.schedule(self.relay.fabric(src, msg.vehicle_ids.tolist(), self.core.n, payload, sent, recv), recv)

    def _on_direct(self, key: str, payload: bytes, sent: int, recv: int) -> None:
        """Direct mode: agent q's message to agent j on link key ``P/eth/q/j``, heard on its way; recorded with its
        send stamp and the lab's receive time, and counted as relayed (the receiving agent checks it itself)."""
        ends = self.keys.link_ends(key)
        try:
            msg = codec.decode(payload, PlanMessage)
        except CodecError as exc:
            return self.malformed(key, str(exc), payload, sent, recv)
        problem = self.core.plan_problem(ends[0] if ends else None, msg)
        if problem is None and (ends is None or not 0 <= ends[1] < self.core.n or ends[1] not in msg.vehicle_ids):
            problem = f"a message of sub-graph {msg.vehicle_ids.tolist()[:8]} on the link to {ends and ends[1]}"
        if problem:
            return self.malformed(key, problem, payload, sent, recv)
        src, dst = Node.agent(ends[0]), Node.agent(ends[1])  # type: ignore[index]
        d = PlanDelivery(eth_link(ends[0], ends[1]), src, dst, payload, sent, recv)  # type: ignore[index]
        self.relay.delivered(d, recv)
        self.recorder.write(key, payload, link=d.kind, src=src.path, dst=dst.path, publish_ns=sent, log_ns=recv)  # type: ignore[union-attr]

    def _on_command(self, key: str, payload: bytes, sent: int, recv: int) -> None:
        try:
            cmd = codec.decode(payload, Command)
        except CodecError as exc:
            return self.malformed(key, str(exc), payload, sent, recv)
        problem = self.core.command_problem(self.keys.agent_of(key), cmd)
        if problem:
            return self.malformed(key, problem, payload, sent, recv)
        if self.modelled is not None:
            owner = CENTRAL if self.spec.controller == "cmpc" else Node.agent(cmd.vehicle_id)
            return self.modelled.take(owner, "commands", cmd)
        self.schedule([self.relay.command(cmd, payload, sent, recv)], recv)

    def _on_metrics(self, key: str, payload: bytes, sent: int, recv: int) -> None:
        node = self.keys.node_of(key)
        try:
            m = codec.decode(payload, AgentMetrics)
        except CodecError as exc:
            return self.malformed(key, str(exc), payload, sent, recv)
        problem = self.core.metrics_problem(node, m)
        if problem:
            return self.malformed(key, problem, payload, sent, recv)
        if self.modelled is not None:
            return self.modelled.take(node, "metrics", m)  # type: ignore[arg-type]
        self.core.add_metrics(node, m)  # type: ignore[arg-type]
        self.recorder.write(key, payload, link="sim", src=node.path, dst="lab", publish_ns=sent, log_ns=recv)  # type: ignore[union-attr]

    def malformed(self, key: str, why: str, payload: bytes, sent: int, recv: int) -> None:
        """Count and record (link ``dropped``, kind ``malformed``; the payload's first MALFORMED_RECORD_BYTES) a
        message that failed validation; the first three per key are logged, up to MALFORMED_KEYS keys."""
        stats = self.relay.stats
        named = key in stats.malformed or len(stats.malformed) < MALFORMED_KEYS
        count = stats.count_malformed(key)
        self.recorder.write(key, payload[:MALFORMED_RECORD_BYTES], link="dropped", kind="malformed", src="?", dst="lab",
                            publish_ns=sent, log_ns=recv)
        if named and count <= 3:
            self.say(f"dropped a malformed message on {key}: {why}")
        elif not named and count == 1:
            self.say(f"malformed messages on more than {MALFORMED_KEYS} keys: the others are counted together, not logged")

    # -- deliveries -----------------------------------------------------------------------------------------
    def schedule(self, events: list[Delivery | Dropped], now_ns: int) -> None:
        """Put deliveries on the wall-clock heap; record drops (at ``now_ns``) at once."""
        for ev in events:
            if isinstance(ev, Dropped):
                self._record_dropped(ev, now_ns)
            else:
                heapq.heappush(self.events, (ev.due_ns, next(self._seq), ev))

    def _topic(self, d: Delivery | Dropped) -> str:
        if isinstance(d, StateDelivery) or (isinstance(d, Dropped) and d.src == LAB):
            return self.keys.state(d.dst)
        if d.link.startswith("eth"):
            return self.keys.link(d.src, d.dst)
        return self.keys.command(d.dst.vehicle)

    @staticmethod
    def _dst_label(d: Delivery | Dropped) -> str:
        """The recorded ``dst``: a command goes to the vehicle, everything else to a node."""
        return f"vehicle/{d.dst.vehicle}" if d.link.startswith("wifi") and d.src != LAB else d.dst.path

    def _record_dropped(self, d: Dropped, now: int) -> None:
        self.recorder.write(self._topic(d), d.payload, link="dropped", kind=d.cause, src=d.src.path,
                            dst=self._dst_label(d), publish_ns=d.sent_ns, log_ns=now)

    def _deliver(self, d: Delivery) -> None:
        now, topic = time.time_ns(), self._topic(d)
        if isinstance(d, CommandDelivery):
            self.core.apply_command(d.command, self.sim_now_ns())  # type: ignore[arg-type]
        else:
            pub = self.pub(topic)
            if isinstance(d, PlanDelivery) and not pub.matching_status.matching:  # receiver not subscribed yet
                if now - d.sent_ns < self.core.dt_ns * max(self.cfg.lab.time_scale, 1.0):
                    heapq.heappush(self.events, (now + 500_000, next(self._seq), d))
                else:
                    self._record_dropped(self.relay.unmatched(d), now)
                return
            pub.put(d.payload, attachment=STAMP.pack(d.sent_ns))
        self.relay.delivered(d, now)
        self.recorder.write(topic, d.payload, link=d.kind, src=d.src.path, dst=self._dst_label(d), publish_ns=d.sent_ns,
                            log_ns=now)
