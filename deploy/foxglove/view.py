"""The view core: a run's messages in, Foxglove viewing messages on simulated time out (no I/O).

:class:`FleetView` is fed what the lab and the agents send, in the order they were sent: the
agents' protocol messages (:meth:`FleetView.on_plan`), their per-step metrics
(:meth:`FleetView.on_metrics`) and the lab's step records (:meth:`FleetView.on_step`, which
returns the step's viewing messages). The same core feeds ``scdmpc export`` (from a log) and the
live view (from Zenoh). Every viewing message is stamped with simulated time: ``t0_ns`` plus the
simulated time of what it shows, so playback runs at the speed of the run.

Topics (each message holds the whole current content of its topic, so a viewer that seeks shows
the right picture from the last message alone):

==================== ==================== ==========================================================
topic                schema               what
==================== ==================== ==========================================================
``/scene/vehicles``  foxglove.SceneUpdate each vehicle a box coloured by its agent's state, a label
                                          ``i`` + state (``fallback``, ``turn``, ``lost``, ``outer k``);
                                          at every plant sub-step (export) or step end (live)
``/scene/plans``     foxglove.SceneUpdate the plan in force of every controlled vehicle (line strip)
``/scene/copies``    foxglove.SceneUpdate the last synchronized copies of each vehicle's plan, one thin
                                          line strip per agent that holds a copy (``copy/<agent>/<i>``)
``/scene/map``       foxglove.SceneUpdate the area, the reference paths and the goals
``/metrics``         scdmpc.ViewMetrics   per step: computation, rounds, outer iterations, distances,
                                          deviations per vehicle and their maxima, cumulative counts
``/agents``          scdmpc.AgentStates   per step: each agent's status, fallback, lost, computation
==================== ==================== ==========================================================

The scene messages are built with the ``foxglove-sdk`` message classes and carry that package's
protobuf schema; the JSON channels carry the full JSON Schemas below.
"""

from __future__ import annotations

import colorsys
import json
import math
from collections import defaultdict
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from common.config import Config
from common.messages import PHASE_SYNC, AgentMetrics, PlanMessage, StepRecord
from common.metrics import RunMetrics
from common.scenario import Scenario
from deploy.foxglove import sdk

SCENE_VEHICLES, SCENE_PLANS, SCENE_COPIES, SCENE_MAP = "/scene/vehicles", "/scene/plans", "/scene/copies", "/scene/map"
METRICS, AGENTS = "/metrics", "/agents"
FRAME = "lab"

# agent states and their colours (r, g, b)
STATE_COLOURS = {"ok": (0.20, 0.50, 0.90), "turn": (0.95, 0.80, 0.10), "fallback": (0.90, 0.20, 0.20),
                 "late": (1.00, 0.55, 0.00), "lost": (0.50, 0.50, 0.50), "waiting": (0.70, 0.70, 0.90)}
_NUM = {"type": ["number", "null"]}
_NUMS = {"type": "array", "items": {"type": "number"}}

METRICS_SCHEMA = {
    "$schema": "https://json-schema.org/draft/2020-12/schema", "title": "scdmpc.ViewMetrics",
    "description": "One control step's figures, as the run summary counts them (docs/summary.md).",
    "type": "object", "additionalProperties": False,
    "properties": {
        "step": {"type": "integer"}, "sim_time_s": {"type": "number"},
        "max_computation_time_ms": {"type": "number", "description": "slowest agent's computation this step [ms]"},
        "sync_rounds": {"type": "integer"}, "outer_iterations": {"type": "integer"},
        "inconsistency_m": _NUM,
        "step_min_distance_m": _NUM, "min_distance_m": {**_NUM, "description": "minimum so far [m]"},
        "path_deviation_m": {**_NUMS, "description": "per vehicle, this step [m]"},
        "speed_deviation_mps": {**_NUMS, "description": "per vehicle, this step [m/s]"},
        "max_path_deviation_m": {"type": "number"}, "max_speed_deviation_mps": {"type": "number"},
        "deadline_misses": {"type": "integer", "description": "cumulative"},
        "fallbacks": {"type": "integer", "description": "cumulative"},
        "collision_steps": {"type": "integer", "description": "cumulative"},
        "lost": {"type": "array", "items": {"type": "integer"}, "description": "agents gone (-1: the central one)"},
        "at_goal": {"type": "integer", "description": "vehicles at their goal after the step"},
    },
    "required": ["step", "sim_time_s", "max_computation_time_ms", "sync_rounds", "outer_iterations",
                 "path_deviation_m", "speed_deviation_mps", "max_path_deviation_m", "max_speed_deviation_mps",
                 "deadline_misses", "fallbacks", "collision_steps", "lost", "at_goal"],
}

AGENTS_SCHEMA = {
    "$schema": "https://json-schema.org/draft/2020-12/schema", "title": "scdmpc.AgentStates",
    "description": "Each agent's state in one control step (agent -1: the central controller).",
    "type": "object", "additionalProperties": False, "required": ["step", "sim_time_s", "agents"],
    "properties": {
        "step": {"type": "integer"}, "sim_time_s": {"type": "number"},
        "agents": {"type": "array", "items": {
            "type": "object", "additionalProperties": False,
            "required": ["id", "state", "status", "fallback", "lost", "counted"],
            "properties": {
                "id": {"type": "integer"},
                "state": {"enum": sorted(STATE_COLOURS), "description": "the colour in the scene"},
                "status": {"type": "string", "description": "the agent's own status word (ok, turn, deadline, ...)"},
                "fallback": {"type": "boolean"}, "lost": {"type": "boolean"},
                "counted": {"type": "boolean", "description": "its metrics counted in this step"},
                "outer_iterations": {"type": "integer"}, "sync_rounds": {"type": "integer"},
                "computation_time_ms": {"type": "number"}, "deadline_missed": {"type": "boolean"},
                "neighbours": {"type": "array", "items": {"type": "integer"}}}}},
    },
}


@dataclass(frozen=True)
class ViewSchema:
    name: str
    encoding: str  # schema encoding: "protobuf" or "jsonschema"
    data: bytes
    message_encoding: str  # "protobuf" or "json"


@dataclass(frozen=True)
class ViewMessage:
    topic: str
    schema: ViewSchema
    time_ns: int
    data: bytes


def json_view_schema(body: dict[str, Any]) -> ViewSchema:
    return ViewSchema(body["title"], "jsonschema", json.dumps(body).encode(), "json")


def _sdk_schema(cls: Any) -> ViewSchema:
    s = cls.get_schema()
    return ViewSchema(s.name, s.encoding, bytes(s.data), s.encoding)


@dataclass
class _StepAgents:
    metrics: dict[int, AgentMetrics] = field(default_factory=dict)  # sender -> its metrics of the step


class FleetView:
    """The viewing messages of one run; see the module docstring.

    substeps: one ``/scene/vehicles`` message per plant sub-step (export) instead of one per step
    (live, where a step's sub-steps arrive together at its end).
    """

    def __init__(self, cfg: Config, scenario: Scenario, controller: str, t0_ns: int = 0, substeps: bool = True):
        self.fg = sdk().messages
        self.cfg, self.scenario, self.controller, self.t0_ns, self.substeps = cfg, scenario, controller, t0_ns, substeps
        self.n = scenario.n
        self.dt_ns = int(round(cfg.controller.dt_s * 1e9))
        self.metrics = RunMetrics(cfg, scenario, scenario.paths(cfg), controller, keep_steps=False)
        self._pending: dict[int, _StepAgents] = defaultdict(_StepAgents)
        self._copies: dict[int, dict[int, tuple[tuple[int, int], dict[int, np.ndarray]]]] = defaultdict(dict)
        self._map_points = [self._thin(p.points[:, :2]) for p in self.metrics.paths]
        self.schemas = {"scene": _sdk_schema(self.fg.SceneUpdate), "metrics": json_view_schema(METRICS_SCHEMA),
                        "agents": json_view_schema(AGENTS_SCHEMA)}

    @staticmethod
    def _thin(xy: np.ndarray, spacing_m: float = 0.02) -> np.ndarray:
        keep, last = [0], xy[0]
        for k in range(1, len(xy)):
            if math.hypot(*(xy[k] - last)) >= spacing_m:
                keep.append(k)
                last = xy[k]
        if keep[-1] != len(xy) - 1:
            keep.append(len(xy) - 1)
        return xy[keep]

    # -- inputs -----------------------------------------------------------------------------------------
    def on_metrics(self, m: AgentMetrics) -> None:
        """An agent's (or the central controller's) metrics of a step, as sent to the lab."""
        self._pending[m.step].metrics[m.sender] = m

    def on_plan(self, m: PlanMessage) -> None:
        """An agent's protocol message: keep the sender's copies of the latest synchronization round."""
        if m.phase != PHASE_SYNC or len(m.plans) != len(m.vehicle_ids):
            return
        order = (m.outer, m.round)
        held = self._copies[m.step].get(m.sender)
        if held is None or held[0] <= order:
            self._copies[m.step][m.sender] = (order, {int(v): m.plans[k] for k, v in enumerate(m.vehicle_ids)})

    def on_step(self, rec: StepRecord) -> list[ViewMessage]:
        """The lab finished a step: its viewing messages (see the module docstring)."""
        agents = self._pending.pop(rec.step, _StepAgents()).metrics
        copies = self._copies.pop(rec.step, {})
        for old in [k for k in self._copies if k < rec.step]:
            del self._copies[old]
        for old in [k for k in self._pending if k < rec.step - 10]:
            del self._pending[old]
        counted = [agents[s] for s in rec.counted if s in agents]
        self.metrics.record(rec, counted)
        states = self._agent_states(rec, agents)
        t_start = self.t0_ns + rec.sim_time_ns
        t_end = t_start + self.dt_ns
        out = [self._msg(SCENE_MAP, "scene", t_start, self._map_scene(t_start)),
               self._msg(SCENE_PLANS, "scene", t_start, self._plans_scene(rec, states, t_start)),
               self._msg(SCENE_COPIES, "scene", t_start, self._copies_scene(copies, t_start))]
        if self.substeps and len(rec.substates):
            stamps = [t_start + (s + 1) * self.dt_ns // len(rec.substates) for s in range(len(rec.substates))]
            frames = list(zip(stamps, rec.substates))
            out.append(self._msg(SCENE_VEHICLES, "scene", t_start, self._vehicles_scene(rec.states, states, t_start)))
        else:
            frames = [(t_end, rec.end_states)]
        out += [self._msg(SCENE_VEHICLES, "scene", t, self._vehicles_scene(x, states, t)) for t, x in frames]
        out.append(self._metrics_message(rec, t_end))
        out.append(ViewMessage(AGENTS, self.schemas["agents"], t_end, json.dumps(
            {"step": rec.step, "sim_time_s": (rec.sim_time_ns + self.dt_ns) / 1e9,
             "agents": [dict(s, id=i) for i, s in sorted(states.items())]}).encode()))
        return out

    # -- agent states -------------------------------------------------------------------------------------
    def _agent_states(self, rec: StepRecord, agents: dict[int, AgentMetrics]) -> dict[int, dict[str, Any]]:
        """Per controlling node (vehicle ids, or -1 for the central controller): its state this step."""
        ids = [-1] if self.controller == "cmpc" else list(range(self.n))
        out = {}
        for i in ids:
            m = agents.get(i)
            lost = i in rec.lost
            if lost:
                state = "lost"
            elif m is None:
                state = "waiting"
            elif m.fallback:
                state = "fallback"
            elif m.status == "turn":
                state = "turn"
            elif m.deadline_missed:
                state = "late"
            else:
                state = "ok"
            entry: dict[str, Any] = {"state": state, "status": m.status if m else ("lost" if lost else "no metrics"),
                                     "fallback": bool(m.fallback) if m else False, "lost": lost,
                                     "counted": i in rec.counted}
            if m is not None:
                entry.update(outer_iterations=m.outer_iterations, sync_rounds=m.sync_rounds,
                             computation_time_ms=m.computation_time_ns * 1e-6, deadline_missed=m.deadline_missed,
                             neighbours=list(m.neighbours))
            out[i] = entry
        return out

    def _vehicle_state(self, states: dict[int, dict[str, Any]], j: int) -> dict[str, Any]:
        return states.get(-1 if self.controller == "cmpc" else j, {"state": "waiting", "outer_iterations": 0})

    # -- scenes -------------------------------------------------------------------------------------------
    def _msg(self, topic: str, schema: str, t: int, message: Any) -> ViewMessage:
        return ViewMessage(topic, self.schemas[schema], t, message.encode())

    def _stamp(self, t: int) -> Any:
        return self.fg.Timestamp(sec=t // 1_000_000_000, nsec=t % 1_000_000_000)

    def _colour(self, rgb: tuple[float, float, float], a: float = 1.0) -> Any:
        return self.fg.Color(r=rgb[0], g=rgb[1], b=rgb[2], a=a)

    def _pose(self, x: float, y: float, yaw: float = 0.0, z: float = 0.0) -> Any:
        fg = self.fg
        return fg.Pose(position=fg.Vector3(x=float(x), y=float(y), z=z),
                       orientation=fg.Quaternion(x=0.0, y=0.0, z=math.sin(yaw / 2), w=math.cos(yaw / 2)))

    def _line(self, xy: np.ndarray, rgb: tuple[float, float, float], thickness: float, a: float = 1.0, z: float = 0.01) -> Any:
        fg = self.fg
        return fg.LinePrimitive(type=fg.LinePrimitiveLineType.LineStrip, pose=self._pose(0, 0), thickness=thickness,
                                points=[fg.Point3(x=float(p[0]), y=float(p[1]), z=z) for p in xy],
                                color=self._colour(rgb, a))

    def _entity(self, t: int, ident: str, **prims: Any) -> Any:
        return self.fg.SceneEntity(timestamp=self._stamp(t), frame_id=FRAME, id=ident, **prims)

    def _update(self, t: int, entities: list[Any]) -> Any:
        """A scene update that replaces everything its topic showed before."""
        fg = self.fg
        return fg.SceneUpdate(deletions=[fg.SceneEntityDeletion(timestamp=self._stamp(t), type=fg.SceneEntityDeletionType.All)],
                              entities=entities)

    def _vehicles_scene(self, x: np.ndarray, states: dict[int, dict[str, Any]], t: int) -> Any:
        fg, v = self.fg, self.cfg.vehicle
        entities = []
        for j in range(self.n):
            st = self._vehicle_state(states, j)
            label = str(j) if st["state"] == "ok" and st.get("outer_iterations", 0) <= 1 else (
                f"{j} outer {st['outer_iterations']}" if st["state"] == "ok" else f"{j} {st['state']}")
            entities.append(self._entity(
                t, f"vehicle/{j}",
                cubes=[fg.CubePrimitive(pose=self._pose(x[j, 0], x[j, 1], float(x[j, 2]), 0.04),
                                        size=fg.Vector3(x=v.length_m, y=v.width_m, z=0.08),
                                        color=self._colour(STATE_COLOURS[st["state"]], 0.9))],
                texts=[fg.TextPrimitive(pose=self._pose(x[j, 0], x[j, 1], 0.0, 0.15), billboard=True, font_size=14.0,
                                        scale_invariant=True, color=self._colour((1, 1, 1)), text=label)]))
        return self._update(t, entities)

    def _plans_scene(self, rec: StepRecord, states: dict[int, dict[str, Any]], t: int) -> Any:
        entities = [self._entity(t, f"plan/{j}", lines=[self._line(rec.plans[j][:, :2], (1.0, 0.6, 0.1), 0.012)])
                    for j in range(self.n) if self._vehicle_state(states, j)["state"] != "lost"]
        return self._update(t, entities)

    def _copies_scene(self, copies: dict[int, tuple[tuple[int, int], dict[int, np.ndarray]]], t: int) -> Any:
        entities = []
        for sender, (_order, plans) in sorted(copies.items()):
            rgb = _sender_colour(sender, self.n)
            for j, plan in sorted(plans.items()):
                entities.append(self._entity(t, f"copy/{sender}/{j}", lines=[self._line(plan[:, :2], rgb, 0.004, 0.8, 0.02)]))
        return self._update(t, entities)

    def _map_scene(self, t: int) -> Any:
        fg = self.fg
        w, h = self.scenario.area_m
        border = np.array([[0, 0], [w, 0], [w, h], [0, h], [0, 0]], dtype=float)
        entities = [self._entity(t, "area", lines=[self._line(border, (0.6, 0.6, 0.6), 0.01, z=0.0)])]
        for j, pts in enumerate(self._map_points):
            g = self.scenario.goals[j]
            entities.append(self._entity(
                t, f"reference/{j}", lines=[self._line(pts, (0.55, 0.55, 0.55), 0.004, 0.7, z=0.0)],
                spheres=[fg.SpherePrimitive(pose=self._pose(g[0], g[1]), size=fg.Vector3(x=0.05, y=0.05, z=0.01),
                                            color=self._colour((0.3, 0.85, 0.3), 0.8))]))
        return self._update(t, entities)

    def _metrics_message(self, rec: StepRecord, t: int) -> ViewMessage:
        m, last = self.metrics, self.metrics.per_step[-1]
        d = None
        if self.n > 1:
            xy = np.concatenate([rec.states[None], rec.substates])[:, :, :2] if len(rec.substates) else rec.states[None, :, :2]
            dist = np.hypot(xy[:, :, None, 0] - xy[:, None, :, 0], xy[:, :, None, 1] - xy[:, None, :, 1])
            dist[:, np.arange(self.n), np.arange(self.n)] = np.inf
            d = float(dist.min())
        values = {
            "step": rec.step, "sim_time_s": (rec.sim_time_ns + self.dt_ns) / 1e9,
            "max_computation_time_ms": float(last["compute_ms"]), "sync_rounds": int(last["sync_rounds"]),
            "outer_iterations": int(last["outer"]), "inconsistency_m": _finite(last["inconsistency_m"]),
            "step_min_distance_m": d, "min_distance_m": _finite(m.min_distance_m),
            "path_deviation_m": last["path_dev_m"], "speed_deviation_mps": last["speed_dev_mps"],
            "max_path_deviation_m": max(last["path_dev_m"], default=0.0),
            "max_speed_deviation_mps": max(last["speed_dev_mps"], default=0.0),
            "deadline_misses": int(m.deadline_misses), "fallbacks": int(m.fallbacks),
            "collision_steps": int(m.collision_steps), "lost": sorted(int(x) for x in rec.lost),
            "at_goal": int(m.at_goal(rec.end_states).sum())}
        return ViewMessage(METRICS, self.schemas["metrics"], t, json.dumps(values).encode())


def _finite(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


def _sender_colour(sender: int, n: int) -> tuple[float, float, float]:
    """A distinct hue per agent (HSV wheel)."""
    return colorsys.hsv_to_rgb((sender % max(n, 1)) / max(n, 1), 0.6, 0.95)
