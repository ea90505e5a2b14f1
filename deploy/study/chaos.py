"""``scdmpc bench chaos``: fault campaigns against real fleets (agent kills, agent freezes, lab kills).

Every case is a real fleet (lab + agent processes on loopback) with one fault injected at a random
moment (seeded: ``--seeds`` gives the campaign seed), and is judged from its summary and its log:

* **kill** (simulated clock, 6-8 vehicles): SIGKILL one agent at a random step. Collisions, the smallest
  distance of a live vehicle to the dead one after its death, how long the dead vehicle took to stand
  still (from the start of the step it was lost in), whether every other vehicle reached its goal, no
  process left.
* **freeze** (real time at half speed, 4 vehicles): SIGSTOP one agent for 3-15 s, then SIGCONT. Whether
  it was lost and came back (``agent_rejoins``), nobody lost at the end, and the deadline misses outside
  the frozen window (plus 2 s to catch up).
* **flood** (simulated clock, 4 vehicles): 100 000 malformed messages (half on 50 000 distinct keys, half on
  every key of the run: the agents', the links', the lab's control, progress, step and truth keys) and 500
  messages of 2 MB (1 GB) on those keys while the fleet runs. Counted,
  bounded (lab memory, log size), decisions equal to the same run in-process, no process left.
* **lab-kill** (simulated clock, 4 vehicles): SIGKILL the lab at a random step. The launcher must fail
  with the lab's exit status and write no summary that claims success, ``info`` and ``report`` must read
  the cut log, ``repair`` must index it, and no process may be left.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import random
import signal
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from common.config import Config, build_config
from common.errors import ConfigError, ScdmpcError
from common.messages import StepRecord
from common.metrics import RunMetrics
from common.scenario import formation
from deploy.logs.reader import read_log


def _with(cfg: Config, overrides: list[str]) -> Config:
    return build_config(cfg.to_dict(), overrides)


def _gone(pids: list[int]) -> bool:
    for pid in pids:
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            continue
        return False
    return True


def _records(out: Path) -> list[StepRecord]:
    _, msgs = read_log(out / "run.mcap")
    return [m.message for m in msgs if isinstance(m.message, StepRecord)]


def kill_case(cfg: Config, rng: random.Random, out: Path) -> dict[str, Any]:
    from deploy.fleet.launch import run_fleet

    n, seed = rng.randint(6, 8), rng.randint(1, 10_000)
    agent, step = rng.randrange(n), rng.randint(1, 80)
    run_cfg = _with(cfg, ["sim.stop_at_formation=false"])  # the kill happens even after the others arrived
    scenario = formation(n, seed, run_cfg)
    summary = run_fleet(run_cfg, scenario, "scdmpc", out, quiet=True, kills=[(agent, step)])
    records = _records(out)
    lost_at = next((r.step for r in records if agent in r.lost), None)
    after = [r for r in records if lost_at is not None and r.step >= lost_at]
    d_dead = min((float(np.delete(np.hypot(*(x[:, :2] - x[agent, :2]).T), agent).min())
                  for r in after for x in (r.states, *r.substates)), default=float("inf"))
    # from the start of the step it was lost in to the end of the first step it ends at rest
    stop_s = next(((r.step + 1 - lost_at) * run_cfg.controller.dt_s for r in after if abs(r.end_states[agent, 3]) <= 0.01),
                  None) if lost_at is not None else None
    at_goal = RunMetrics(run_cfg, scenario, scenario.paths(run_cfg), "scdmpc").at_goal(records[-1].end_states)
    others = bool(np.delete(at_goal, agent).all())
    return {"case": "kill", "vehicles": n, "seed": seed, "agent": agent, "step": step, "lost_at": lost_at,
            "collisions": summary["collisions"], "min_distance_to_dead_m": round(d_dead, 4),
            "stopped_after_s": None if stop_s is None else round(stop_s, 2),
            "stopped_within_1s": stop_s is not None and stop_s <= 1.0 + 1e-9, "others_at_goal": others,
            "processes_gone": _gone([p["pid"] for p in summary["processes"]])}


def freeze_case(cfg: Config, rng: random.Random, out: Path) -> dict[str, Any]:
    from deploy.fleet.launch import run_fleet

    seed, agent = rng.randint(1, 10_000), rng.randrange(4)
    step, freeze_s = rng.randint(5, 40), rng.uniform(3.0, 15.0)
    window: dict[str, int] = {}

    def on_started(fleet: Any) -> None:
        def freezer() -> None:
            while fleet.last_step < step and fleet.procs["lab"].poll() is None:
                time.sleep(0.02)
            proc = fleet.procs[f"agent-{agent}"]
            with contextlib.suppress(ProcessLookupError):
                window["stop"] = time.time_ns()
                os.kill(proc.pid, signal.SIGSTOP)
                time.sleep(freeze_s)
                os.kill(proc.pid, signal.SIGCONT)
                window["cont"] = time.time_ns()

        threading.Thread(target=freezer, daemon=True).start()

    # the run goes on after the formation (a run that ended during the freeze could show no rejoin)
    run_cfg = _with(cfg, ["lab.clock=realtime", "lab.time_scale=2", "sim.stop_at_formation=false"])
    summary = run_fleet(run_cfg, formation(4, seed, run_cfg), "scdmpc", out, quiet=True, on_started=on_started)
    _, msgs = read_log(out / "run.mcap")
    late = [m.log_ns for m in msgs if isinstance(m.message, StepRecord) and m.message.deadline_missed]
    lo, hi = window.get("stop", 0), window.get("cont", time.time_ns()) + 2_000_000_000
    return {"case": "freeze", "vehicles": 4, "seed": seed, "agent": agent, "step": step, "freeze_s": round(freeze_s, 1),
            "rejoins": summary["agent_rejoins"], "lost_at_end": ",".join(summary["agents_lost"]) or "-",
            "deadline_misses": summary["deadline_misses"],
            "misses_outside_freeze": sum(not lo <= t <= hi for t in late), "collisions": summary["collisions"],
            "processes_gone": _gone([p["pid"] for p in summary["processes"]])}


def lab_kill_case(cfg: Config, rng: random.Random, out: Path) -> dict[str, Any]:
    from deploy.fleet.launch import FleetError, run_fleet
    from deploy.logs.info import describe_log
    from deploy.logs.reader import LogError, open_run_log
    from deploy.logs.repair import repair
    from deploy.logs.report import recompute

    seed, step = rng.randint(1, 10_000), rng.randint(2, 150)
    fleets: list[Any] = []

    def on_started(fleet: Any) -> None:
        fleets.append(fleet)

        def killer() -> None:
            while fleet.last_step < step and fleet.procs["lab"].poll() is None:
                time.sleep(0.02)
            with contextlib.suppress(ProcessLookupError):
                os.kill(fleet.procs["lab"].pid, signal.SIGKILL)

        threading.Thread(target=killer, daemon=True).start()

    error = ""
    run_cfg = _with(cfg, ["sim.stop_at_formation=false"])
    try:
        run_fleet(run_cfg, formation(4, seed, run_cfg), "scdmpc", out, quiet=True, on_started=on_started)
    except FleetError as exc:
        error = str(exc)
    claims = (out / "summary.json").exists() and '"error"' not in (out / "summary.json").read_text()
    def works(fn: Any) -> bool:
        try:
            fn()
        except LogError:
            return False
        return True

    info_ok = works(lambda: describe_log(out / "run.mcap"))
    report_ok = works(lambda: recompute(open_run_log(out / "run.mcap")))
    repair_ok = works(lambda: repair(out / "run.mcap", out / "repaired.mcap"))
    pids = [p.pid for f in fleets for p in f.procs.values()]
    return {"case": "lab-kill", "vehicles": 4, "seed": seed, "step": step,
            "launcher_reported": "lab process exited with status -9" in error, "summary_claims_success": claims,
            "info_reads": info_ok, "report_reads": report_ok, "repair_indexes": repair_ok,
            "processes_gone": bool(fleets) and _gone(pids)}


def flood_case(cfg: Config, rng: random.Random, out: Path) -> dict[str, Any]:
    from common.transport import open_session, reliable_put, session_config
    from deploy.fleet.launch import run_fleet
    from deploy.inprocess import simulate

    seed = rng.randint(1, 10_000)
    sent: dict[str, Any] = {}

    def on_started(fleet: Any) -> None:
        def flooder() -> None:
            keys, n = fleet.keys, fleet.spec.scenario.n
            targets = [k for j in range(n) for k in (keys.egress(j), keys.command(j), keys.metrics(j), keys.state(j))]
            targets += [keys.link(q, j) for q in range(n) for j in range(n) if q != j]
            targets += [keys.control(), keys.progress(), keys.step_record(), keys.truth()]
            big = b"\x01" * 2_000_000
            with open_session(session_config("client", connect=[fleet.spec.endpoint])) as s:
                t0 = time.monotonic()
                for k in range(100_000):
                    reliable_put(s, targets[k % len(targets)] if k % 2 else f"{keys.prefix}/agent/x{k}/metrics",
                                 b"\x00junk" + k.to_bytes(4, "little"))
                for k in range(500):  # 1 GB
                    reliable_put(s, targets[k % len(targets)], big)
                sent.update(seconds=round(time.monotonic() - t0, 1), during_run=fleet.procs["lab"].poll() is None)

        threading.Thread(target=flooder, daemon=True).start()

    # the flood ends within the run; it comes from an anonymous client, which access control would refuse at once:
    # without it every message reaches the processes, and their bounds are what this case measures
    run_cfg = _with(cfg, ["sim.stop_at_formation=false", "sim.duration_s=60", "lab.access_control=false"])
    scenario = formation(4, seed, run_cfg)
    summary = run_fleet(run_cfg, scenario, "scdmpc", out, quiet=True, on_started=on_started)
    ref = simulate(scenario, run_cfg, "scdmpc").summary
    keys = ("reached_formation", "steps", "collisions", "fallbacks", "sync_rounds_max")
    net = summary["network"]
    return {"case": "flood", "vehicles": 4, "seed": seed, "flood_s": sent.get("seconds"),
            "flood_within_run": sent.get("during_run", False),
            "malformed_counted": sum(net["messages_malformed"].values()),
            "malformed_keys": len(net["messages_malformed"]), "oversized": net["messages_dropped"]["oversized"],
            "inbox_full": net["messages_dropped"]["inbox_full"],
            "lab_max_mb": round(summary["memory_mb"]["lab"]["max_mb"], 1),
            "log_mb": round((out / "run.mcap").stat().st_size / 1e6, 1),
            "decisions_unchanged": all(summary[k] == ref[k] for k in keys), "collisions": summary["collisions"],
            "processes_gone": _gone([p["pid"] for p in summary["processes"]])}


CASES = {"kill": kill_case, "freeze": freeze_case, "lab-kill": lab_kill_case, "flood": flood_case}


def bench_chaos(args: argparse.Namespace, cfg: Config) -> list[dict[str, Any]]:
    """The campaign: --kills, --freezes and --lab-kills cases, seeded by the first of --seeds."""
    import tempfile

    rng = random.Random(args.seeds[0])
    root = args.out or Path(tempfile.mkdtemp(prefix="scdmpc-chaos-"))
    if root.is_dir() and any(root.iterdir()):  # every case would be refused: its folder holds an earlier run
        raise ConfigError(f"--out {root} is not empty (an earlier campaign's runs?); choose a new folder")
    plan = ["kill"] * args.kills + ["freeze"] * args.freezes + ["lab-kill"] * args.lab_kills + ["flood"] * args.floods
    rows = []
    for k, case in enumerate(plan):
        try:
            row = CASES[case](cfg, rng, root / f"{k:03d}-{case}")
        except ScdmpcError as exc:  # the fleet did not come up (an overloaded machine): say so, go on
            row = {"case": case, "error": str(exc)[:200]}
        rows.append(row)
        print(f"chaos {k + 1}/{len(plan)}: {row}", flush=True)
    return rows
