"""The MCAP recorder (DESIGN.md §4, MCAP).

One channel per key and per link kind; the exact msgpack bytes are logged with message encoding
``msgpack``; ``log_time`` is the delivery time and ``publish_time`` the send time (ns, wall clock).
Every channel carries the metadata ``link`` (``eth``, ``wifi``, ``sim`` or ``dropped``), ``src``
and ``dst``. Foxglove cannot decode msgpack, so derived channels are written in JSON with a JSON
Schema: ``/viz/scene`` (``foxglove.SceneUpdate``: vehicles as cubes, plans as line strips) and
``/viz/metrics`` (per-step figures). The run's config and scenario are an MCAP metadata record.

Chunks are 256 KiB and the file is flushed after every chunk and every step, so a log whose
writer was killed stays readable up to its last complete chunk. The log is written without chunk
and message indexes: the writer keeps those in memory until the end, which grew the lab by
0.55 MB a minute in a 20-minute run (measured: 10.9 MB per 527 MB of log with indexes, 1.5 MB
without). Readers (``deploy/mcaplog.py``, Foxglove, the mcap CLI) scan an unindexed log instead of
seeking; the summary (schemas, channels, statistics) is still written.
"""

from __future__ import annotations

import json
import threading
from pathlib import Path
from typing import Any

from mcap.writer import CompressionType, IndexType, Writer

RECORDER_SCHEMA_VERSION = "2"  # 2: StepRecord on P/lab/step, malformed messages recorded

SCENE_SCHEMA = {
    "title": "foxglove.SceneUpdate",
    "type": "object",
    "properties": {
        "deletions": {"type": "array", "items": {"type": "object"}},
        "entities": {"type": "array", "items": {"type": "object", "properties": {
            "timestamp": {"type": "object", "properties": {"sec": {"type": "integer"}, "nsec": {"type": "integer"}}},
            "frame_id": {"type": "string"}, "id": {"type": "string"},
            "lifetime": {"type": "object", "properties": {"sec": {"type": "integer"}, "nsec": {"type": "integer"}}},
            "frame_locked": {"type": "boolean"},
            "cubes": {"type": "array", "items": {"type": "object"}},
            "lines": {"type": "array", "items": {"type": "object"}},
            "texts": {"type": "array", "items": {"type": "object"}}}}},
    },
}

METRICS_SCHEMA = {
    "title": "scdmpc.StepMetrics",
    "type": "object",
    "properties": {
        "step": {"type": "integer"}, "sim_time_s": {"type": "number"},
        "max_computation_time_ms": {"type": "number"}, "sync_rounds": {"type": "integer"},
        "outer_iterations": {"type": "integer"}, "min_distance_m": {"type": "number"},
        "path_deviation_m": {"type": "array", "items": {"type": "number"}},
        "speed_deviation_mps": {"type": "array", "items": {"type": "number"}},
        "computation_time_ms": {"type": "object"},
        "deadline_misses": {"type": "integer"}, "fallbacks": {"type": "integer"},
    },
}


class McapRecorder:
    """Thread-safe MCAP writer; see the module docstring."""

    def __init__(self, path: Path, metadata: dict[str, Any]):
        self.path = path
        self._file = open(path, "wb")  # noqa: SIM115 - closed in close()
        self._writer = Writer(self._file, chunk_size=256 * 1024, compression=CompressionType.NONE,
                              index_types=IndexType.NONE)
        self._writer.start(profile="", library="scdmpc-fleet")
        self._lock = threading.Lock()
        self._channels: dict[tuple, int] = {}
        self._schemas: dict[str, int] = {}
        self._seq = 0
        self.messages = 0
        self._writer.add_metadata("scdmpc.run", {k: v if isinstance(v, str) else json.dumps(v)
                                                 for k, v in {**metadata, "recorder_schema": RECORDER_SCHEMA_VERSION}.items()})
        self._closed = False

    def _channel(self, topic: str, encoding: str, link: str, src: str, dst: str, schema: str | None = None,
                 extra: dict[str, str] | None = None) -> int:
        key = (topic, encoding, link, src, dst, schema)
        if key not in self._channels:
            schema_id = 0
            if schema is not None:
                if schema not in self._schemas:
                    body = {"foxglove.SceneUpdate": SCENE_SCHEMA, "scdmpc.StepMetrics": METRICS_SCHEMA}.get(
                        schema, {"title": schema, "type": "object"})
                    self._schemas[schema] = self._writer.register_schema(schema, "jsonschema", json.dumps(body).encode())
                schema_id = self._schemas[schema]
            meta = {"link": link, "src": src, "dst": dst, **(extra or {})}
            self._channels[key] = self._writer.register_channel(topic, encoding, schema_id, meta)
        return self._channels[key]

    def write(self, topic: str, payload: bytes, *, link: str, src: str, dst: str, publish_ns: int, log_ns: int,
              kind: str | None = None) -> None:
        """Record one raw (msgpack) message; ``kind`` is the link kind of a dropped message."""
        with self._lock:
            if self._closed:
                return
            ch = self._channel(topic, "msgpack", link, src, dst, None, {"kind": kind} if kind else None)
            self._add(ch, payload, publish_ns, log_ns)

    def write_json(self, topic: str, obj: Any, *, schema: str, log_ns: int, link: str = "sim", src: str = "lab",
                   dst: str = "viewer") -> None:
        with self._lock:
            if self._closed:
                return
            ch = self._channel(topic, "json", link, src, dst, schema)
            self._add(ch, json.dumps(obj, separators=(",", ":")).encode(), log_ns, log_ns)

    def _add(self, channel: int, data: bytes, publish_ns: int, log_ns: int) -> None:
        self._seq += 1
        self.messages += 1
        before = self._file.tell()
        self._writer.add_message(channel_id=channel, log_time=int(log_ns), data=data, publish_time=int(publish_ns),
                                 sequence=self._seq)
        if self._file.tell() != before:  # a chunk was written: make it durable now
            self._file.flush()

    def flush(self) -> None:
        with self._lock:
            if not self._closed:
                self._file.flush()

    def close(self) -> None:
        with self._lock:
            if self._closed:
                return
            self._closed = True
            self._writer.finish()
            self._file.close()


def scene_update(states: Any, plans: list[Any] | None, log_ns: int, length_m: float, width_m: float) -> dict:
    """foxglove.SceneUpdate: one cube per vehicle and its plan as a line strip (frame ``lab``)."""
    import math

    stamp = {"sec": int(log_ns // 1_000_000_000), "nsec": int(log_ns % 1_000_000_000)}
    entities = []
    for i, s in enumerate(states):
        yaw = float(s[2])
        entity = {
            "timestamp": stamp, "frame_id": "lab", "id": f"vehicle/{i}", "lifetime": {"sec": 0, "nsec": 0},
            "frame_locked": False, "metadata": [],
            "cubes": [{"pose": {"position": {"x": float(s[0]), "y": float(s[1]), "z": 0.04},
                                "orientation": {"x": 0.0, "y": 0.0, "z": math.sin(yaw / 2), "w": math.cos(yaw / 2)}},
                       "size": {"x": length_m, "y": width_m, "z": 0.08},
                       "color": {"r": 0.2, "g": 0.5, "b": 0.9, "a": 0.9}}],
            "texts": [{"pose": {"position": {"x": float(s[0]), "y": float(s[1]), "z": 0.15},
                                "orientation": {"x": 0, "y": 0, "z": 0, "w": 1}},
                       "billboard": True, "font_size": 14.0, "scale_invariant": True,
                       "color": {"r": 1, "g": 1, "b": 1, "a": 1}, "text": str(i)}],
            "lines": [], "arrows": [], "spheres": [], "cylinders": [], "models": [], "triangles": [],
        }
        if plans is not None and i < len(plans) and plans[i] is not None:
            entity["lines"] = [{"type": 0, "pose": {"position": {"x": 0, "y": 0, "z": 0},
                                                     "orientation": {"x": 0, "y": 0, "z": 0, "w": 1}},
                                "thickness": 0.01, "scale_invariant": False,
                                "points": [{"x": float(p[0]), "y": float(p[1]), "z": 0.01} for p in plans[i]],
                                "color": {"r": 1.0, "g": 0.6, "b": 0.1, "a": 1.0}, "colors": [], "indices": []}]
        entities.append(entity)
    return {"deletions": [], "entities": entities}


def step_views(record: Any, metrics: Any, counted: list[Any], plans: list[Any], dt_s: float, length_m: float,
               width_m: float, log_ns: int) -> tuple[dict, dict]:
    """The two viewing messages of a finished step: ``/viz/scene`` and ``/viz/metrics`` (see the module docstring).

    record: the step's StepRecord; metrics: the run's RunMetrics after the step; counted: the
    AgentMetrics that counted; plans: the plans in force (None where a vehicle has none).
    """
    import math

    last = metrics.per_step[-1]
    scene = scene_update(record.end_states, [p[:, :2] if p is not None else None for p in plans], log_ns, length_m, width_m)
    values = {
        "step": record.step, "sim_time_s": record.step * dt_s,
        "max_computation_time_ms": last["compute_ms"], "sync_rounds": last["sync_rounds"],
        "outer_iterations": last["outer"],
        "min_distance_m": metrics.min_distance_m if math.isfinite(metrics.min_distance_m) else None,
        "path_deviation_m": last["path_dev_m"], "speed_deviation_mps": last["speed_dev_mps"],
        "computation_time_ms": {str(m.sender): m.computation_time_ns * 1e-6 for m in counted},
        "deadline_misses": metrics.deadline_misses, "fallbacks": metrics.fallbacks}
    return scene, values
