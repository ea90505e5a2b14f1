"""Working with recorded logs: report, rerun, replay, and logs that are cut, empty, foreign or newer.

The fleet logs come from real runs on loopback (one simulated-clock and one real-time run per
module); the figures' data are checked on a log built by hand with known content.
"""

from __future__ import annotations

import json
import math
import signal
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from mcap.writer import Writer

from common import codec
from common.config import build_config
from common.keys import Keys
from common.messages import PHASE_COMMIT, AgentMetrics, PlanMessage, StepRecord, VehicleStates
from common.nodes import Node
from common.scenario import Scenario, formation
from common.transport import endpoint, free_tcp_port, open_session, reliable_put, session_config
from deploy.cli import main
from deploy.fleet.launch import run_fleet
from deploy.logs.reader import open_run_log, read_log
from deploy.logs.replay import ReplaySchedule
from deploy.logs.report import LAUNCHER_KEYS, compare, recompute
from deploy.logs.rerun import rerun
from lab_sim.recorder import McapRecorder

pytestmark = pytest.mark.xdist_group("fleet")

PROJECT = Path(__file__).resolve().parents[2]


def _fleet_run(tmp_path_factory, name: str, n: int, seed: int, overrides: list[str]) -> tuple[Path, dict]:
    out = tmp_path_factory.mktemp(name)
    cfg = build_config({}, overrides)
    return out, run_fleet(cfg, formation(n, seed, cfg), "scdmpc", out, quiet=True)


@pytest.fixture(scope="module")
def simulated_run(tmp_path_factory):
    # the delays emulated on the wall clock (sim.timing = ideal): the agents' inputs are the deliveries on the links
    return _fleet_run(tmp_path_factory, "sim_fleet", 4, 1,
                      ["network.eth.delay_ms=2", "network.eth.jitter_ms=1", "network.wifi.delay_ms=1", "sim.timing=ideal"])


@pytest.fixture(scope="module")
def modelled_run(tmp_path_factory):
    # the simulated time line (sim.timing = auto with delays and loss): the agents' inputs are the recorded events
    return _fleet_run(tmp_path_factory, "modelled_fleet", 3, 1,
                      ["network.eth.delay_ms=20", "network.eth.jitter_ms=4", "network.wifi.delay_ms=10",
                       "network.eth.loss=0.1", "network.wifi.loss=0.05", "sim.duration_s=8"])


@pytest.fixture(scope="module")
def realtime_run(tmp_path_factory):
    return _fleet_run(tmp_path_factory, "rt_fleet", 3, 2, ["lab.clock=realtime", "lab.time_scale=2", "network.eth.delay_ms=3"])


@pytest.mark.parametrize("which", ["simulated_run", "realtime_run", "modelled_run"])
def test_report_reproduces_the_runs_own_summary(which, request, tmp_path, capsys):
    out, summary = request.getfixturevalue(which)
    assert main(["report", str(out / "run.mcap"), "--out", str(tmp_path / "rep")]) == 0
    assert "equal to" in capsys.readouterr().out
    ours = json.loads((tmp_path / "rep" / "summary.json").read_text())
    assert compare(ours, summary) == []
    lab_keys = set(summary) - set(LAUNCHER_KEYS)
    assert lab_keys == set(ours)
    for name in ("trajectories", "deviation", "computation", "synchronization", "delays"):
        png = tmp_path / "rep" / f"{name}.png"
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    page = (tmp_path / "rep" / "report.html").read_text()
    assert page.count("data:image/png;base64,") == 5 and "Equal to the run" in page


def test_report_notices_a_changed_summary(simulated_run, tmp_path, capsys):
    out, summary = simulated_run
    wrong = dict(summary, path_deviation_m=summary["path_deviation_m"] * 1.01)
    (tmp_path / "s.json").write_text(json.dumps(wrong))
    assert main(["report", str(out / "run.mcap"), "--out", str(tmp_path / "r"), "--no-figures",
                 "--compare", str(tmp_path / "s.json")]) == 1
    assert "path_deviation_m" in capsys.readouterr().out


def test_rerun_reproduces_every_agent_of_a_recorded_run(simulated_run, capsys):
    out, summary = simulated_run
    for agent in range(4):
        assert main(["rerun", str(out / "run.mcap"), "--agent", str(agent)]) == 0
        assert "identical" in capsys.readouterr().out
    assert main(["rerun", str(out / "run.mcap"), "--agent", "2", "--steps", "5:9"]) == 0
    assert "4 compared" in capsys.readouterr().out


def test_rerun_of_a_real_time_run(realtime_run):
    out, _summary = realtime_run
    log = open_run_log(out / "run.mcap")
    for agent in range(3):
        result = rerun(log, Node.agent(agent))
        assert result.divergence is None, result.divergence
        assert result.steps_compared > 10


def test_rerun_of_a_real_time_run_whose_agents_judged_they_had_no_time_to_solve_alike(tmp_path_factory):
    """A budget no step keeps (5 % of the period) and a short hold-off: every agent's commits say no time, then yes
    again for a try, and so on (agent.committed.AlikeGate); the rerun takes each step's answer from the recorded commit
    and reproduces every agent."""
    from common.messages import PHASE_COMMIT, PlanMessage

    out, summary = _fleet_run(tmp_path_factory, "rt_gate", 3, 2, ["lab.clock=realtime", "sim.duration_s=4",
                                                                  "controller.committed_alike_budget=0.05",
                                                                  "controller.committed_alike_holdoff_steps=2"])
    assert summary["collisions"] == 0
    _, msgs = read_log(out / "run.mcap")
    ready = {m.message.alike_ready for m in msgs if isinstance(m.message, PlanMessage) and m.message.phase == PHASE_COMMIT}
    assert ready == {True, False}  # not vacuous: the answers changed during the run
    log = open_run_log(out / "run.mcap")
    for agent in range(3):
        result = rerun(log, Node.agent(agent))
        assert result.divergence is None, result.divergence
        assert result.steps_compared > 10


def test_rerun_reproduces_agents_that_asked_for_lost_commits_again(tmp_path_factory):
    """30 % loss on the Ethernet: lost commits are asked for again and answered (both in the log); the rerun feeds
    an agent the answers it got, leaves out the requests and answers it sent, and reproduces every agent."""
    from common.messages import PHASE_RESEND, PHASE_RESENT, PlanMessage

    out, summary = _fleet_run(tmp_path_factory, "lossy_fleet", 3, 1, ["network.eth.loss=0.3", "network.eth.delay_ms=2",
                                                                     "sim.duration_s=4", "lab.step_timeout_s=0.5",
                                                                     "sim.timing=ideal"])
    assert summary["collisions"] == 0
    _, msgs = read_log(out / "run.mcap")
    phases = {m.message.phase for m in msgs if isinstance(m.message, PlanMessage) and m.link == "eth"}
    assert {PHASE_RESEND, PHASE_RESENT} <= phases
    log = open_run_log(out / "run.mcap")
    for agent in range(3):
        result = rerun(log, Node.agent(agent))
        assert result.divergence is None, (agent, result.divergence)
        assert result.steps_compared >= 15


def _rewrite(src: Path, dst: Path, change) -> None:
    """Copy a log message by message; change(topic, data) may return new bytes for a message."""
    info, msgs = read_log(src, decode=False)
    with open(dst, "wb") as f_out:
        w = Writer(f_out)
        w.start()
        for name, meta in info.metadata.items():
            w.add_metadata(name, meta)
        channels: dict[tuple, int] = {}
        for m in msgs:
            key = (m.topic, m.encoding, tuple(sorted(m.metadata.items())))
            if key not in channels:
                channels[key] = w.register_channel(m.topic, m.encoding, 0, dict(m.metadata))
            w.add_message(channels[key], m.log_ns, change(m.topic, m.data) or m.data, m.publish_ns)
        w.finish()


def test_rerun_catches_a_deliberately_altered_message(simulated_run, tmp_path, capsys):
    out, _ = simulated_run
    keys = Keys(open_run_log(out / "run.mcap").keys.run_id)
    target = {"done": False, "step": None}

    def alter(topic: str, data: bytes) -> bytes | None:
        if keys.link_ends(topic) != (0, 1):
            return None
        msg = codec.decode(data)
        if msg.phase != PHASE_COMMIT or msg.step < 2 or msg.step != (target["step"] or msg.step):
            return None
        target.update(done=True, step=msg.step)
        # 20 cm on the start of agent 0's commit to agent 1 (every copy): at the next step agent 1 finds vehicle 0 off
        # that plan
        return codec.encode(PlanMessage(**{**msg.__dict__, "plans": msg.plans + np.array([0.2, 0, 0, 0, 0])}))

    _rewrite(out / "run.mcap", tmp_path / "altered.mcap", alter)
    assert target["done"]
    # the receiver computes from the altered input (the commit counts at the next step); the sender's recorded
    # output no longer matches it
    for agent, step in ((1, target["step"] + 1), (0, target["step"])):
        assert main(["rerun", str(tmp_path / "altered.mcap"), "--agent", str(agent)]) == 1
        text = capsys.readouterr().out
        assert f"agent {agent}: DIVERGES at step {step}," in text and "field" in text, text
    assert "field plans" in text and "max abs difference 0.2" in text


def test_rerun_of_a_modelled_run_replays_its_events_and_catches_an_altered_one(modelled_run, tmp_path):
    out, summary = modelled_run
    log = open_run_log(out / "run.mcap")
    for agent in range(3):
        result = rerun(log, Node.agent(agent))
        assert result.divergence is None, (agent, result.divergence)
        assert result.steps_compared == summary["steps"]
    keys = log.keys
    target = {"done": False, "step": None}

    def alter(topic: str, data: bytes) -> bytes | None:
        # 20 cm on the start of the first commit of agent 0 that agent 1 gets from step 2 on (every copy): at the next
        # step agent 1 finds vehicle 0 off that plan, and holds
        if topic != keys.event(1):
            return None
        ev = codec.decode(data)
        if ev.kind != "plan":
            return None
        msg = codec.decode(ev.payload.tobytes())
        if msg.sender != 0 or msg.phase != PHASE_COMMIT or msg.step < 2 or msg.step != (target["step"] or msg.step):
            return None
        target.update(done=True, step=msg.step)
        payload = codec.encode(PlanMessage(**{**msg.__dict__, "plans": msg.plans + np.array([0.2, 0, 0, 0, 0])}))
        return codec.encode(replace(ev, payload=np.frombuffer(payload, dtype=np.uint8)))

    _rewrite(out / "run.mcap", tmp_path / "altered.mcap", alter)
    assert target["done"]
    d = rerun(open_run_log(tmp_path / "altered.mcap"), Node.agent(1)).divergence
    assert d is not None and d.step == target["step"] + 1 and d.field == "plans", d


def test_replay_schedule_orders_filters_and_renames(simulated_run):
    out, _ = simulated_run
    info, msgs = read_log(out / "run.mcap")
    prefix = Keys(info.metadata["scdmpc.run"]["run_id"]).prefix
    all_items = ReplaySchedule.build(msgs, prefix, None, None)
    assert [i.offset_ns for i in all_items.items] == sorted(i.offset_ns for i in all_items.items)
    assert all_items.items[0].offset_ns == 0
    assert all(not i.key.startswith("/") for i in all_items.items)
    truth = ReplaySchedule.build(msgs, prefix, "other/run", ["*/lab/truth"], start_offset_s=1.0)
    expected = [m for m in msgs if m.topic.endswith("/lab/truth") and m.log_ns >= min(x.log_ns for x in msgs) + 1e9]
    assert len(truth.items) == len(expected) > 0
    assert {i.key for i in truth.items} == {"other/run/lab/truth"}
    assert [i.payload for i in truth.items] == [m.data for m in expected]


def _start_replay(log: Path, *extra: str) -> tuple[subprocess.Popen, str]:
    ep = endpoint(free_tcp_port())
    proc = subprocess.Popen([sys.executable, "-m", "deploy.cli", "replay", str(log), "--listen", ep, *extra],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=PROJECT)
    line = proc.stdout.readline()  # type: ignore[union-attr]
    assert "ready on" in line, line
    return proc, ep


def test_replay_republishes_at_the_recorded_timing_for_a_live_subscriber(simulated_run):
    out, _ = simulated_run
    info, msgs = read_log(out / "run.mcap")
    recorded = [m for m in msgs if m.topic.endswith("/lab/truth")]
    proc, ep = _start_replay(out / "run.mcap", "--topics", "*/lab/truth", "--prefix", "rp/x", "--rate", "4",
                             "--start-paused")
    got: list[tuple[float, bytes]] = []
    try:
        with open_session(session_config("client", connect=[ep])) as s:
            sub = s.declare_subscriber("rp/x/lab/truth", lambda smp: got.append((time.monotonic(), smp.payload.to_bytes())))
            deadline = time.monotonic() + 5
            while not got and time.monotonic() < deadline:  # resume until the first message arrives
                reliable_put(s, "rp/x/replay/control", b"resume")
                time.sleep(0.1)
            assert proc.wait(timeout=120) == 0
            time.sleep(0.2)
            sub.undeclare()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert [p for _, p in got] == [m.data for m in recorded]
    played = got[-1][0] - got[0][0]
    span = (recorded[-1].log_ns - recorded[0].log_ns) / 1e9 / 4
    assert played == pytest.approx(span, rel=0.15, abs=0.05)
    codec.decode(got[0][1], VehicleStates)


def test_replay_loops_until_stopped_cleanly(simulated_run):
    out, _ = simulated_run
    proc, ep = _start_replay(out / "run.mcap", "--topics", "*/lab/truth", "--rate", "50", "--loop")
    try:
        time.sleep(1.0)
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=10) == 0
        text = proc.stdout.read()  # type: ignore[union-attr]
        assert "looping" in text and "stopped" in text
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


# -- a hand-built log with known content ------------------------------------------------------------------
def _hand_built_log(path: Path, cfg, steps: int = 10, offsets=(0.0, 0.1), delay_ms: float = 5.0,
                    recorder_schema: str | None = None, message_schema_bump: bool = False) -> Scenario:
    """Two vehicles driving straight up at 0.5 m/s, vehicle j displaced sideways by offsets[j]."""
    scenario = Scenario(area_m=(4.0, 4.0), starts=((1.0, 0.5, math.pi / 2), (2.0, 0.5, math.pi / 2)),
                        goals=((1.0, 3.5, math.pi / 2), (2.0, 3.5, math.pi / 2)), approach_m=0.0, seed=7, source="file")
    keys = Keys("hand")
    meta = {"config": cfg.to_dict(), "scenario": scenario.to_dict(), "run_id": "hand", "controller": "scdmpc",
            "clock": "simulated", "time_scale": 1.0}
    rec = McapRecorder(path, meta)
    if recorder_schema is not None:
        rec._writer.add_metadata("scdmpc.run", {**{k: v if isinstance(v, str) else json.dumps(v) for k, v in meta.items()},
                                                "recorder_schema": recorder_schema})
    dt, n_p = cfg.controller.dt_s, cfg.controller.horizon_steps
    t0 = 1_000_000_000_000
    for k in range(steps + 1):
        y = 0.5 + 0.5 * dt * k
        states = np.array([[1.0 + offsets[0], y, math.pi / 2, 0.5, 0.0], [2.0 + offsets[1], y, math.pi / 2, 0.5, 0.0]])
        now = t0 + k * 200_000_000
        if k == steps:
            break
        for j in range(2):
            m = AgentMetrics(sender=j, step=k, computation_time_ns=(j + 1) * (k + 1) * 1_000_000, solver_time_ns=1000,
                             sync_rounds=2, outer_iterations=1, solver_failures=0, fallback=False, deadline_missed=False,
                             inconsistency_m=0.0, neighbours=(1 - j,))
            rec.write(keys.metrics(j), codec.encode(m), link="sim", src=f"agent/{j}", dst="lab", publish_ns=now, log_ns=now + 1)
        plan_msg = PlanMessage(sender=0, step=k, outer=0, round=0, phase=0, vehicle_ids=np.array([0, 1]),
                               plans=np.zeros((2, n_p + 1, 5)))
        payload = codec.encode(plan_msg)
        if message_schema_bump and k == 3:
            payload = payload.replace(b"\xa1v\x01", b"\xa1v\x02", 1)
        rec.write(keys.link(0, 1), payload, link="eth", src="agent/0", dst="agent/1", publish_ns=now,
                  log_ns=now + int(delay_ms * 1e6))
        nxt = states.copy()
        nxt[:, 1] += 0.5 * dt
        plans = np.repeat(states[:, None, :], n_p + 1, axis=1)
        record = StepRecord(sender="lab", step=k, sim_time_ns=k * 200_000_000, states=states,
                            substates=np.array([states, nxt]), end_states=nxt, plans=plans, counted=(0, 1),
                            deadline_missed=False, inbox_full=0)
        rec.write(keys.step_record(), codec.encode(record), link="sim", src="lab", dst="recorder", publish_ns=now + 2,
                  log_ns=now + 2)
    rec.close()
    return scenario


def test_report_figures_data_on_a_hand_built_log(tmp_path, capsys):
    cfg = build_config({}, [])
    _hand_built_log(tmp_path / "hand.mcap", cfg)
    r = recompute(open_run_log(tmp_path / "hand.mcap"))
    path_dev = np.array([p["path_dev_m"] for p in r.metrics.per_step])
    assert np.allclose(path_dev[:, 0], 0.0, atol=1e-6) and np.allclose(path_dev[:, 1], 0.1, atol=1e-6)
    assert r.summary["path_deviation_m"] == pytest.approx((0.0 + 0.1 * 10) / 2, abs=1e-5)
    assert r.summary["steps"] == 10 and r.summary["min_distance_m"] == pytest.approx(1.1)
    comp = {s: [r.agent_metrics[k][Node.agent(s)].computation_time_ns / 1e6 for k in range(10)] for s in (0, 1)}
    assert comp[1] == [2.0 * (k + 1) for k in range(10)]
    assert r.summary["max_computation_time_ms"] == pytest.approx(20.0)
    assert r.link_delays_ms == {"eth:0->1": [5.0] * 10}
    assert r.summary["network"]["eth_delay_ms"]["count"] == 10
    assert r.summary["network"]["eth_delay_ms"]["mean"] == pytest.approx(5.0)
    assert r.summary["sync_rounds_max"] == 2
    assert main(["report", str(tmp_path / "hand.mcap"), "--out", str(tmp_path / "rep"), "--instants", "0,1"]) == 0
    assert (tmp_path / "rep" / "trajectories.png").stat().st_size > 10_000


def test_a_truncated_log_gives_a_partial_report(simulated_run, tmp_path, capsys):
    out, summary = simulated_run
    raw = (out / "run.mcap").read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(raw[: len(raw) // 2])
    assert main(["report", str(cut), "--out", str(tmp_path / "rep"), "--no-figures"]) == 0
    err = capsys.readouterr().err
    assert "TRUNCATED" in err and "summary of steps 0.." in err
    partial = json.loads((tmp_path / "rep" / "summary.json").read_text())
    assert partial["log_truncated"] is True and 0 < partial["steps"] < summary["steps"]


@pytest.mark.parametrize("command", ["report", "rerun", "replay"])
@pytest.mark.parametrize("content", ["empty", "foreign", "newer", "nothing"])
def test_bad_logs_give_one_line_errors(command, content, tmp_path, capsys):
    f = tmp_path / "x.mcap"
    if content == "empty":
        f.write_bytes(b"")
    elif content == "foreign":
        f.write_bytes(b"PK\x03\x04 a zip file, not a log")
    elif content == "newer":
        _hand_built_log(f, build_config({}, []), recorder_schema="99")
    else:  # a valid MCAP file without any run in it
        with open(f, "wb") as fh:
            w = Writer(fh)
            w.start()
            w.finish()
    extra = {"report": ["--out", str(tmp_path / "o")], "rerun": ["--agent", "0"], "replay": []}[command]
    assert main([command, str(f), *extra]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith(f"scdmpc {command}: error:"), err
    assert "Traceback" not in err
    if content == "newer":
        assert "recorder schema 99" in err


def test_a_message_of_a_newer_schema_is_skipped_with_a_note(tmp_path, capsys):
    _hand_built_log(tmp_path / "h.mcap", build_config({}, []), message_schema_bump=True)
    assert main(["report", str(tmp_path / "h.mcap"), "--out", str(tmp_path / "o"), "--no-figures"]) == 0
    err = capsys.readouterr().err
    assert "1 messages of another message schema" in err and "schema version 2" in err


def test_a_log_written_before_the_plant_choice_is_read_as_the_ideal_plant():
    """Every run before `lab.plant` existed ran on the ideal plant; its report must not count collisions with the
    µCar's footprint (the new default)."""
    from deploy.logs.reader import run_header

    scenario = formation(2, 1, build_config({}, []))
    old = build_config({}, []).to_dict()
    del old["lab"]["plant"]
    meta = {"scdmpc.run": {"config": json.dumps(old), "scenario": json.dumps(scenario.to_dict()), "run_id": "old",
                           "controller": "scdmpc", "clock": "simulated", "time_scale": "1.0", "recorder_schema": "3"}}
    assert run_header(Path("old.mcap"), meta, 1).cfg.lab.plant == "ideal"
    meta["scdmpc.run"]["config"] = json.dumps(build_config({}, []).to_dict())
    assert run_header(Path("new.mcap"), meta, 1).cfg.lab.plant == "cpm"
