"""The lab's netem service: link changes requested over Zenoh (``scdmpc netem``), applied between events.

The queryable's callback only hands the query over; :meth:`NetemService.serve`, called by the lab's
event loop, parses each request, changes the :class:`~lab_sim.network.NetworkModel` and replies.
"""

from __future__ import annotations

import json
import queue
import time
from typing import Any

from common.errors import ConfigError
from lab_sim.network import NetworkModel


class NetemService:
    """Serves ``show`` and change requests on ``key`` for ``network``; ``emulated_eth`` False (direct mode): the
    Ethernet links are the real network, and changes to them are refused."""

    def __init__(self, session: Any, key: str, network: NetworkModel, capacity: int = 100, emulated_eth: bool = True):
        self.key, self.network, self.emulated_eth = key, network, emulated_eth
        self._queries: queue.Queue = queue.Queue(maxsize=capacity)

        def on_query(query: Any) -> None:  # hand over to the lab's thread, which replies
            try:
                self._queries.put_nowait(query)
            except queue.Full:
                pass

        self._queryable = session.declare_queryable(key, on_query)

    def answer(self, request: Any, sim_now_ns: int) -> tuple[dict[str, Any], dict[str, Any] | None]:
        """The reply to one request and, for a change, the change to record."""
        if not isinstance(request, dict) or "target" not in request:
            raise ConfigError("expected a JSON object with target and settings")
        if request["target"] == "show":
            return {"ok": True, "network": self.network.cfg.to_dict(),
                    "overrides": {k: vars(v) for k, v in self.network.overrides.items()}}, None
        if not self.emulated_eth and str(request["target"]).startswith("eth"):
            raise ConfigError("direct mode: the agents' messages go over the real network; the lab emulates the WiFi only")
        settings = {k: v for k, v in request.items() if k != "target"}
        change = self.network.update(str(request["target"]), settings)
        record = {"time_ns": time.time_ns(), "target": request["target"], "settings": settings, "change": change}
        return {"ok": True, "change": change, "sim_time_s": sim_now_ns / 1e9}, record

    def serve(self, sim_now_ns: int) -> list[dict[str, Any]]:
        """Answer every waiting query; returns the changes made (to be recorded)."""
        changes = []
        while True:
            try:
                query = self._queries.get_nowait()
            except queue.Empty:
                return changes
            try:
                raw = query.payload.to_bytes() if query.payload is not None else b""
                reply, change = self.answer(json.loads(raw.decode() or "{}"), sim_now_ns)
                if change is not None:
                    changes.append(change)
            except (ValueError, ConfigError) as exc:
                reply = {"ok": False, "error": str(exc)}
            try:
                query.reply(self.key, json.dumps(reply).encode())
            finally:
                query.drop()
