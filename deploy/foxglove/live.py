"""The live view: a running fleet's view streamed to Foxglove over the Foxglove SDK's WebSocket server.

A thin shell around :class:`deploy.foxglove.view.FleetView`: Zenoh subscribers on the lab's step
records and the agents' metrics and protocol messages only file samples into a bounded inbox; one
thread decodes them, feeds the view and logs its messages on Foxglove channels (made on first
use, with the view's schemas) of a server on 127.0.0.1. Simulated time: the wall time the view
started plus the run's simulated time. ``scdmpc launch --foxglove [PORT]`` starts it; in
Foxglove: *Open connection* → *Foxglove WebSocket* → ``ws://127.0.0.1:PORT``.
"""

from __future__ import annotations

import contextlib
import threading
import time
from typing import Any

from common import codec
from common.errors import CodecError
from common.keys import Keys
from common.messages import AgentMetrics, PlanMessage, StepRecord
from common.runspec import RunSpec
from common.transport import Inbox
from deploy.foxglove import sdk
from deploy.foxglove.view import FleetView, ViewMessage


class LiveView:
    """Serve one run's view on ``ws://127.0.0.1:port`` while it runs; :meth:`close` on every exit path."""

    def __init__(self, spec: RunSpec, port: int):
        self.fg = sdk()
        self.spec, self.keys = spec, Keys(spec.run_id)
        self.view = FleetView(spec.cfg, spec.scenario, spec.controller, t0_ns=time.time_ns(), substeps=False)
        self.context = self.fg.Context()
        self.server = self.fg.start_server(name=f"scdmpc {spec.run_id}", host="127.0.0.1", port=port, context=self.context)
        self.port = self.server.port
        self.inbox = Inbox(4096)
        self.channels: dict[str, Any] = {}
        self.messages = 0
        self._subs: list[Any] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._drain, name="foxglove-live", daemon=True)

    def start(self, session: Any) -> LiveView:
        k = self.keys
        for kind, key in (("step", k.step_record()), ("metrics", k.all_metrics()), ("plan", k.all_egress())):
            self._subs.append(session.declare_subscriber(key, self.inbox.handler(kind)))
        self._thread.start()
        return self

    def _drain(self) -> None:
        while not self._stop.is_set():
            item = self.inbox.get(0.1)
            if item is None:
                continue
            kind, _key, payload, *_ = item
            expected = {"step": StepRecord, "metrics": AgentMetrics, "plan": PlanMessage}[kind]
            try:
                msg = codec.decode(payload, expected)
            except CodecError:
                continue  # the lab counts and records malformed messages; the view shows what it can
            if kind == "plan":
                self.view.on_plan(msg)
            elif kind == "metrics":
                self.view.on_metrics(msg)
            else:
                for v in self.view.on_step(msg):
                    self._log(v)

    def _log(self, v: ViewMessage) -> None:
        ch = self.channels.get(v.topic)
        if ch is None:
            s = v.schema
            ch = self.channels[v.topic] = self.fg.Channel(
                v.topic, schema=self.fg.Schema(name=s.name, encoding=s.encoding, data=s.data),
                message_encoding=s.message_encoding, context=self.context)
        ch.log(v.data, log_time=v.time_ns)
        self.messages += 1

    def close(self) -> None:
        self._stop.set()
        for sub in self._subs:
            with contextlib.suppress(Exception):
                sub.undeclare()
        if self._thread.is_alive():
            self._thread.join(timeout=2.0)
        with contextlib.suppress(Exception):
            self.server.stop()
