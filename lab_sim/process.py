"""The lab simulator process: plant, step clock, WiFi and Ethernet emulation, MCAP recorder.

It hosts the Zenoh router of the fleet (agents connect to it as clients), so every message passes
through this process. Zenoh callbacks only put raw samples into one bounded inbox; one thread
does all the work in order:

* **clock** - ``simulated``: publish step k's state list, wait until every live agent's command
  (and metrics) for step k arrived, advance the plant by one period (reproducible; emulated delays
  cost wall time but change no decision). ``realtime``: wall-clock periods of dt x time_scale; the
  plant advances in its 50 Hz sub-steps as wall time passes and follows whatever command arrived;
  a command that arrives after its period is a deadline miss.
* **WiFi** - link ``wifi:i`` delays/drops the state list to agent i and agent i's commands to
  the plant.
* **Ethernet fabric** - each message an agent publishes on its egress key goes to every other
  agent of its sub-graph (the message's ``vehicle_ids``) over link ``eth:q->j``, after the link's
  delay, on key ``P/eth/q/j``. A receiver that has not yet subscribed (it learns its neighbours
  from the same state list) gets the message as soon as it subscribes, within one period; after
  that the message counts as dropped (``unmatched``).
* **recorder** - every delivered message with send and delivery stamps, dropped ones apart,
  ground truth, metrics, netem changes, derived Foxglove channels.

Malformed messages on any key are counted and dropped. The vehicle of an agent whose liveliness
token disappears is marked uncontrolled in the state list and stops (no command for 1 s).
"""

from __future__ import annotations

import contextlib
import heapq
import itertools
import json
import math
import os
import queue
import sys
import threading
import time
from typing import Any

import numpy as np
import zenoh

from common import codec
from common.errors import CodecError, ConfigError
from common.keys import Keys
from common.messages import AgentMetrics, Command, PlanMessage, StepRecord, VehicleStates
from common.metrics import NO_AGENT, RunMetrics, no_agent_metrics
from common.model import VehicleModel
from common.runspec import RunSpec
from common.transport import STAMP, open_session, read_stamp, reliable_publisher, reliable_put, session_config
from lab_sim.network import NetStats, NetworkModel, eth_link, wifi_link
from lab_sim.plant import Plant
from lab_sim.recorder import McapRecorder, scene_update

INBOX_CAPACITY = 20000  # samples; beyond that new samples are dropped and counted (never unbounded)
CENTRAL = "central"


class LabProcess:
    """One lab run; :meth:`run` returns when the scenario is over or a stop was requested."""

    def __init__(self, spec: RunSpec, listen: str):
        self.spec = spec
        self.cfg = spec.cfg
        self.keys = Keys(spec.run_id)
        self.listen = listen
        self.n = spec.scenario.n
        self.central = spec.controller == "cmpc"
        self.agents = [CENTRAL] if self.central else list(range(self.n))
        self.model = VehicleModel(self.cfg.vehicle)
        self.dt_ns = int(round(self.cfg.controller.dt_s * 1e9))
        self.plant = Plant(self.model, np.array(spec.scenario.starts), self.cfg.controller.dt_s / self.cfg.sim.plant_substeps,
                           self.cfg.sim.command_timeout_s, self.cfg.sim.stop_deceleration_mps2)
        self.paths = spec.scenario.paths(self.cfg)
        self.metrics = RunMetrics(self.cfg, spec.scenario, self.paths, spec.controller)
        self.network = NetworkModel(self.cfg.network)
        self.stats = NetStats()
        self.inbox: queue.Queue = queue.Queue(maxsize=INBOX_CAPACITY)
        self.events: list[tuple[int, int, str, tuple]] = []  # (due wall ns, seq, action, args) heap
        self._seq = itertools.count()
        self.alive: set[Any] = set()
        self.ever_alive: set[Any] = set()
        self.lost: set[Any] = set()
        self.started = threading.Event()
        self.stop_requested = False
        self.commands_for_step: dict[int, set[int]] = {}
        self.metrics_for_step: dict[int, dict[Any, AgentMetrics]] = {}
        self.plans: list[np.ndarray | None] = [None] * self.n
        self.step = -1
        self.parent_pid = os.getppid()
        self.log = sys.stderr

    # -- small helpers ----------------------------------------------------------------------------
    def _say(self, text: str) -> None:
        print(f"[lab {time.strftime('%H:%M:%S')}] {text}", file=self.log, flush=True)

    def _schedule(self, due_ns: int, action: str, *args: Any) -> None:
        heapq.heappush(self.events, (due_ns, next(self._seq), action, args))

    def _enqueue(self, kind: str, sample: Any) -> None:
        """Zenoh callback: copy what is needed and return at once (never block, never call Zenoh)."""
        try:
            self.inbox.put_nowait((kind, str(sample.key_expr), sample.payload.to_bytes(), read_stamp(sample),
                                   time.time_ns(), str(sample.kind)))
        except queue.Full:
            self.stats.dropped["inbox_full"] += 1

    def _dropped(self, topic: str, payload: bytes, cause: str, src: str, dst: str, sent: int, now: int) -> None:
        """Count a message the emulation dropped and record it apart (channel metadata link: dropped)."""
        self.stats.dropped[cause] += 1
        self.recorder.write(topic, payload, link="dropped", kind=cause, src=src, dst=dst, publish_ns=sent, log_ns=now)

    def _malformed(self, key: str, why: str, payload: bytes, sent: int | None = None, recv: int | None = None) -> None:
        """Count and record (link ``dropped``, kind ``malformed``) a message that failed validation."""
        self.stats.malformed[key] = self.stats.malformed.get(key, 0) + 1
        now = time.time_ns()
        self.recorder.write(key, payload, link="dropped", kind="malformed", src="?", dst="lab",
                            publish_ns=sent if sent is not None else now, log_ns=recv if recv is not None else now)
        if self.stats.malformed[key] <= 3:
            self._say(f"dropped a malformed message on {key}: {why}")

    # -- run ------------------------------------------------------------------------------------------
    def run(self) -> dict[str, Any]:
        out = self.spec.out_dir
        meta = {"config": self.cfg.to_dict(), "scenario": self.spec.scenario.to_dict(), "run_id": self.spec.run_id,
                "controller": self.spec.controller, "clock": self.cfg.lab.clock, "time_scale": self.cfg.lab.time_scale}
        self.recorder = McapRecorder(out / "run.mcap", meta)
        try:
            with open_session(session_config("router", listen=[self.listen])) as session:
                self.session = session
                self._declare(session)
                token = session.liveliness().declare_token(self.keys.lab_alive())
                self._say(f"router on {self.listen}, run {self.spec.run_id}, {self.n} vehicles, "
                          f"{self.spec.controller}, clock {self.cfg.lab.clock}")
                try:
                    self._wait_for_start()
                    if not self.stop_requested:
                        if self.cfg.lab.clock == "simulated":
                            self._run_simulated()
                        else:
                            self._run_realtime()
                finally:
                    token.undeclare()
        finally:
            self.recorder.close()
        return self._summary()

    def _declare(self, s: zenoh.Session) -> None:
        k = self.keys
        self._subs = [
            s.declare_subscriber(k.all_egress(), lambda x: self._enqueue("plan", x)),
            s.declare_subscriber(k.all_commands(), lambda x: self._enqueue("command", x)),
            s.declare_subscriber(k.all_metrics(), lambda x: self._enqueue("metrics", x)),
            s.declare_subscriber(k.control(), lambda x: self._enqueue("control", x)),
            s.liveliness().declare_subscriber(k.all_agents_alive(), lambda x: self._enqueue("alive", x), history=True),
        ]
        self._netem_queries: queue.Queue = queue.Queue(maxsize=100)

        def on_query(query: Any) -> None:  # hand over to the main thread, which replies
            try:
                self._netem_queries.put_nowait(query)
            except queue.Full:
                pass

        self._queryable = s.declare_queryable(k.netem(), on_query)
        self._pubs: dict[str, zenoh.Publisher] = {}

    def _pub(self, key: str) -> zenoh.Publisher:
        if key not in self._pubs:
            self._pubs[key] = reliable_publisher(self.session, key)
        return self._pubs[key]

    def _wait_for_start(self) -> None:
        deadline = time.monotonic() + max(self.cfg.lab.ready_timeout_s, 1.0) * 2
        while not self.started.is_set() and not self.stop_requested:
            if time.monotonic() > deadline:
                self._say("no start signal; giving up")
                self.stop_requested = True
                return
            self._pump(time.time_ns() + 50_000_000)

    # -- the event pump ------------------------------------------------------------------------------
    def _pump(self, until_ns: int) -> None:
        """Handle inbox samples and due events until wall time until_ns (or until idle)."""
        while True:
            now = time.time_ns()
            while self.events and self.events[0][0] <= now:
                _, _, action, args = heapq.heappop(self.events)
                getattr(self, f"_do_{action}")(*args)
            self._serve_netem()
            if os.getppid() != self.parent_pid:
                self._say("launcher is gone; stopping")
                self.stop_requested = True
            if now >= until_ns or self.stop_requested:
                return
            wait_ns = until_ns - now
            if self.events:
                wait_ns = min(wait_ns, self.events[0][0] - now)
            try:
                item = self.inbox.get(timeout=max(wait_ns, 0) / 1e9)
            except queue.Empty:
                continue
            self._handle(*item)

    def _handle(self, kind: str, key: str, payload: bytes, sent_ns: int | None, recv_ns: int, sample_kind: str) -> None:
        if kind == "alive":
            who = self._agent_from(key)
            if who is None:
                return
            if "DELETE" in sample_kind:
                if who in self.alive:
                    self.alive.discard(who)
                    self.lost.add(who)
                    for j in (range(self.n) if who == CENTRAL else [who]):
                        self.plant.emergency_stop(j)
                    self._say(f"agent {who} is gone (liveliness token lost) at step {self.step}; its vehicle brakes")
            else:
                self.alive.add(who)
                self.ever_alive.add(who)
            return
        if kind == "control":
            text = payload.decode(errors="replace").strip()
            if text == "start":
                self.started.set()
            elif text == "stop":
                self.stop_requested = True
            else:
                self._malformed(key, f"unknown control {text[:40]!r}", payload, recv_ns, recv_ns)
            return
        sent = sent_ns if sent_ns is not None else recv_ns
        if kind == "plan":
            self._on_plan(key, payload, sent, recv_ns)
        elif kind == "command":
            self._on_command(key, payload, sent, recv_ns)
        elif kind == "metrics":
            self._on_metrics(key, payload, sent, recv_ns)

    def _agent_from(self, key: str) -> Any:
        """Agent id (int) or CENTRAL named by an agent or liveliness key; None if it is not one of ours."""
        node = self.keys.node_of(key)
        if node == CENTRAL:
            return CENTRAL if self.central else None
        try:
            i = int(node) if node is not None else -1
        except ValueError:
            return None
        return i if 0 <= i < self.n and not self.central else None

    # -- fabric -------------------------------------------------------------------------------------
    def _on_plan(self, key: str, payload: bytes, sent: int, recv: int) -> None:
        src = self.keys.agent_of(key)
        try:
            msg = codec.decode(payload, PlanMessage)
        except CodecError as exc:
            return self._malformed(key, str(exc), payload, sent, recv)
        if src is None or msg.sender != src or not 0 <= src < self.n or self.central:
            return self._malformed(key, f"sender {msg.sender} on the key of {src}", payload, sent, recv)
        for dst in msg.vehicle_ids.tolist():
            if dst == src or not 0 <= dst < self.n:
                continue
            link = eth_link(src, dst)
            delay = self.network.draw(link)
            topic = self.keys.link(src, dst)
            if delay is None:
                self._dropped(topic, payload, "eth", f"agent/{src}", f"agent/{dst}", sent, recv)
                continue
            self._schedule(max(sent + delay, recv), "deliver_link", src, dst, payload, sent)

    def _do_deliver_link(self, src: int, dst: int, payload: bytes, sent: int) -> None:
        topic = self.keys.link(src, dst)
        pub = self._pub(topic)
        now = time.time_ns()
        if not pub.matching_status.matching:
            if now - sent < self.dt_ns * max(self.cfg.lab.time_scale, 1.0):
                self._schedule(now + 500_000, "deliver_link", src, dst, payload, sent)  # receiver not subscribed yet
            else:
                self._dropped(topic, payload, "unmatched", f"agent/{src}", f"agent/{dst}", sent, now)
            return
        pub.put(payload, attachment=STAMP.pack(sent))
        self.stats.relayed += 1
        self.stats.delay("eth", (now - sent) / 1e6)
        self.recorder.write(topic, payload, link="eth", src=f"agent/{src}", dst=f"agent/{dst}", publish_ns=sent, log_ns=now)

    # -- WiFi: commands in, states out ------------------------------------------------------------------
    def _on_command(self, key: str, payload: bytes, sent: int, recv: int) -> None:
        vid = self.keys.agent_of(key)
        try:
            cmd = codec.decode(payload, Command)
        except CodecError as exc:
            return self._malformed(key, str(exc), payload, sent, recv)
        if vid is None or cmd.vehicle_id != vid or not 0 <= vid < self.n or cmd.inputs.ndim != 2:
            return self._malformed(key, f"command for vehicle {cmd.vehicle_id} on the key of {vid}", payload, sent, recv)
        delay = self.network.draw(wifi_link(vid))
        if delay is None:
            self._dropped(key, payload, "wifi", self._node(cmd.sender), f"vehicle/{vid}", sent, recv)
            return
        self._schedule(max(sent + delay, recv), "deliver_command", key, payload, cmd, sent)

    def _node(self, sender: int) -> str:
        return "central" if sender < 0 else f"agent/{sender}"

    def _do_deliver_command(self, key: str, payload: bytes, cmd: Command, sent: int) -> None:
        now = time.time_ns()
        sim_now = self._sim_now_ns()
        if self.plant.apply(cmd, sim_now):
            if cmd.plan.shape == (self.cfg.controller.horizon_steps + 1, 5):
                self.plans[cmd.vehicle_id] = cmd.plan
            if cmd.step >= self.step:
                self.commands_for_step.setdefault(cmd.step, set()).add(cmd.vehicle_id)
        self.stats.delay("wifi", (now - sent) / 1e6)
        self.recorder.write(key, payload, link="wifi", src=self._node(cmd.sender), dst=f"vehicle/{cmd.vehicle_id}",
                            publish_ns=sent, log_ns=now)

    def _on_metrics(self, key: str, payload: bytes, sent: int, recv: int) -> None:
        who = self._agent_from(key)
        try:
            m = codec.decode(payload, AgentMetrics)
        except CodecError as exc:
            return self._malformed(key, str(exc), payload, sent, recv)
        if who is None or (who != CENTRAL and m.sender != who):
            return self._malformed(key, f"metrics of {m.sender} on the key of {who}", payload, sent, recv)
        if m.step >= self.step:  # a late one (real time) is only recorded
            self.metrics_for_step.setdefault(m.step, {})[who] = m
        self.recorder.write(key, payload, link="sim", src=self._node(m.sender), dst="lab", publish_ns=sent, log_ns=recv)

    def _publish_states(self) -> None:
        controlled = np.array([0 if (self.central and CENTRAL in self.lost) or (not self.central and i in self.lost)
                               else 1 for i in range(self.n)], dtype=np.uint8)
        self._step_states = self.plant.states.copy()  # the metrics' states of this step
        msg = VehicleStates(sender="lab", step=self.step, sim_time_ns=self.step * self.dt_ns, states=self._step_states,
                            controlled=controlled)
        payload = codec.encode(msg)
        now = time.time_ns()
        self.recorder.write(self.keys.truth(), payload, link="sim", src="lab", dst="recorder", publish_ns=now, log_ns=now)
        targets = [CENTRAL] if self.central else [i for i in range(self.n) if i not in self.lost]
        for who in targets:
            link = wifi_link(0 if who == CENTRAL else who)
            delay = self.network.draw(link)
            key = self.keys.state(who)
            if delay is None:
                self._dropped(key, payload, "wifi", "lab", self._node(-1 if who == CENTRAL else who), now, now)
                continue
            self._schedule(now + delay, "deliver_state", key, payload, now, who)

    def _do_deliver_state(self, key: str, payload: bytes, sent: int, who: Any) -> None:
        now = time.time_ns()
        self._pub(key).put(payload, attachment=STAMP.pack(sent))
        self.stats.delay("wifi", (now - sent) / 1e6)
        self.recorder.write(key, payload, link="wifi", src="lab", dst=self._node(-1 if who == CENTRAL else who),
                            publish_ns=sent, log_ns=now)

    # -- netem ------------------------------------------------------------------------------------------
    def _serve_netem(self) -> None:
        while True:
            try:
                query = self._netem_queries.get_nowait()
            except queue.Empty:
                return
            now = time.time_ns()
            try:
                raw = query.payload.to_bytes() if query.payload is not None else b""
                request = json.loads(raw.decode() or "{}")
                if not isinstance(request, dict) or "target" not in request:
                    raise ConfigError("expected a JSON object with target and settings")
                if request["target"] == "show":
                    answer = {"ok": True, "network": self.network.cfg.to_dict(),
                              "overrides": {k: vars(v) for k, v in self.network._overrides.items()}}
                else:
                    settings = {k: v for k, v in request.items() if k != "target"}
                    change = self.network.update(str(request["target"]), settings)
                    self._say(f"netem: {change}")
                    answer = {"ok": True, "change": change, "sim_time_s": self._sim_now_ns() / 1e9}
                    self.recorder.write_json(self.keys.netem(), {"time_ns": now, "target": request["target"],
                                                                 "settings": settings, "change": change},
                                             schema="scdmpc.NetemChange", log_ns=now, src="netem", dst="lab")
            except (ValueError, ConfigError) as exc:
                answer = {"ok": False, "error": str(exc)}
            try:
                query.reply(self.keys.netem(), json.dumps(answer).encode())
            finally:
                query.drop()

    # -- clocks -----------------------------------------------------------------------------------------
    def _sim_now_ns(self) -> int:
        if self.cfg.lab.clock == "simulated" or not getattr(self, "_rt_started", False):
            return max(self.step, 0) * self.dt_ns
        scale = self.cfg.lab.time_scale
        return int((time.time_ns() - self._rt_t0) / scale)

    def _expected(self) -> list[Any]:
        return [a for a in self.agents if a in self.alive]

    def _step_answered(self, step: int) -> bool:
        """Every live agent's command(s) and metrics for ``step`` have arrived."""
        expected = self._expected()
        need_cmd = set(range(self.n)) if self.central and CENTRAL in expected else {a for a in expected if a != CENTRAL}
        return need_cmd <= self.commands_for_step.get(step, set()) and \
            all(a in self.metrics_for_step.get(step, {}) for a in expected)

    def _run_simulated(self) -> None:
        n_steps = int(round(self.cfg.sim.duration_s / self.cfg.controller.dt_s))
        # an agent falls back after step_timeout_s; if its state list or command was lost on an emulated
        # link, nobody will answer: after twice that the step goes on without it (counted as a deadline miss)
        wait_s = 2 * self.cfg.lab.step_timeout_s
        for step in range(n_steps):
            self.step = step
            self._publish_states()
            limit = time.monotonic() + wait_s
            late = False
            while not self.stop_requested:
                if self._step_answered(step):
                    break
                if not self._expected() and self.ever_alive:
                    break  # every agent is gone: the vehicles stop by themselves
                if time.monotonic() > limit:
                    late = True
                    self._say(f"step {step}: no complete answer within {wait_s:g} s (a lost message?); going on")
                    break
                self._pump(time.time_ns() + 20_000_000)
            if self.stop_requested:
                break
            if self._finish_step(step, self.plant.advance(step * self.dt_ns, self.dt_ns), deadline_missed=late):
                break

    def _run_realtime(self) -> None:
        scale = self.cfg.lab.time_scale
        period_wall = int(self.dt_ns * scale)
        sub_wall = period_wall // self.cfg.sim.plant_substeps
        n_steps = int(round(self.cfg.sim.duration_s / self.cfg.controller.dt_s))
        self._rt_t0 = time.time_ns() + 50_000_000
        self._pump(self._rt_t0)
        if self.cfg.lab.untimed_first_step:
            # the clock starts once every agent has answered step 0 (first solves from rest are the
            # slowest), like an experiment that starts when every controller is ready
            self.step = 0
            self._publish_states()
            limit = time.monotonic() + self.cfg.lab.ready_timeout_s
            while not self.stop_requested and time.monotonic() < limit and not self._step_answered(0):
                self._pump(time.time_ns() + 20_000_000)
            self._rt_t0 = time.time_ns()
        self._rt_started = True
        for step in range(n_steps):
            self.step = step
            start = self._rt_t0 + step * period_wall
            if step > 0 or not self.cfg.lab.untimed_first_step:
                self._publish_states()
            substates = []
            for s in range(self.cfg.sim.plant_substeps):
                self._pump(start + (s + 1) * sub_wall)
                if self.stop_requested:
                    break
                substates += self.plant.advance(step * self.dt_ns + s * (self.dt_ns // self.cfg.sim.plant_substeps),
                                                self.dt_ns // self.cfg.sim.plant_substeps)
            if self.stop_requested:
                break
            missed = [a for a in self._expected() if a not in self.metrics_for_step.get(step, {})
                      or (a != CENTRAL and a not in self.commands_for_step.get(step, set()))]
            if self._finish_step(step, substates, deadline_missed=bool(missed)):
                break

    def _finish_step(self, step: int, substates: list[np.ndarray], deadline_missed: bool = False) -> bool:
        """Record step `step` (its start states are the metrics' reference); True when the run is over."""
        before = self._step_states
        agent_metrics = list(self.metrics_for_step.pop(step, {}).values())
        if not agent_metrics:
            agent_metrics = [no_agent_metrics(step)]
        counted = tuple(-1 if m.sender < 0 else m.sender for m in agent_metrics if m.sender != NO_AGENT)
        if deadline_missed:
            agent_metrics = [*agent_metrics[:-1], _with_deadline(agent_metrics[-1])]
        plans = [p if p is not None else np.repeat(before[k:k + 1], self.cfg.controller.horizon_steps + 1, axis=0)
                 for k, p in enumerate(self.plans)]
        now = time.time_ns()
        record = StepRecord(sender="lab", step=step, sim_time_ns=step * self.dt_ns, states=before,
                            substates=np.array(substates).reshape(len(substates), self.n, 5),
                            end_states=self.plant.states.copy(), plans=np.array(plans), counted=counted,
                            deadline_missed=bool(deadline_missed), inbox_full=self.stats.dropped["inbox_full"],
                            lost=tuple(sorted(-1 if x == CENTRAL else int(x) for x in self.lost)))
        self.recorder.write(self.keys.step_record(), codec.encode(record), link="sim", src="lab", dst="recorder",
                            publish_ns=now, log_ns=now)
        self.metrics.record_step(step, step * self.cfg.controller.dt_s, before, substates, plans, agent_metrics,
                                 max(m.computation_time_ns for m in agent_metrics) * 1e-6)
        for k in [k for k in self.commands_for_step if k <= step]:
            del self.commands_for_step[k]
        for k in [k for k in self.metrics_for_step if k <= step]:
            del self.metrics_for_step[k]
        self.recorder.write_json("/viz/scene", scene_update(self.plant.states, [p[:, :2] if p is not None else None
                                                                              for p in self.plans], now,
                                                            self.cfg.vehicle.length_m, self.cfg.vehicle.width_m),
                                 schema="foxglove.SceneUpdate", log_ns=now)
        last = self.metrics.per_step[-1]
        self.recorder.write_json("/viz/metrics", {
            "step": step, "sim_time_s": step * self.cfg.controller.dt_s,
            "max_computation_time_ms": last["compute_ms"], "sync_rounds": last["sync_rounds"],
            "outer_iterations": last["outer"], "min_distance_m": _finite(self.metrics.min_distance_m),
            "path_deviation_m": last["path_dev_m"], "speed_deviation_mps": last["speed_dev_mps"],
            "computation_time_ms": {str(m.sender): m.computation_time_ns * 1e-6 for m in agent_metrics},
            "deadline_misses": self.metrics.deadline_misses, "fallbacks": self.metrics.fallbacks}, schema="scdmpc.StepMetrics",
            log_ns=now)
        self.recorder.flush()
        total = int(round(self.cfg.sim.duration_s / self.cfg.controller.dt_s))
        done = self.metrics.check_formation((step + 1) * self.cfg.controller.dt_s, self.plant.states)
        reliable_put(self.session, self.keys.progress(), json.dumps({"step": step + 1, "total": total, "reached": done,
                                                           "lost": sorted(str(x) for x in self.lost)}).encode())
        return done and self.cfg.sim.stop_at_formation

    def _summary(self) -> dict[str, Any]:
        summary = self.metrics.summary(self.spec.scenario.seed)
        summary["clock"] = self.cfg.lab.clock
        summary["time_scale"] = self.cfg.lab.time_scale
        summary["agents_lost"] = sorted(str(x) for x in self.lost)
        summary["network"] = self.stats.summary()
        summary["network_config"] = self.network.cfg.to_dict()
        summary["recorded_messages"] = self.recorder.messages
        return summary


def _finite(x: float) -> float | None:
    return x if math.isfinite(x) else None


def _with_deadline(m: AgentMetrics) -> AgentMetrics:
    from dataclasses import replace

    return replace(m, deadline_missed=True)


def main(argv: list[str] | None = None) -> int:
    import argparse

    p = argparse.ArgumentParser(prog="python -m lab_sim", description="The lab simulator process of a fleet run.")
    p.add_argument("--spec", required=True, help="run_spec.json written by scdmpc launch")
    args = p.parse_args(argv)
    try:
        spec = RunSpec.read(args.spec)
    except ConfigError as exc:
        print(f"lab_sim: error: {exc}", file=sys.stderr)
        return 2
    lab = LabProcess(spec, spec.endpoint)
    import signal

    # The lab emulates the network and the vehicles: it must not be starved by the agents'
    # computation, or its deliveries come late (measured: +1 ms median on a loaded 2-core machine).
    # Raising the priority needs privileges; without them the lab runs at normal priority.
    with contextlib.suppress(OSError):
        os.nice(-10)

    def on_signal(signum: int, _frame: Any) -> None:
        lab.stop_requested = True

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    summary = lab.run()
    tmp = spec.out_dir / "lab_summary.json.tmp"
    tmp.write_text(json.dumps(summary, indent=2) + "\n")
    os.replace(tmp, spec.out_dir / "lab_summary.json")
    lab._say(f"done: {summary['steps']} steps, reached {summary['reached_formation']}")
    return 0
