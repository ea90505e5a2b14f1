"""Issue 15's attacks on a running fleet, each as a test: with access control on (the default) none has an effect.

Agent 2's own credential (a compromised agent) is used for every attempt on another's keys and on the
operator's keys; the router denies those. What agent 2 may publish on its own keys is checked by the
receivers (common/sanity.py) and recorded as refused. An anonymous client cannot connect at all.
"""

from __future__ import annotations

import dataclasses
import json
import threading
import time

import numpy as np
import pytest

from common import codec
from common.access import read_credential
from common.config import build_config
from common.errors import ScdmpcError
from common.messages import PHASE_ABORT, PHASE_SYNC, AgentMetrics, Command, PlanMessage, VehicleStates
from common.scenario import formation
from common.transport import open_session, reliable_put, session_config
from deploy.fleet.launch import run_fleet
from deploy.inprocess import simulate
from deploy.logs.reader import read_log

pytestmark = pytest.mark.xdist_group("fleet")

DECISION_KEYS = ("reached_formation", "steps", "collisions", "safety_violations", "fallbacks", "outer_iterations_max",
                 "sync_rounds_max")
N = 3


def _attacks(keys, step: int, horizon: int, dt_ns: int) -> list[tuple[str, bytes, str]]:
    """(key, payload, what) of every attack of issue 15, made at lab step ``step``."""
    plan = np.tile([1.0, 1.0, 0.0, 0.8, 0.0], (horizon + 1, 1))
    huge = 10**9
    cmd = Command(sender=1, step=huge, vehicle_id=1, start_time_ns=huge * dt_ns, dt_ns=dt_ns,
                  inputs=np.tile([0.8, 0.0], (horizon, 1)), plan=plan)
    states = VehicleStates(sender="lab", step=huge, sim_time_ns=huge * dt_ns, states=np.zeros((N, 5)))
    fake_plan = PlanMessage(sender=1, step=step + 1, outer=0, round=0, phase=PHASE_SYNC, vehicle_ids=np.arange(N),
                            plans=np.stack([plan] * N))
    metrics = AgentMetrics(sender=1, step=step, computation_time_ns=int(4.6e18), solver_time_ns=0, sync_rounds=10**9,
                           outer_iterations=1, solver_failures=0, fallback=False, deadline_missed=False,
                           inconsistency_m=0.0)
    out = [(keys.command(1), codec.encode(cmd), "agent 1's command"),
           (keys.state(1), codec.encode(states), "agent 1's state list"),
           (keys.egress(1), codec.encode(fake_plan), "agent 1's plans"),
           (keys.link(1, 0), codec.encode(fake_plan), "a link from agent 1"),
           (keys.metrics(1), codec.encode(metrics), "agent 1's metrics"),
           (keys.control(), b"stop", "the control key"),
           (keys.progress(), b"[]", "the progress key"),
           (keys.netem(), json.dumps({"target": "eth", "loss": 1.0}).encode(), "the netem key")]
    # on its own keys: what the receivers must refuse (future steps, absurd values)
    for k in (50, 1000, 10**9):  # far beyond any lag of the launcher's progress behind the lab's step
        abort = PlanMessage(sender=2, step=step + k, outer=0, round=0, phase=PHASE_ABORT, vehicle_ids=np.arange(N),
                            plans=np.zeros((0, horizon + 1, 5)))
        out.append((keys.egress(2), codec.encode(abort), f"an abort notice for step +{k}"))
    out.append((keys.metrics(2), codec.encode(dataclasses.replace(metrics, sender=2)), "absurd own metrics"))
    return out


def test_no_forged_message_has_an_effect_and_each_that_arrives_is_recorded(tmp_path):
    cfg = build_config({}, ["sim.stop_at_formation=false", "sim.duration_s=20"])  # the attacks end within the run
    out = tmp_path / "fleet"
    done: dict = {}

    def on_started(fleet) -> None:
        def attack() -> None:
            spec, keys = fleet.spec, fleet.keys
            deadline = time.monotonic() + 60
            while fleet.last_step < 5 and time.monotonic() < deadline:
                time.sleep(0.01)
            anonymous = session_config("client", connect=[spec.endpoint])
            anonymous.insert_json5("connect/timeout_ms", "1500")
            try:
                with open_session(anonymous):
                    done["anonymous"] = "connected"
            except ScdmpcError:
                done["anonymous"] = "refused"
            cred = read_credential(spec.out_dir, "agent-2")
            with open_session(spec.client_config(cred)) as s:
                attacks = _attacks(keys, fleet.last_step, cfg.controller.horizon_steps, int(cfg.controller.dt_s * 1e9))
                for key, payload, _ in attacks:
                    reliable_put(s, key, payload)
                replies = list(s.get(keys.netem(), payload=json.dumps({"target": "eth", "loss": 1.0}).encode(),
                                     timeout=2.0))
                done["netem_replies"] = [r for r in replies if r.ok is not None]
                done["during_run"] = fleet.procs["lab"].poll() is None
        threading.Thread(target=attack, daemon=True).start()

    summary = run_fleet(cfg, formation(N, 1, cfg), "scdmpc", out, quiet=True, on_started=on_started)
    assert done.get("anonymous") == "refused"
    assert done["netem_replies"] == [] and done["during_run"]
    ref = simulate(formation(N, 1, cfg), cfg, "scdmpc").summary
    for key in DECISION_KEYS:  # the run is the run without the attacks
        assert summary[key] == ref[key], key
    assert summary["min_distance_m"] == pytest.approx(ref["min_distance_m"], abs=1e-6)
    assert summary["stopped_early"] is None and summary["network_config"]["eth"]["loss"] == 0.0
    assert summary["max_computation_time_ms"] < 60_000 and summary["sync_rounds_max"] == ref["sync_rounds_max"]
    # what reached the lab (agent 2's own keys) is refused and recorded; nothing forged on another's key arrived
    refused = summary["network"]["messages_malformed"]
    keys = json.loads((out / "run_spec.json").read_text())["run_id"]
    assert refused == {f"scdmpc/{keys}/agent/2/plan": 3, f"scdmpc/{keys}/agent/2/metrics": 1}, refused
    assert summary["foreign_messages"] == 0
    _, msgs = read_log(out / "run.mcap")
    recorded = [m for m in msgs if m.metadata.get("kind") == "malformed"]
    assert len(recorded) == 4
    for name in ("agent-0", "agent-1"):
        log = (out / "logs" / f"{name}.log").read_text()
        assert "dropped a malformed" not in log and "malformed messages dropped: 0" in log  # nothing forged reached it


def test_without_access_control_the_receivers_still_refuse_every_implausible_message(tmp_path):
    """``lab.access_control=false``: an anonymous client reaches everyone. A plausible forgery would then work (which
    is why access control is on by default); the implausible ones of issue 15 are refused and visible."""
    cfg = build_config({}, ["sim.stop_at_formation=false", "sim.duration_s=20", "lab.access_control=false"])
    out = tmp_path / "fleet"
    done: dict = {}

    def on_started(fleet) -> None:
        def attack() -> None:
            deadline = time.monotonic() + 60
            while fleet.last_step < 5 and time.monotonic() < deadline:
                time.sleep(0.01)
            attacks = _attacks(fleet.keys, fleet.last_step, cfg.controller.horizon_steps, int(cfg.controller.dt_s * 1e9))
            implausible = [a for a in attacks if a[2] in ("agent 1's command", "agent 1's state list", "agent 1's metrics",
                                                          "the progress key", "absurd own metrics")
                           or a[2].startswith("an abort notice")]
            with open_session(fleet.spec.operator_config()) as s:
                for key, payload, _ in implausible:
                    reliable_put(s, key, payload)
            done["during_run"] = fleet.procs["lab"].poll() is None
        threading.Thread(target=attack, daemon=True).start()

    summary = run_fleet(cfg, formation(N, 1, cfg), "scdmpc", out, quiet=True, on_started=on_started)
    assert done["during_run"]
    ref = simulate(formation(N, 1, cfg), cfg, "scdmpc").summary
    for key in DECISION_KEYS:
        assert summary[key] == ref[key], key
    assert summary["max_computation_time_ms"] < 60_000
    run_id = json.loads((out / "run_spec.json").read_text())["run_id"]
    refused = summary["network"]["messages_malformed"]
    p = f"scdmpc/{run_id}"
    assert refused == {f"{p}/agent/1/command": 1, f"{p}/agent/1/metrics": 1, f"{p}/agent/2/plan": 3,
                       f"{p}/agent/2/metrics": 1, f"{p}/wifi/1/state": 1, f"{p}/lab/progress": 1}, refused
    assert summary["foreign_messages"] == 2  # the state list and the progress report: keys only the lab publishes on
    assert "state list of step 1000000000" in (out / "logs" / "agent-1.log").read_text()
