"""The Foxglove view: the export file, the live view, the layout, and `scdmpc repair`.

Checked with tools that are not ours: the scene messages are decoded with protobuf from the schema
the foxglove-sdk package ships, the JSON channels are validated with jsonschema against the
schemas they carry, the file is read through its indexes by the mcap seeking reader, and the live
view is read by a plain WebSocket client speaking the Foxglove SDK subprotocol. One fleet run
(agent 1 killed at step 8) serves every test of the module.
"""

from __future__ import annotations

import json
import threading
from pathlib import Path

import foxglove
import jsonschema
import numpy as np
import pytest
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from mcap.reader import SeekingReader
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

from common import codec
from common.config import build_config
from common.messages import AgentMetrics, StepRecord
from common.scenario import formation
from common.transport import free_tcp_port
from deploy.cli import main
from deploy.fleet.launch import run_fleet
from deploy.foxglove.layout import layout
from deploy.foxglove.view import AGENTS, METRICS, SCENE_PLANS, SCENE_VEHICLES, FleetView
from deploy.logs.reader import read_log

pytestmark = pytest.mark.xdist_group("fleet")
PROJECT = Path(__file__).resolve().parents[2]
KILLED, KILL_STEP = 1, 8


def _live_client(port: int, stop: threading.Event, got: dict) -> None:
    """Subscribe to every advertised channel; keep what arrives (binary messageData frames, op 1)."""
    with connect(f"ws://127.0.0.1:{port}", subprotocols=["foxglove.sdk.v1"], open_timeout=10) as ws:
        got["subprotocol"] = ws.subprotocol
        while not stop.is_set():
            try:
                frame = ws.recv(timeout=0.2)
            except TimeoutError:
                continue
            except ConnectionClosed:
                return
            if isinstance(frame, str):
                op = json.loads(frame)
                if op.get("op") == "advertise":
                    for ch in op["channels"]:
                        got["channels"][ch["id"]] = ch
                    ws.send(json.dumps({"op": "subscribe", "subscriptions": [{"id": ch["id"], "channelId": ch["id"]}
                                                                           for ch in op["channels"]]}))
            elif frame[0] == 1:
                sub = int.from_bytes(frame[1:5], "little")
                got["data"].append((got["channels"][sub]["topic"], int.from_bytes(frame[5:13], "little"), frame[13:]))


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    out = tmp_path_factory.mktemp("foxglove")
    cfg = build_config({}, ["sim.duration_s=12"])
    port, stop = free_tcp_port(), threading.Event()
    got: dict = {"channels": {}, "data": []}
    clients: list[threading.Thread] = []

    def on_started(fleet):  # the live server is up before the agents are started
        t = threading.Thread(target=_live_client, args=(fleet.live.port, stop, got), daemon=True)
        t.start()
        clients.append(t)

    try:
        summary = run_fleet(cfg, formation(3, 1, cfg), "scdmpc", out, quiet=True, kills=[(KILLED, KILL_STEP)],
                            on_started=on_started, foxglove_port=port)
    finally:
        stop.set()
        for t in clients:
            t.join(timeout=5)
    assert main(["export", str(out / "run.mcap"), "--out", str(out / "view.mcap"), "--quiet"]) == 0
    return out, summary, got


def _read_view(path: Path) -> tuple[object, list]:
    with open(path, "rb") as f:
        reader = SeekingReader(f)
        summary = reader.get_summary()
        return summary, [(schema, ch, m) for schema, ch, m in reader.iter_messages(log_time_order=True)]


def _protobuf_class(schema_data: bytes, name: str):
    fds = descriptor_pb2.FileDescriptorSet.FromString(schema_data)
    pool = descriptor_pool.DescriptorPool()
    for fd in fds.file:
        pool.Add(fd)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(name))


def _records(out: Path) -> dict[int, StepRecord]:
    _, msgs = read_log(out / "run.mcap")
    return {m.message.step: m.message for m in msgs if isinstance(m.message, StepRecord)}


def test_the_view_file_is_indexed_and_on_simulated_time(run):
    out, summary, _ = run
    index, msgs = _read_view(out / "view.mcap")
    assert index.chunk_indexes and all(c.message_index_offsets for c in index.chunk_indexes)
    assert len(msgs) == index.statistics.message_count
    records = _records(out)
    with open(out / "view.mcap", "rb") as f:
        meta = {m.name: m.metadata for m in SeekingReader(f).iter_metadata()}
    t0 = int(meta["scdmpc.export"]["t0_wall_ns"])
    assert meta["scdmpc.export"]["time"] == "simulated" and "config" in meta["scdmpc.run"]
    dt = 200_000_000
    metrics = [m for _, ch, m in msgs if ch.topic == METRICS]
    assert len(metrics) == len(records) == summary["steps"]
    for m in metrics:  # each step's metrics at the end of the step, in simulated time
        step = json.loads(m.data)["step"]
        assert m.log_time == t0 + (step + 1) * dt
    vehicles = [m.log_time - t0 for _, ch, m in msgs if ch.topic == SCENE_VEHICLES]
    substeps = len(records[0].substates)
    assert len(vehicles) == len(records) * (substeps + 1)
    assert np.all(np.diff(vehicles) >= 0) and vehicles[-1] == len(records) * dt
    # playback speed: simulated time spanned by the file equals the run's simulated duration
    assert (max(m.log_time for _, _, m in msgs) - t0) == summary["steps"] * dt


def test_scene_messages_decode_with_the_schema_of_the_foxglove_package(run):
    out, _, _ = run
    official = foxglove.messages.SceneUpdate.get_schema()
    _, msgs = _read_view(out / "view.mcap")
    scene = [(schema, ch, m) for schema, ch, m in msgs if ch.topic.startswith("/scene/")]
    assert {ch.topic for _, ch, _ in scene} == {"/scene/vehicles", "/scene/plans", "/scene/copies", "/scene/map"}
    assert all(schema.name == official.name and schema.encoding == "protobuf" and schema.data == bytes(official.data)
               for schema, _, _ in scene)
    assert all(ch.message_encoding == "protobuf" for _, ch, _ in scene)
    cls = _protobuf_class(bytes(official.data), official.name)
    records = _records(out)
    t0 = min(m.log_time for _, ch, m in msgs if ch.topic == SCENE_VEHICLES)
    dt = 200_000_000
    for _, ch, m in scene:
        update = cls.FromString(m.data)  # raises on anything the official schema does not describe
        assert all(e.frame_id == "lab" for e in update.entities)
        if ch.topic != SCENE_VEHICLES:
            continue
        step, sub = divmod(m.log_time - t0, dt)
        rec = records[min(step, len(records) - 1)] if sub else records.get(step, records[len(records) - 1])
        if sub:  # a plant sub-step: the poses are the lab's sub-step states (independent truth: the raw log)
            k = int(round(sub * len(rec.substates) / dt)) - 1
            x = rec.substates[k]
        else:
            x = rec.states if step in records else rec.end_states
        assert len(update.entities) == 3
        for e in update.entities:
            j = int(e.id.split("/")[1])
            assert e.cubes[0].pose.position.x == pytest.approx(x[j, 0]) and e.cubes[0].pose.position.y == pytest.approx(x[j, 1])


def test_a_lost_agent_is_marked_and_its_plan_removed(run):
    out, _, _ = run
    official = foxglove.messages.SceneUpdate.get_schema()
    cls = _protobuf_class(bytes(official.data), official.name)
    _, msgs = _read_view(out / "view.mcap")
    records = _records(out)
    lost_steps = [k for k, r in records.items() if KILLED in r.lost]
    assert lost_steps and min(lost_steps) >= KILL_STEP
    agents = [json.loads(m.data) for _, ch, m in msgs if ch.topic == AGENTS]
    for a in agents:
        state = {x["id"]: x for x in a["agents"]}[KILLED]
        assert state["lost"] == (a["step"] in lost_steps) and (state["state"] == "lost") == state["lost"]
    last_vehicles = cls.FromString(next(m.data for _, ch, m in reversed(msgs) if ch.topic == SCENE_VEHICLES))
    label = {e.id: e.texts[0].text for e in last_vehicles.entities}
    colour = {e.id: e.cubes[0].color for e in last_vehicles.entities}
    assert label[f"vehicle/{KILLED}"] == f"{KILLED} lost" and colour[f"vehicle/{KILLED}"].r == pytest.approx(0.5)
    last_plans = cls.FromString(next(m.data for _, ch, m in reversed(msgs) if ch.topic == SCENE_PLANS))
    assert last_plans.deletions and {e.id for e in last_plans.entities} == {"plan/0", "plan/2"}


def test_json_channels_validate_against_the_schemas_they_carry(run):
    out, _, _ = run
    _, msgs = _read_view(out / "view.mcap")
    validators: dict[int, jsonschema.Draft202012Validator] = {}
    seen = set()
    for schema, ch, m in msgs:
        if ch.message_encoding != "json":
            continue
        assert schema.encoding == "jsonschema"
        if schema.id not in validators:
            body = json.loads(schema.data)
            jsonschema.Draft202012Validator.check_schema(body)
            validators[schema.id] = jsonschema.Draft202012Validator(body)
        validators[schema.id].validate(json.loads(m.data))
        seen.add(schema.name)
    assert {"scdmpc.ViewMetrics", "scdmpc.AgentStates", "scdmpc.DeliveredPlanMessage", "scdmpc.DeliveredVehicleStates",
            "scdmpc.DeliveredCommand", "scdmpc.DeliveredAgentMetrics", "scdmpc.DeliveredStepRecord"} <= seen


def test_protocol_messages_are_the_recorded_ones_decoded(run):
    out, _, _ = run
    _, raw = read_log(out / "run.mcap")
    prefix = "scdmpc/" + raw[0].topic.split("/")[1]
    expected = sorted((("/dropped" if m.link == "dropped" else "/protocol") + m.topic[len(prefix):], m.log_ns,
                       json.dumps(codec.to_json(m.message), sort_keys=True)) for m in raw if m.message is not None)
    _, msgs = _read_view(out / "view.mcap")
    got = sorted((ch.topic, json.loads(m.data)["delivered_wall_ns"], json.dumps(json.loads(m.data)["message"], sort_keys=True))
                 for _, ch, m in msgs if ch.topic.startswith(("/protocol/", "/dropped/")))
    assert got == expected and any(t.startswith("/protocol/eth/") for t, _, _ in got)


def _resolve(path: str, messages: dict[str, dict]) -> list:
    """Values of a Foxglove message path (``/topic.field[i]`` or ``/topic.array[:]{id==i}.field``)."""
    topic, _, rest = path.partition(".")
    values = [messages[topic]]
    for part in rest.split("."):
        name, _, tail = part.partition("[")
        values = [v[name] for v in values if name in v]
        if tail.startswith(":]"):
            cond = tail[2:].strip("{}")
            values = [x for v in values for x in v]
            if cond:
                key, _, want = cond.partition("==")
                values = [x for x in values if str(x.get(key)) == want]
        elif tail:
            idx = int(tail.rstrip("]"))
            values = [v[idx] for v in values if len(v) > idx]
    return values


def test_the_layouts_resolve_against_the_view_file(run):
    out, _, _ = run
    shipped = json.loads((PROJECT / "deploy" / "foxglove" / "scdmpc-layout.json").read_text())
    assert shipped == layout(None), "regenerate deploy/foxglove/scdmpc-layout.json from deploy.foxglove.layout"
    sized = json.loads((out / "view.layout.json").read_text())
    assert sized == layout(3, (4.0, 4.0))
    _, msgs = _read_view(out / "view.mcap")
    topics = {ch.topic for _, ch, _ in msgs}
    last = {ch.topic: json.loads(m.data) for _, ch, m in msgs if ch.message_encoding == "json"}
    first_agents = next(json.loads(m.data) for _, ch, m in msgs if ch.topic == AGENTS)
    for lay in (shipped, sized):
        panels = lay["configById"]
        assert set(panels["3D!scene"]["topics"]) <= topics
        for panel in panels.values():
            assert panel["foxglovePanelTitle"]
            for p in panel.get("paths", []):
                assert _resolve(p["value"], {**last, AGENTS: first_agents}), p["value"]

        def leaves(node):
            return [node] if isinstance(node, str) else leaves(node["first"]) + leaves(node["second"])

        assert set(leaves(lay["layout"])) == set(panels)
    assert len(sized["configById"]["Plot!pathdev"]["paths"]) == 1 + 3


def test_the_live_view_streams_the_scene_to_a_websocket_client(run):
    _, _, got = run
    assert got["subprotocol"] == "foxglove.sdk.v1"
    by_topic = {ch["topic"]: ch for ch in got["channels"].values()}
    assert by_topic[SCENE_VEHICLES]["schemaName"] == "foxglove.SceneUpdate"
    assert by_topic[SCENE_VEHICLES]["encoding"] == "protobuf"
    assert by_topic[METRICS]["schemaName"] == "scdmpc.ViewMetrics" and by_topic[METRICS]["encoding"] == "json"
    official = foxglove.messages.SceneUpdate.get_schema()
    cls = _protobuf_class(bytes(official.data), official.name)
    scenes = [cls.FromString(data) for topic, _, data in got["data"] if topic == SCENE_VEHICLES]
    assert len(scenes) >= 10 and all(len(s.entities) == 3 for s in scenes)
    metrics = [json.loads(data) for topic, _, data in got["data"] if topic == METRICS]
    assert [m["step"] for m in metrics] == sorted(m["step"] for m in metrics) and metrics
    stamps = [t for topic, t, _ in got["data"] if topic == METRICS]
    assert np.allclose(np.diff(stamps), 200_000_000)  # one step apart in simulated time


def test_view_states_from_hand_built_metrics():
    cfg = build_config({}, [])
    sc = formation(3, 1, cfg)
    view = FleetView(cfg, sc, "scdmpc", substeps=False)
    x = np.array([[*s, 0.0, 0.0] for s in sc.starts])
    plans = np.repeat(x[:, None, :], 16, axis=1)
    base = dict(step=0, solver_time_ns=0, sync_rounds=2, solver_failures=0, deadline_missed=False, inconsistency_m=0.0)
    view.on_metrics(AgentMetrics(sender=0, computation_time_ns=5_000_000, outer_iterations=1, fallback=True, **base))
    view.on_metrics(AgentMetrics(sender=2, computation_time_ns=7_000_000, outer_iterations=3, fallback=False, **base))
    rec = StepRecord(sender="lab", step=0, sim_time_ns=0, states=x, substates=np.zeros((0, 3, 5)), end_states=x,
                     plans=plans, counted=(0, 2), deadline_missed=False, inbox_full=0, lost=(1,))
    out = view.on_step(rec)
    agents = {a["id"]: a for a in json.loads(next(v.data for v in out if v.topic == AGENTS))["agents"]}
    assert [agents[i]["state"] for i in range(3)] == ["fallback", "lost", "ok"]
    metrics = json.loads(next(v.data for v in out if v.topic == METRICS))
    assert metrics["max_computation_time_ms"] == pytest.approx(7.0) and metrics["outer_iterations"] == 3
    cls = _protobuf_class(bytes(foxglove.messages.SceneUpdate.get_schema().data), "foxglove.SceneUpdate")
    labels = {e.id: e.texts[0].text for e in cls.FromString(next(v.data for v in out if v.topic == SCENE_VEHICLES)).entities}
    assert labels == {"vehicle/0": "0 fallback", "vehicle/1": "1 lost", "vehicle/2": "2 outer 3"}


def test_repair_makes_a_cut_log_indexed_again(run, tmp_path, capsys):
    out, _, _ = run
    raw = (out / "run.mcap").read_bytes()
    cut = tmp_path / "run.mcap"
    cut.write_bytes(raw[: int(len(raw) * 0.6)])
    info, readable = read_log(cut)
    assert info.truncated and readable
    assert main(["repair", str(cut)]) == 0
    assert "was truncated" in capsys.readouterr().out
    assert (tmp_path / "run.mcap.orig").read_bytes() == raw[: int(len(raw) * 0.6)]
    with open(cut, "rb") as f:
        reader = SeekingReader(f)
        assert reader.get_summary().chunk_indexes
        again = [(ch.topic, m.log_time, m.data) for _, ch, m in reader.iter_messages(log_time_order=True)]
        meta = {m.name for m in reader.iter_metadata()}
    assert sorted(again) == sorted((m.topic, m.log_ns, m.data) for m in readable) and "scdmpc.run" in meta
    assert main(["repair", str(cut)]) == 0 and "nothing to do" in capsys.readouterr().out
    assert main(["export", str(cut), "--out", str(tmp_path / "v.mcap"), "--quiet"]) == 0


@pytest.mark.parametrize("content", [b"", b"not an mcap file"])
def test_repair_and_export_of_a_foreign_file_give_one_line(tmp_path, capsys, content):
    f = tmp_path / "x.mcap"
    f.write_bytes(content)
    for argv in (["repair", str(f)], ["export", str(f), "--quiet"]):
        assert main(argv) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and "error:" in err and "Traceback" not in err
    assert not (tmp_path / "x.view.mcap").exists() and not list(tmp_path.glob("*.tmp"))
