"""The networked fleet, with real processes on loopback: summary, MCAP content, delays, scoping, faults.

Every test asserts that no process it started is left behind.
"""

from __future__ import annotations

import json
import math
import os
import signal
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import SeekingReader

from agent.committed import interaction_radii_m
from common import codec
from common.config import build_config
from common.keys import Keys
from common.messages import VehicleStates
from common.nodes import Node
from common.runspec import RunSpec
from common.scenario import formation
from common.transport import free_tcp_port, open_session, reliable_put, session_config
from deploy.cli import main as cli_main
from deploy.fleet.launch import Fleet, FleetError, run_fleet
from deploy.inprocess import simulate
from deploy.logs.reader import read_log

pytestmark = pytest.mark.xdist_group("fleet")  # one fleet at a time: 2 cores

DECISION_KEYS = ("reached_formation", "steps", "collisions", "safety_violations", "fallbacks", "outer_iterations_max",
                 "sync_rounds_max")


def _assert_all_gone(summary: dict) -> None:
    for p in summary["processes"]:
        assert p["exit_status"] is not None
        with pytest.raises(ProcessLookupError):
            os.kill(p["pid"], 0)


def _run(tmp_path: Path, n: int, seed: int, overrides: list[str], **kw) -> tuple[dict, Path]:
    cfg = build_config({}, overrides)
    out = tmp_path / "fleet"
    summary = run_fleet(cfg, formation(n, seed, cfg), kw.pop("controller", "scdmpc"), out, quiet=True, **kw)
    return summary, out


def test_simulated_fleet_matches_the_inprocess_sim_and_logs_everything(tmp_path):
    summary, out = _run(tmp_path, 3, 1, [])
    _assert_all_gone(summary)
    cfg = build_config({}, [])
    ref = simulate(formation(3, 1, cfg), cfg, "scdmpc").summary
    for key in DECISION_KEYS:
        assert summary[key] == ref[key], key
    assert summary["path_deviation_m"] == pytest.approx(ref["path_deviation_m"], rel=0.01)
    assert summary["min_distance_m"] == pytest.approx(ref["min_distance_m"], abs=1e-6)
    assert {p["role"] for p in summary["processes"]} == {"lab", "agent"} and len(summary["processes"]) == 4
    assert set(ref) <= set(summary)

    info, msgs = read_log(out / "run.mcap")
    assert not info.truncated
    run_meta = info.metadata["scdmpc.run"]
    assert json.loads(run_meta["scenario"])["vehicles"][0]["start"] == list(formation(3, 1, cfg).starts[0])
    for m in msgs:
        assert {"link", "src", "dst"} <= set(m.metadata), m.topic
        assert m.link in ("eth", "wifi", "sim", "dropped")
        assert m.error is None, (m.topic, m.error)
        if m.link in ("eth", "wifi"):
            assert m.log_ns >= m.publish_ns
    eth = [m for m in msgs if m.link == "eth"]
    assert len(eth) == summary["network"]["messages_relayed"] > 0
    # indexed: the seeking reader finds every message through the chunk and message indexes, and a
    # time window read through the index holds exactly the messages logged in it
    with open(out / "run.mcap", "rb") as f:
        reader = SeekingReader(f)
        index = reader.get_summary()
        assert index.chunk_indexes and all(c.message_index_offsets for c in index.chunk_indexes)
        assert {c.compression for c in index.chunk_indexes} == {"zstd"}
        seeking = [(ch.topic, m.log_time, m.data) for _, ch, m in reader.iter_messages(log_time_order=True)]
        assert len(seeking) == len(msgs) == index.statistics.message_count
        assert sorted(seeking) == sorted((m.topic, m.log_ns, m.data) for m in msgs)
        lo, hi = msgs[len(msgs) // 3].log_ns, msgs[2 * len(msgs) // 3].log_ns
        window = list(reader.iter_messages(starting_at=lo, ending_before=hi))
        assert len(window) == sum(lo <= m.log_ns < hi for m in msgs) > 0

    # scoping: every relayed commit went between two vehicles within the sending radius in that step
    truth = {m.message.step: m.message for m in msgs if m.topic.endswith("/lab/truth")}
    # the log keeps what the agents were told (the positioning's poses, 20 ms old and noisy) and the truth apart
    lists = [m.message for m in msgs if m.link == "wifi" and isinstance(m.message, VehicleStates)]
    assert lists and all(s.pose_age_ns == 20_000_000 for s in lists)
    off = max(np.abs(s.states[:, :2] - truth[s.step].states[:, :2]).max() for s in lists if s.step in truth)
    assert 0 < off <= cfg.lab.localization_noise_m + cfg.vehicle.max_speed_mps * 0.02 + 1e-9
    records = {m.message.step: m.message for m in msgs if m.topic.endswith("/lab/step")}
    assert all(np.array_equal(truth[k].states, records[k].states) for k in records)
    keys = Keys(run_meta["run_id"])
    sending = interaction_radii_m(cfg)[1]
    for m in eth:
        src, dst = keys.link_ends(m.topic)
        xy = truth[m.message.step].states[:, :2]
        assert np.hypot(*(xy[src] - xy[dst])) < sending, (m.message.step, src, dst)


# the standard deviation of the lab's own added latency allowed on a shared machine: loaded CI runs measured
# 3.08 and 3.56 ms for the 2 ms WiFi jitter and 6.12 ms for the 4 ms Ethernet jitter; with 2.6 ms a jitter
# applied twice (4 and 8 ms) still fails the bound
RELAY_SPREAD_MS = 2.6


def test_measured_delays_match_the_configured_delays(tmp_path):
    # the lab's relay on the wall clock (sim.timing = ideal; with auto the delays would go on the simulated time line)
    summary, out = _run(tmp_path, 3, 1, ["network.eth.delay_ms=20", "network.eth.jitter_ms=4", "sim.timing=ideal",
                                          "network.wifi.delay_ms=10", "network.wifi.jitter_ms=2", "sim.duration_s=6"])
    _assert_all_gone(summary)
    _, msgs = read_log(out / "run.mcap")
    for kind, mean, std in (("eth", 20.0, 4.0), ("wifi", 10.0, 2.0)):
        d = np.array([(m.log_ns - m.publish_ns) / 1e6 for m in msgs if m.link == kind])
        assert len(d) > 100
        # the measured delay is the injected one plus the relay's own latency (the lab wakes up and
        # puts a little after a message is due, more on a busy machine): never below the injected
        # median by more than sampling noise, at most 3 ms above it (CI machines are shared)
        assert -1.0 < np.median(d) - mean < 3.0, (kind, np.median(d))
        # jitter: robust standard deviation (IQR / 1.349 for a normal), insensitive to the rare
        # delivery the lab makes late when the machine is busy (that tail is the relay's added latency).
        # The relay's own latency spreads too, independently of the injected jitter, so they add in
        # quadrature: up to RELAY_SPREAD_MS of it on a shared machine (docs/fleet-results.md, the relay's floor)
        q25, q75 = np.percentile(d, [25, 75])
        robust = (q75 - q25) / 1.349
        assert 0.7 * std < robust < math.hypot(1.4 * std, RELAY_SPREAD_MS), (kind, robust)
    # decisions do not depend on wall-clock delays in simulated mode
    ref, _ = _run(tmp_path / "ref", 3, 1, ["sim.duration_s=6"])
    assert summary["path_deviation_m"] == pytest.approx(ref["path_deviation_m"], rel=1e-9)


MODELLED = ["network.eth.delay_ms=20", "network.eth.jitter_ms=4", "network.wifi.delay_ms=10", "network.wifi.jitter_ms=2",
            "network.eth.loss=0.1", "network.wifi.loss=0.1"]


@pytest.mark.parametrize("controller, n, seed", [("scdmpc", 4, 1), ("cmpc", 3, 2)])
def test_delays_and_loss_on_the_simulated_time_line_give_the_in_process_runs_decisions(tmp_path, controller, n, seed):
    # sim.timing = auto with delays and loss: the lab runs the in-process run's time line, the agents its activations
    overrides = [*MODELLED, "sim.duration_s=8"]
    summary, out = _run(tmp_path, n, seed, overrides, controller=controller)
    _assert_all_gone(summary)
    cfg = build_config({}, overrides)
    ref = simulate(formation(n, seed, cfg), cfg, controller).summary
    assert ref["network"]["messages_dropped"]["wifi"] > 0  # the case has losses
    assert {k: summary[k] for k in ref} == ref  # every key, computation times and network statistics too
    # the log is on the simulated clock: the recorded delays are the modelled ones, and each controller's
    # events are there
    info, msgs = read_log(out / "run.mcap")
    assert (max(m.log_ns for m in msgs) - min(m.log_ns for m in msgs)) / 1e9 == pytest.approx(summary["steps"] * 0.2, abs=0.05)
    wifi = [(m.log_ns - m.publish_ns) / 1e6 for m in msgs if m.link == "wifi"]
    assert np.median(wifi) == pytest.approx(10.0, abs=0.5)
    keys = Keys(info.metadata["scdmpc.run"]["run_id"])
    node = "central" if controller == "cmpc" else "0"
    assert any(m.topic == keys.event(Node.parse(node)) for m in msgs)
    assert cli_main(["rerun", str(out / "run.mcap"), "--agent", node]) == 0


def test_an_agent_killed_on_the_simulated_time_line_leaves_the_others_driving(tmp_path):
    summary, _ = _run(tmp_path, 4, 2, [*MODELLED, "sim.duration_s=10"], kills=[(1, 10)])
    _assert_all_gone(summary)
    assert summary["agents_lost"] == ["1"]
    assert summary["steps"] == 50 and summary["collisions"] == 0


def test_loss_is_counted_and_survived_in_real_time(tmp_path):
    summary, out = _run(tmp_path, 3, 1, ["network.eth.loss=0.1", "network.wifi.loss=0.05", "lab.clock=realtime",
                                          "sim.duration_s=5"])
    _assert_all_gone(summary)
    net = summary["network"]
    eth_total = net["messages_relayed"] + net["messages_dropped"]["eth"]
    assert 0.06 < net["messages_dropped"]["eth"] / eth_total < 0.14
    _, msgs = read_log(out / "run.mcap")
    dropped = [m for m in msgs if m.link == "dropped"]
    assert len(dropped) == sum(v for k, v in net["messages_dropped"].items() if k in ("eth", "wifi", "unmatched"))
    assert summary["collisions"] == 0


def test_killed_agent_does_not_take_the_fleet_down(tmp_path):
    summary, out = _run(tmp_path, 4, 2, ["sim.duration_s=10"], kills=[(1, 10)])
    _assert_all_gone(summary)
    assert summary["agents_lost"] == ["1"]
    assert len(summary["process_failures"]) == 1 and "agent-1" in summary["process_failures"][0]
    assert summary["steps"] == 50, "the lab and the other agents kept running to the end"
    assert summary["collisions"] == 0
    _, msgs = read_log(out / "run.mcap")
    truth = sorted((m.message for m in msgs if m.topic.endswith("/lab/truth")), key=lambda s: s.step)
    lost_at = next(s.step for s in truth if not s.controlled_mask()[1])
    stopped_at = next(s.step for s in truth if s.step >= lost_at and abs(s.states[1, 3]) < 1e-9)
    cfg = build_config({}, [])
    # on its last command's plan, which ends at rest within the horizon
    assert stopped_at - lost_at <= cfg.controller.horizon_steps + 1, "its vehicle stops by the end of its plan"
    for s in truth[lost_at:]:
        d = np.hypot(*(s.states[:, :2] - s.states[1, :2]).T)
        d[1] = np.inf
        assert d.min() >= 0.24, "nobody hits the stopped vehicle"


def test_malformed_messages_are_counted_and_dropped_and_netem_changes_links(tmp_path, capsys):
    # still running for netem; no access control: an anonymous client reaches every receiver, which must check
    cfg = build_config({}, ["sim.stop_at_formation=false", "sim.duration_s=20", "lab.access_control=false"])
    out = tmp_path / "fleet"
    result: dict = {}

    def go() -> None:
        result["summary"] = run_fleet(cfg, formation(3, 1, cfg), "scdmpc", out, quiet=True)

    t = threading.Thread(target=go)
    t.start()
    try:
        deadline = time.monotonic() + 60
        while not (out / "run_spec.json").exists() and time.monotonic() < deadline:
            time.sleep(0.05)
        spec = RunSpec.read(out / "run_spec.json")
        keys = Keys(spec.run_id)
        good = codec.encode(VehicleStates(sender="x", step=0, sim_time_ns=0, states=np.zeros((3, 5))))
        with open_session(session_config("client", connect=[spec.endpoint])) as s:
            got_progress = threading.Event()
            sub = s.declare_subscriber(keys.progress(), lambda _: got_progress.set())
            assert got_progress.wait(60), "the fleet did not start"
            for key in (keys.egress(0), keys.command(0), keys.metrics(0), keys.link(1, 0), keys.state(0), keys.control()):
                for payload in (b"\x00garbage", good[: len(good) // 2], good):
                    s.put(key, payload)
            sub.undeclare()
        assert cli_main(["netem", "--run", str(out), "eth", "--delay", "3", "--jitter", "0.5"]) == 0
        assert cli_main(["netem", "--run", str(out), "eth:0->9x", "--delay", "3"]) == 2
        assert "expected wifi, eth" in capsys.readouterr().err
    finally:
        t.join(120)
    summary = result["summary"]
    _assert_all_gone(summary)
    malformed = summary["network"]["messages_malformed"]
    for key in (keys.egress(0), keys.command(0), keys.metrics(0), keys.control()):
        assert malformed.get(key, 0) >= 2, key
    assert summary["reached_formation"] and summary["collisions"] == 0
    assert "malformed" in (out / "logs" / "agent-0.log").read_text()
    assert summary["network_config"]["eth"] == {"delay_ms": 3.0, "jitter_ms": 0.5, "loss": 0.0}
    _, msgs = read_log(out / "run.mcap")
    changes = [m.json() for m in msgs if m.topic == keys.netem()]
    assert len(changes) == 1 and changes[0]["target"] == "eth" and changes[0]["settings"]["delay_ms"] == 3.0


def test_cmpc_runs_as_one_process_against_the_same_lab(tmp_path):
    summary, _ = _run(tmp_path, 3, 1, [], controller="cmpc")
    _assert_all_gone(summary)
    assert {p["role"] for p in summary["processes"]} == {"lab", "central"}
    cfg = build_config({}, [])
    ref = simulate(formation(3, 1, cfg), cfg, "cmpc").summary
    assert summary["reached_formation"] and summary["steps"] == ref["steps"]
    assert summary["path_deviation_m"] == pytest.approx(ref["path_deviation_m"], rel=0.01)
    out = tmp_path / "fleet"
    assert cli_main(["report", str(out / "run.mcap"), "--out", str(tmp_path / "report"), "--no-figures"]) == 0
    assert cli_main(["rerun", str(out / "run.mcap"), "--agent", "central"]) == 0


@pytest.mark.slow
@pytest.mark.parametrize("clock", ["simulated", "realtime"])
def test_six_vehicle_fleet_reaches_the_formation(tmp_path, clock):
    # real time at half speed: the suite runs on 2 cores next to other tests, and 7 processes at full
    # speed then miss deadlines (docs/fleet-results.md has the full-speed numbers, measured alone)
    summary, _ = _run(tmp_path, 6, 1, [f"lab.clock={clock}", "lab.time_scale=2"])
    _assert_all_gone(summary)
    assert len(summary["processes"]) == 7
    assert summary["reached_formation"] and summary["collisions"] == 0
    if clock == "simulated":
        cfg = build_config({}, [])
        ref = simulate(formation(6, 1, cfg), cfg, "scdmpc").summary
        assert summary["path_deviation_m"] == pytest.approx(ref["path_deviation_m"], rel=0.01)


def test_log_stays_readable_when_the_lab_is_killed(tmp_path):
    cfg = build_config({}, ["sim.stop_at_formation=false", "sim.duration_s=30"])
    out = tmp_path / "fleet"
    started: dict = {}
    errors: list = []

    def go() -> None:
        try:
            run_fleet(cfg, formation(3, 1, cfg), "scdmpc", out, quiet=True, on_started=lambda f: started.update(f=f))
        except Exception as exc:  # noqa: BLE001 - the launcher must report the dead lab
            errors.append(exc)

    t = threading.Thread(target=go)
    t.start()
    deadline = time.monotonic() + 60
    while (not started or started["f"].last_step < 40) and time.monotonic() < deadline:  # the lab's progress
        time.sleep(0.05)
    fleet = started["f"]
    lab = fleet.procs["lab"]
    os.kill(lab.pid, 9)
    t.join(60)
    assert errors and "lab process exited with status -9" in str(errors[0])
    for p in fleet.procs.values():
        assert p.returncode is not None
        with pytest.raises(ProcessLookupError):
            os.kill(p.pid, 0)
    info, msgs = read_log(out / "run.mcap")
    assert info.truncated and len(msgs) > 100
    assert any(m.topic.endswith("/lab/truth") for m in msgs)


def test_an_agent_frozen_past_its_lease_rejoins(tmp_path):
    """SIGSTOP an agent until the lab has lost it (liveliness lease), then SIGCONT: the lab re-admits it, its
    vehicle takes commands again, and the run ends with nobody lost (issue 16, item 1)."""
    cfg = build_config({}, ["sim.stop_at_formation=false", "sim.duration_s=30"])
    out = tmp_path / "fleet"
    started: dict = {}
    result: dict = {}

    def go() -> None:
        result["summary"] = run_fleet(cfg, formation(3, 1, cfg), "scdmpc", out, quiet=True,
                                      on_started=lambda f: started.update(f=f))

    t = threading.Thread(target=go)
    t.start()
    deadline = time.monotonic() + 90
    while (not started or started["f"].last_step < 10) and time.monotonic() < deadline:
        time.sleep(0.05)
    agent = started["f"].procs["agent-1"]
    lab_log = out / "logs" / "lab.log"
    os.kill(agent.pid, signal.SIGSTOP)
    try:
        while "agent 1 is gone" not in lab_log.read_text() and time.monotonic() < deadline:
            time.sleep(0.1)
    finally:
        os.kill(agent.pid, signal.SIGCONT)
    t.join(120)
    summary = result["summary"]
    _assert_all_gone(summary)
    text = lab_log.read_text()
    assert "agent 1 is gone" in text and "agent 1 is back" in text
    assert summary["agents_lost"] == [] and summary["agent_rejoins"] == 1
    assert summary["collisions"] == 0 and summary["reached_formation"]
    # the steps after the rejoin are answered again by everyone: at most the rejoin step itself waits
    _, msgs = read_log(out / "run.mcap")
    records = [m.message for m in msgs if m.topic.endswith("/lab/step")]
    lost_steps = [r.step for r in records if 1 in r.lost]
    assert lost_steps and lost_steps == list(range(lost_steps[0], lost_steps[-1] + 1))
    back = lost_steps[-1] + 1
    assert all(1 in r.counted for r in records if r.step > back + 1)
    assert cli_main(["report", str(out / "run.mcap"), "--out", str(tmp_path / "report"), "--no-figures"]) == 0


def test_a_flood_of_malformed_and_oversized_messages_is_bounded(tmp_path):
    """Issue 16, item 4: 3 000 malformed messages on 300 distinct keys and 30 messages of 2 MB on the agents'
    keys: counted in a bounded table, recorded with their first 256 bytes, logged a few times, dropped
    unread when oversized; the decisions of the run are those of the same run without the flood. Without access
    control, which would refuse the anonymous flooder (test_access.py)."""
    cfg = build_config({}, ["lab.access_control=false"])
    out = tmp_path / "fleet"
    flood: dict = {}

    def on_started(fleet) -> None:
        keys = fleet.keys
        with open_session(session_config("client", connect=[fleet.spec.endpoint])) as s:
            for k in range(3000):
                reliable_put(s, f"{keys.prefix}/agent/x{k % 300}/metrics", b"\x00junk" * 200)
            for k in range(30):  # blocking puts: none is dropped on the way, every one must be counted
                reliable_put(s, keys.egress(k % 3), b"\x01" * 2_000_000)
                reliable_put(s, keys.state(1), b"\x01" * 2_000_000)  # straight at agent 1's inbox
        flood["done"] = True

    summary = run_fleet(cfg, formation(3, 1, cfg), "scdmpc", out, quiet=True, on_started=on_started)
    _assert_all_gone(summary)
    assert flood.get("done")
    ref = simulate(formation(3, 1, cfg), cfg, "scdmpc").summary
    for key in DECISION_KEYS:
        assert summary[key] == ref[key], key
    net = summary["network"]
    malformed = net["messages_malformed"]
    assert len(malformed) <= 33 and sum(malformed.values()) == 3000 and malformed["(other keys)"] == 3000 - 32 * 10
    assert net["messages_dropped"]["oversized"] == 60  # the lab sees those on the state key too (a forgery)
    lab_log = (out / "logs" / "lab.log").read_text().splitlines()
    assert len(lab_log) < 200, len(lab_log)
    assert "oversized messages dropped: 30" in (out / "logs" / "agent-1.log").read_text()
    assert (out / "run.mcap").stat().st_size < 3_000_000
    _, msgs = read_log(out / "run.mcap")
    junk = [m for m in msgs if m.metadata.get("kind") == "malformed"]
    assert len(junk) == 3000 and all(len(m.data) <= 256 for m in junk)
    assert cli_main(["report", str(out / "run.mcap"), "--out", str(tmp_path / "report"), "--no-figures"]) == 0


def test_a_restarted_agent_process_picks_up_the_running_fleet(tmp_path):
    """Issue 16, item 1: agent 1 is killed; a new agent process started by hand for it rejoins the running
    fleet, its vehicle reaches its goal, and it stops by itself when the run ends (the lab's token goes)."""
    import subprocess
    import sys

    # the run ends at the formation, which needs vehicle 1 back: it cannot end before the restart (120 s of
    # simulated time is far more than a restart takes, even on a loaded machine)
    cfg = build_config({}, ["sim.duration_s=120"])
    out = tmp_path / "fleet"
    restarted: list[subprocess.Popen] = []

    def on_started(fleet) -> None:
        def restart() -> None:
            lab_log = out / "logs" / "lab.log"
            deadline = time.monotonic() + 60
            while "agent 1 is gone" not in lab_log.read_text() and time.monotonic() < deadline:
                time.sleep(0.05)
            with open(tmp_path / "agent-1-restarted.log", "wb") as log:
                restarted.append(subprocess.Popen([sys.executable, "-m", "agent", "--spec", str(out / "run_spec.json"),
                                                   "--id", "1"], stdout=log, stderr=subprocess.STDOUT))

        threading.Thread(target=restart, daemon=True).start()

    summary = run_fleet(cfg, formation(3, 1, cfg), "scdmpc", out, quiet=True, kills=[(1, 10)], on_started=on_started)
    try:
        assert restarted and restarted[0].wait(timeout=30) == 0  # it stopped by itself
    finally:
        for p in restarted:
            if p.poll() is None:
                p.kill()
                p.wait()
    _assert_all_gone(summary)
    assert summary["agent_rejoins"] == 1 and summary["agents_lost"] == [] and summary["collisions"] == 0
    assert summary["reached_formation"]
    assert "the lab is gone" in (tmp_path / "agent-1-restarted.log").read_text()


@pytest.mark.slow
def test_nobody_comes_near_a_dead_vehicle_in_the_issue_case(tmp_path):
    """Issue 16, item 2, the reported case (`--vehicles 6 --seed 2 --kill-agent 3@1`, once 0.182 m): the dead
    vehicle is a hard obstacle (its braking plan is a committed plan); nobody comes within the safety
    distance less 1 cm of it, at any plant sub-step."""
    summary, out = _run(tmp_path, 6, 2, [], kills=[(3, 1)])
    _assert_all_gone(summary)
    assert summary["agents_lost"] == ["3"] and summary["collisions"] == 0
    _, msgs = read_log(out / "run.mcap")
    records = [m.message for m in msgs if m.topic.endswith("/lab/step")]
    after = [r for r in records if 3 in r.lost]
    assert after
    d_safe = build_config({}, []).controller.safety_distance_m
    closest = min(float(np.delete(np.hypot(*(x[:, :2] - x[3, :2]).T), 3).min()) for r in after for x in (r.states, *r.substates))
    assert closest >= d_safe - 0.01, closest


@pytest.mark.parametrize("payload", [[], {"step": "x"}, {"step": 1.5}, {"step": -1}, {"step": 10**30}, {"step": True},
                                     {"step": 3, "total": "9"}, {"step": 3, "lost": "1"}, {"step": 3, "lost": [None]}, "3"])
def test_a_malformed_progress_message_is_ignored_not_a_crash(payload):
    from deploy.fleet.launch import _progress_report

    assert _progress_report(payload) is None
    assert _progress_report({"step": 3, "total": 0, "lost": [1]}) == (3, 1, [1])


def _fake_agent(keys: Keys, port: int, reports: int, gap_s: float, up: bool, stop: threading.Event) -> None:
    """An agent that reports ``reports`` built solvers ``gap_s`` apart, then (``up``) declares its token."""
    with open_session(session_config("client", connect=[f"tcp/127.0.0.1:{port}"])) as s:
        for i in range(reports):
            if stop.wait(gap_s):
                return
            s.put(keys.startup(0), json.dumps({"built": i + 1, "of": reports}).encode())
        token = s.liveliness().declare_token(keys.agent_alive(0)) if up else None
        stop.wait(10.0)
        if token is not None:
            token.undeclare()


@pytest.mark.parametrize("up", [True, False])
def test_the_launcher_waits_for_agents_that_build_their_solvers_but_not_for_one_that_hangs(tmp_path, up):
    cfg = build_config({}, [])
    port = free_tcp_port()
    spec = RunSpec("startup", f"tcp/127.0.0.1:{port}", "scdmpc", cfg, formation(1, 1, cfg), tmp_path)
    fleet = Fleet(spec, tmp_path, quiet=True)
    stop = threading.Event()
    timeout_s, gap_s, reports = 1.0, 0.4, 8  # 3.2 s of start-up in all, > the timeout, a report every 0.4 s
    with open_session(session_config("router", listen=[f"tcp/127.0.0.1:{port}"])) as router:
        agent = threading.Thread(target=_fake_agent, args=(fleet.keys, port, reports, gap_s, up, stop))
        controls: list[bytes] = []
        sub = router.declare_subscriber(fleet.keys.control(), lambda s: controls.append(s.payload.to_bytes()))
        agent.start()
        t0 = time.monotonic()
        try:
            if up:
                fleet.wait_alive(router, [fleet.keys.agent_alive(0)], timeout_s, "agents", startup=True)
                assert time.monotonic() - t0 > reports * gap_s > timeout_s
                assert b"wait" in controls  # the lab is told to keep waiting for its start
            else:  # the reports end and no token comes: the timeout counts from the last report
                with pytest.raises(FleetError, match="still waiting for .* after 1 s without progress"):
                    fleet.wait_alive(router, [fleet.keys.agent_alive(0)], timeout_s, "agents", startup=True)
                assert reports * gap_s + timeout_s - 0.3 < time.monotonic() - t0 < reports * gap_s + timeout_s + 3.0
        finally:
            stop.set()
            agent.join()
            sub.undeclare()
    fleet.shutdown()


def _processes_naming(text: str) -> list[int]:
    """Every process of this machine whose command line contains ``text``."""
    found = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                if text.encode() in (entry / "cmdline").read_bytes():
                    found.append(int(entry.name))
            except OSError:
                continue
    return found


def test_forked_agents_share_one_build_and_decide_as_spawned_ones(tmp_path):
    overrides = ["sim.duration_s=6"]
    forked, out = _run(tmp_path / "fork", 3, 1, overrides)
    spawned, _ = _run(tmp_path / "spawn", 3, 1, [*overrides, "lab.agent_start=spawn"])
    for summary in (forked, spawned):
        _assert_all_gone(summary)
        assert summary["process_failures"] == []
    assert {k: forked[k] for k in DECISION_KEYS} == {k: spawned[k] for k in DECISION_KEYS}
    assert forked["path_deviation_m"] == spawned["path_deviation_m"]
    host_log = (out / "logs" / "agent-host.log").read_text()
    assert "solvers built" in host_log and "forking agents 0,1,2" in host_log
    for i in range(3):  # each forked agent has its own log, and built nothing itself
        assert "up (solvers built in 0.0" in (out / "logs" / f"agent-{i}.log").read_text()
    assert {p["role"] for p in forked["processes"]} == {"lab", "agent"} and len(forked["processes"]) == 4
    assert forked["exit_statuses"]["agent-host"] == 0


@pytest.mark.parametrize("when", ["building", "built"])
def test_a_stop_while_the_agent_host_builds_or_forks_leaves_no_process(tmp_path, when):
    # no lab: the host builds and forks without one; its agents then wait for a router that is not there
    cfg = build_config({}, ["lab.access_control=false"])
    n = 8 if when == "building" else 2
    spec = RunSpec("forkstop", f"tcp/127.0.0.1:{free_tcp_port()}", "scdmpc", cfg, formation(n, 1, cfg), tmp_path)
    fleet = Fleet(spec, tmp_path, quiet=True)
    try:
        fleet.start_agents()
        reports = fleet.host_reports
        assert reports is not None and fleet.unadopted == {f"agent-{i}" for i in range(n)}
        deadline = time.monotonic() + 120
        done = total = 0
        while (done == 0 if when == "building" else done < total or total == 0) and time.monotonic() < deadline:
            done, total = reports.built.get(timeout=60)
    finally:
        statuses = fleet.shutdown()
    assert done > 0 and (when == "building") == (done < total)
    if when == "building":
        assert statuses["agent-host"] == -signal.SIGTERM and all(f"agent-{i}" not in statuses for i in range(n))
    assert all(code is not None for code in statuses.values())
    assert _processes_naming(str(tmp_path / "logs")) == [], "no agent host and no agent of it is left"


def test_start_up_progress_counts_the_agent_hosts_build_once_for_all_it_forks():
    from deploy.fleet.launch import _startup_progress

    # 6 agents: 4 forked from the host (8 solvers for all of them), 2 spawned elsewhere, one not heard of yet
    built = {"agent-host": (3, 8, 4), "P/agent/4/startup": (5, 8, 1)}
    assert _startup_progress(built, 6) == (3 + 5, 8 + 8 + 8)
    assert _startup_progress({"agent-host": (8, 8, 6)}, 6) == (8, 8)  # all forked: one build
    assert _startup_progress({"a": (1, 8, 1)}, 4) == (1, 32)  # all spawned: each builds its own
