"""``scdmpc export LOG --out VIEW.mcap``: a viewer-ready file made from a run's log.

The view file is indexed (zstd chunks, chunk and message indexes, summary) and on simulated time:
a message's log time is the wall time of step 0's start plus the simulated time it belongs to
(the recorded wall-clock stamps are mapped through the step boundaries: the lab's state lists
begin the steps, its step records end them). It holds the view of :mod:`deploy.foxglove.view`
(scene, metrics, agent states) and every recorded protocol message decoded to JSON with a full
JSON Schema, on ``/protocol/<key without the run prefix>`` (delivered) and ``/dropped/<key>``
(dropped), each with its link, ends and recorded send and delivery stamps. Next to it,
``VIEW.layout.json`` is the Foxglove layout sized to the run's fleet.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from common import codec
from common.errors import CodecError, ScdmpcError
from common.files import atomic_output, write_json_atomic
from common.messages import AgentMetrics, PlanMessage, StepRecord, VehicleStates
from deploy.foxglove.layout import layout
from deploy.foxglove.view import FleetView, ViewMessage, ViewSchema, json_view_schema
from deploy.logs.reader import LogError, LogInfo, RunLog, iter_log, log_metadata, run_header
from deploy.progress import Progress
from lab_sim.recorder import NETEM_CHANGE_SCHEMA, indexed_writer


@dataclass
class Exported:
    path: Path
    layout_path: Path
    messages: int = 0
    steps: int = 0
    channels: set[str] = field(default_factory=set)
    skipped: int = 0  # recorded messages that could not be decoded (malformed, newer schema)
    truncated: bool = False  # the source log was cut (exported up to the cut)


def sim_time_map(log: RunLog) -> tuple[int, Callable[[int], int]]:
    """(wall ns of simulated t = 0, wall ns -> simulated ns): piecewise linear through the step boundaries
    (one pass over the log, decoding only the state lists and step records)."""
    dt_ns = int(round(log.cfg.controller.dt_s * 1e9))
    points: list[tuple[int, int]] = []
    for m in iter_log(log.path, decode=False):
        if m.topic not in (log.keys.truth(), log.keys.step_record()) or m.link == "dropped":
            continue
        try:
            msg = codec.decode(m.data)
        except CodecError:
            continue
        if isinstance(msg, VehicleStates):
            points.append((m.log_ns, msg.sim_time_ns))
        elif isinstance(msg, StepRecord):
            points.append((m.log_ns, msg.sim_time_ns + dt_ns))
    if not points:
        raise LogError(f"{log.path}: no state lists or step records: nothing to put on simulated time")
    points.sort()
    walls = np.array([p[0] for p in points], dtype=float)
    sims = np.maximum.accumulate(np.array([p[1] for p in points], dtype=float))
    t0 = int(points[0][0] - points[0][1])

    def to_sim(wall_ns: int) -> int:
        return int(round(float(np.interp(wall_ns, walls, sims))))

    return t0, to_sim


def _envelope_schema(cls: type, dropped: bool) -> ViewSchema:
    body = codec.json_schema(cls)
    props = {"link": {"type": "string", "description": "eth, wifi, sim, or dropped"},
             "src": {"type": "string"}, "dst": {"type": "string"},
             "sent_wall_ns": {"type": "integer", "description": "recorded send stamp [ns, wall clock]"},
             "delivered_wall_ns": {"type": "integer",
                                   "description": "recorded delivery stamp (dropped: when it was dropped) [ns, wall clock]"},
             "message": body}
    if dropped:
        props["cause"] = {"type": "string", "description": "why it was dropped (loss, unmatched, malformed, ...)"}
    name = f"scdmpc.{'Dropped' if dropped else 'Delivered'}{cls.__name__}"
    return json_view_schema({"$schema": body.pop("$schema"), "title": name, "description": body["description"],
                             "type": "object", "properties": props, "required": sorted(props),
                             "additionalProperties": False})


class _Sink:
    """An indexed MCAP writer with channels made on first use."""

    def __init__(self, f, run_meta: dict[str, str], export_meta: dict[str, str]):
        self.w, self.spilled = indexed_writer(f, "scdmpc-fleet export")
        self.w.add_metadata("scdmpc.run", run_meta)
        self.w.add_metadata("scdmpc.export", export_meta)
        self.schemas: dict[str, int] = {}
        self.channels: dict[str, int] = {}
        self.count = 0

    def put(self, msg: ViewMessage) -> None:
        if msg.topic not in self.channels:
            s = msg.schema
            if s.name not in self.schemas:
                self.schemas[s.name] = self.w.register_schema(s.name, s.encoding, s.data)
            self.channels[msg.topic] = self.w.register_channel(msg.topic, s.message_encoding, self.schemas[s.name])
        self.count += 1
        self.w.add_message(self.channels[msg.topic], log_time=msg.time_ns, data=msg.data, publish_time=msg.time_ns,
                           sequence=self.count)


def export(log_path: Path, out: Path, quiet: bool = True) -> Exported:
    """Write the view file ``out`` (and its layout) from the log ``log_path``; see the module docstring."""
    metadata = log_metadata(log_path)
    log = run_header(log_path, metadata)
    t0, to_sim = sim_time_map(log)
    info = LogInfo(log_path)
    view = FleetView(log.cfg, log.scenario, log.controller, t0_ns=t0, substeps=True)
    prefix = log.keys.prefix
    result = Exported(out, out.with_name(out.name.removesuffix(".mcap") + ".layout.json"))
    schemas: dict[tuple[type, bool], ViewSchema] = {}
    netem_schema = json_view_schema(NETEM_CHANGE_SCHEMA)
    progress = Progress("export", not quiet)
    total = int(round(log.cfg.sim.duration_s / log.cfg.controller.dt_s))  # steps planned (a run may stop earlier)
    run_meta = metadata["scdmpc.run"]  # the run's own record, as the lab wrote it
    export_meta = {"source": str(log_path), "time": "simulated", "t0_wall_ns": str(t0)}
    with atomic_output(out) as f:
        sink = _Sink(f, run_meta, export_meta)
        for m in iter_log(log_path, decode=True, info=info):
            dropped = m.link == "dropped"
            if m.encoding == "json":  # the netem changes (logs of recorder schema 2 also hold wall-clock /viz channels)
                if m.topic == log.keys.netem():
                    sink.put(ViewMessage("/lab/netem", netem_schema, t0 + to_sim(m.log_ns), m.data))
                continue
            if m.message is None:
                result.skipped += 1
                continue
            msg = m.message
            if not dropped:
                if isinstance(msg, PlanMessage):
                    view.on_plan(msg)
                elif isinstance(msg, AgentMetrics) and m.link == "sim":
                    view.on_metrics(msg)
                elif isinstance(msg, StepRecord) and m.topic == log.keys.step_record():
                    result.steps += 1
                    progress(result.steps, max(total, result.steps))
                    for v in view.on_step(msg):
                        sink.put(v)
            key = (type(msg), dropped)
            if key not in schemas:
                schemas[key] = _envelope_schema(type(msg), dropped)
            body = {"link": m.link, "src": m.metadata.get("src", ""),
                    "dst": m.metadata.get("dst", ""), "sent_wall_ns": m.publish_ns, "delivered_wall_ns": m.log_ns,
                    "message": codec.to_json(msg)}
            if dropped:
                body["cause"] = m.metadata.get("kind", "")
            topic = ("/dropped" if dropped else "/protocol") + (m.topic[len(prefix):] if m.topic.startswith(prefix) else "/" + m.topic)
            sink.put(ViewMessage(topic, schemas[key], t0 + to_sim(m.log_ns), json.dumps(body).encode()))
        sink.w.finish()
        sink.spilled.close()
        progress.close()
        result.messages, result.channels, result.truncated = sink.count, set(sink.channels), info.truncated
    write_json_atomic(result.layout_path, layout(log.scenario.n, log.scenario.area_m, log.controller == "cmpc"))
    return result


def cmd_export(args: argparse.Namespace) -> int:
    out = args.out if args.out is not None else args.log.with_name(args.log.name.removesuffix(".mcap") + ".view.mcap")
    if out.resolve() == args.log.resolve():
        print("scdmpc export: error: --out must differ from the log", file=sys.stderr)
        return 2
    if not out.parent.is_dir():
        print(f"scdmpc export: error: {out.parent} is not a directory", file=sys.stderr)
        return 2
    try:
        r = export(args.log, out, quiet=args.quiet)
    except ScdmpcError as exc:
        print(f"scdmpc export: error: {exc}", file=sys.stderr)
        return 2
    note = f", {r.skipped} undecodable message(s) left out" if r.skipped else ""
    note += ", the log is TRUNCATED: exported up to its cut" if r.truncated else ""
    print(f"export: {r.path}: {r.messages} messages on {len(r.channels)} channels, {r.steps} steps, simulated time{note}; "
          f"layout {r.layout_path}")
    return 0


def add_export_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("export", help="write a Foxglove view file (scene, metrics, decoded protocol) from a run log",
                       description="Write a viewer-ready MCAP file from a run's log: indexed, on simulated time, the "
                                   "3D scene (official Foxglove schemas), per-step metrics and agent states, and every "
                                   "protocol message decoded to JSON; plus a Foxglove layout sized to the fleet.")
    p.add_argument("log", type=Path, help="the run's run.mcap")
    p.add_argument("--out", type=Path, default=None, help="the view file (default: LOG's name with .view.mcap)")
    p.add_argument("--quiet", action="store_true", help="no progress output")
    p.set_defaults(func=cmd_export)
