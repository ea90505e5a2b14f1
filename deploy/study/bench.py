"""Benchmarks: ``scdmpc bench ocp | cmpc | scaling``. Not timed tests: numbers to read and record.

* ``ocp``: solve time of the local OCP with M = 2..6 vehicles at the default horizon, on the
  problems an agent really meets: closed-loop SCDMPC runs of the formation in which every agent is
  coupled to every other (so each local problem has M vehicles), every solve timed; with the solver's iterations
  and fatrop's search direction per iteration (its own linear algebra, which compiling does not touch).
* ``cmpc``: the same for the central OCP for N vehicles in closed-loop CMPC runs.
* ``solvers``: interpreted against compiled solvers (``agent/solvers.py``) on every OCP of
  closed-loop runs, interleaved (``deploy/study/solver_bench.py``).
* ``agent``: one agent's step in closed-loop SCDMPC runs of the formation (in-process, ``--vehicles`` x
  ``--seeds``): its computation (what the agent's metrics report: its step handlers, solves included),
  the solver's share, and the rest, the agent's own Python (``overhead``); every agent step, and apart the
  steps in which the agent solved an OCP (a cluster's leader) and those it did not.
* ``scaling``: ``scdmpc sim`` with both controllers on the same seeds; the ratio of the maximum
  computation time CMPC / SCDMPC (the paper's Fig. 3).
* ``relay``: the lab's Ethernet fabric loaded at the message rate of an N-vehicle fleet, and a bare
  Python relay beside it (the floor); added latency beyond the configured delay at the receiver, the
  relay's CPU share, the machine's stolen CPU time (``deploy/study/relay_bench.py``).
* ``matrix``: the closed-loop matrix (N x seeds x both controllers), a row per N and controller.
* ``plant``: the lab's cost of one step of each plant (``lab.plant`` ideal and cpm): the state list measured, N
  commands (their plans from it) applied, the period's sub-steps integrated; interleaved, median and p99 per step.
* ``replay``: ``scdmpc replay --log LOG`` at each ``--rates`` value, received by a subscriber in
  this process: error of every inter-message gap against the recorded gap / rate (p50, p99, max)
  and the played duration against the recorded duration / rate.

The process is pinned to one core (``--cores 1``, the default) so the solvers run as on one
compute node. Report medians and p99; the machine is shared and noisy.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from functools import partial
from pathlib import Path

import numpy as np

from agent.ocp import SolveLog, SolveRecord
from common.config import load_config
from common.files import write_json_atomic
from common.keys import replay_control
from common.scenario import formation
from deploy import inprocess
from deploy.args import int_list, positive_int, seconds
from deploy.logs.reader import open_run_log
from deploy.logs.replay import ReplaySchedule


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("kind", choices=("ocp", "cmpc", "agent", "scaling", "relay", "matrix", "replay", "lab-memory", "chaos", "solvers",
                                    "plant"),
                   help="what to measure")
    p.add_argument("--vehicles", type=int_list, default=None,
                   help="vehicle counts (default: ocp 2-6, cmpc 2,4,8,12,16, agent 4, scaling 8,16, plant 4,8,20)")
    p.add_argument("--seeds", type=int_list, default=[1, 2, 3], help="scenario seeds (default 1-3)")
    p.add_argument("--duration", type=seconds, default=None, help="simulated seconds per run (default: config)")
    p.add_argument("--config", type=Path, default=None, help="config TOML file")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="SECTION.FIELD=VALUE")
    p.add_argument("--cores", type=int, default=1, help="pin the benchmark to this many cores (default 1)")
    p.add_argument("--json", type=Path, default=None, help="also write the results as JSON here")
    p.add_argument("--eth-delay", type=float, default=5.0, metavar="MS", help="relay: configured Ethernet delay (default 5)")
    p.add_argument("--seconds", type=seconds, default=20.0, help="relay: how long to load the fabric (default 20)")
    p.add_argument("--rounds", type=positive_int, default=1,
                   help="relay: interleaved rounds of the lab and the bare relay (the floor) per vehicle count (default 1)")
    p.add_argument("--log", type=Path, default=None, help="replay: the run.mcap to play")
    p.add_argument("--rates", default="1,10", help="replay: playback rates (default 1,10)")
    p.add_argument("--out", type=Path, default=None,
                   help="lab-memory, chaos: the runs' output directory (default: a temporary one)")
    p.add_argument("--kills", type=int, default=10, help="chaos: agent kill cases (default 10)")
    p.add_argument("--freezes", type=int, default=4, help="chaos: agent freeze cases (default 4)")
    p.add_argument("--lab-kills", type=int, default=4, help="chaos: lab kill cases (default 4)")
    p.add_argument("--floods", type=int, default=1, help="chaos: flood cases (default 1)")
    p.add_argument("--against", action="append", default=[], metavar="SECTION.FIELD=VALUE",
                   help="solvers: compare the config's solver settings with these overrides (repeatable) instead of "
                        "interpreted with compiled")


def _pin(cores: int) -> str:
    try:
        available = sorted(os.sched_getaffinity(0))
        os.sched_setaffinity(0, set(available[:cores]))
        return f"pinned to core(s) {sorted(os.sched_getaffinity(0))}"
    except (AttributeError, OSError):
        return "not pinned (sched_setaffinity unavailable)"


def _stats(records: list[SolveRecord]) -> dict:
    """Solve times (median, p99, max), the solver's iterations (median) and, for fatrop, the time of its search
    directions per iteration (median over the solves): its own linear algebra, which compiling does not touch."""
    if not records:
        return {"solves": 0}
    ms = np.array([r.solve_time_s for r in records]) * 1e3
    iterations = np.array([max(r.iterations, 1) for r in records])
    sd_ms = np.array([r.search_direction_s for r in records]) * 1e3 / iterations
    known = sd_ms[np.isfinite(sd_ms)]
    return {"solves": int(ms.size), "median_ms": float(np.median(ms)), "p99_ms": float(np.percentile(ms, 99)),
            "max_ms": float(ms.max()), "iterations_median": float(np.median(iterations)),
            "search_direction_ms_per_iteration": round(float(np.median(known)), 4) if known.size else None}


def _solve_rows(args: argparse.Namespace, counts: list[int], controller: str, full_coupling: bool) -> list[dict]:
    rows = []
    for n in counts:
        overrides = list(args.overrides)
        if full_coupling:  # every agent coupled to every other: each local OCP has n vehicles
            overrides += ["coupling.radius_m=100", "coupling.obstacle_radius_m=100", f"coupling.max_degree={n - 1}"]
        if args.duration:
            overrides.append(f"sim.duration_s={args.duration}")
        cfg = load_config(args.config, overrides)
        log: SolveLog = {}
        failures = 0
        for seed in args.seeds:
            failures += inprocess.simulate(formation(n, seed, cfg), cfg, controller, solve_log=log).summary["solver_failures"]
        choice = cfg.controller.solver if cfg.controller.solver != "auto" else \
            ("fatrop" if n <= cfg.controller.solver_fatrop_max_vehicles else "ipopt")
        rows.append({"vehicles": n, "solver": choice, **_stats(log.get(n, [])), "not_converged": failures})
        print(f"{controller}, OCP with {n} vehicles: {rows[-1]}", file=sys.stderr)
    return rows


def bench_ocp(args: argparse.Namespace) -> list[dict]:
    return _solve_rows(args, args.vehicles or [2, 3, 4, 5, 6], "scdmpc", full_coupling=True)


def bench_cmpc(args: argparse.Namespace) -> list[dict]:
    return _solve_rows(args, args.vehicles or [2, 4, 8, 12, 16], "cmpc", full_coupling=False)


def _ms_stats(prefix: str, values_ns: list[int]) -> dict:
    ms = np.array(values_ns, dtype=float) * 1e-6
    if ms.size == 0:
        return {}
    return {f"{prefix}_median_ms": round(float(np.median(ms)), 3), f"{prefix}_p99_ms": round(float(np.percentile(ms, 99)), 3)}


def _agent_samples(samples: dict[str, list[tuple[int, int]]], step: int, controllers: list) -> None:
    """(computation, solver time) [ns] of every agent's step, under "all" and "solving" or "not solving"."""
    for c in controllers:
        m = c.result.metrics
        for key in ("all", "solving" if m.solver_time_ns > 0 else "not solving"):
            samples[key].append((m.computation_time_ns, m.solver_time_ns))


def bench_agent(args: argparse.Namespace) -> list[dict]:
    """Every agent step of closed-loop runs: computation, solver time and the rest (the agent's own Python)."""
    rows = []
    for n in args.vehicles or [4]:
        cfg = load_config(args.config, [*args.overrides, *([f"sim.duration_s={args.duration}"] if args.duration else [])])
        samples: dict[str, list[tuple[int, int]]] = {"all": [], "solving": [], "not solving": []}
        for seed in args.seeds:
            inprocess.simulate(formation(n, seed, cfg), cfg, "scdmpc", inspect=partial(_agent_samples, samples))
        for kind, pairs in samples.items():
            if not pairs:
                continue
            total = [t for t, _ in pairs]
            solver = [s for _, s in pairs]
            rows.append({"vehicles": n, "steps": kind, "agent_steps": len(pairs), **_ms_stats("step", total),
                         **_ms_stats("solver", solver), **_ms_stats("overhead", [t - s for t, s in pairs])})
            print(f"agent: {rows[-1]}", file=sys.stderr)
    return rows


def bench_scaling(args: argparse.Namespace) -> list[dict]:
    rows = []
    for n in args.vehicles or [8, 16]:
        overrides = list(args.overrides)
        if args.duration:
            overrides.append(f"sim.duration_s={args.duration}")
        cfg = load_config(args.config, overrides)
        for seed in args.seeds:
            result = {"vehicles": n, "seed": seed}
            for controller in ("cmpc", "scdmpc"):
                s = inprocess.simulate(formation(n, seed, cfg), cfg, controller).summary
                result[f"{controller}_max_ms"] = s["max_computation_time_ms"]
                result[f"{controller}_p50_ms"] = s["p50_computation_time_ms"]
                result[f"{controller}_reached"] = s["reached_formation"]
            result["ratio_max"] = result["cmpc_max_ms"] / result["scdmpc_max_ms"]
            result["ratio_p50"] = result["cmpc_p50_ms"] / result["scdmpc_p50_ms"]
            rows.append(result)
            print(f"scaling: {result}", file=sys.stderr)
    return rows


def bench_relay(args: argparse.Namespace) -> list[dict]:
    from deploy.study.relay_bench import bench_relay as run

    return run(args)


def _matrix_run(job: tuple) -> dict:
    n, seed, controller, config, overrides = job
    cfg = load_config(config, overrides)
    return inprocess.simulate(formation(n, seed, cfg), cfg, controller).summary


def bench_matrix(args: argparse.Namespace) -> list[dict]:
    """Closed loop for every N, seed and controller; one row per N and controller (means, worst cases)."""
    from multiprocessing import get_context

    counts = args.vehicles or [2, 4, 6, 8]
    overrides = list(args.overrides) + ([f"sim.duration_s={args.duration}"] if args.duration else [])
    jobs = [(n, seed, c, args.config, overrides) for n in counts for seed in args.seeds for c in ("cmpc", "scdmpc")]
    with get_context("spawn").Pool(max(1, args.cores)) as pool:
        results = pool.map(_matrix_run, jobs)
    rows = []
    for n in counts:
        for c in ("cmpc", "scdmpc"):
            rs = [r for r in results if r["vehicles"] == n and r["controller"] == c]
            rows.append({"vehicles": n, "controller": c, "runs": len(rs),
                         "reached": sum(r["reached_formation"] for r in rs), "collisions": sum(r["collisions"] for r in rs),
                         "min_distance_m": min(r["min_distance_m"] for r in rs),
                         "path_dev_m_mean": float(np.mean([r["path_deviation_m"] for r in rs])),
                         "speed_dev_mps_mean": float(np.mean([r["speed_deviation_mps"] for r in rs])),
                         "max_comp_ms_max": max(r["max_computation_time_ms"] for r in rs),
                         "p50_comp_ms_mean": float(np.mean([r["p50_computation_time_ms"] for r in rs])),
                         "max_inconsistency_m": max(r["max_inconsistency_m"] for r in rs),
                         "outer_max": max(r["outer_iterations_max"] for r in rs),
                         "fallbacks": sum(r["fallbacks"] for r in rs),
                         "safety_violations": sum(r["safety_violations"] for r in rs)})
        cm, sc = rows[-2], rows[-1]
        sc["path_dev_ratio_vs_cmpc"] = sc["path_dev_m_mean"] / cm["path_dev_m_mean"]
        cm["path_dev_ratio_vs_cmpc"] = 1.0
    return rows


def _markdown(rows: list[dict]) -> str:
    keys = list(dict.fromkeys(k for r in rows for k in r))  # rows of different kinds: the union of their columns
    lines = ["| " + " | ".join(keys) + " |", "|" + "---|" * len(keys)]
    for r in rows:
        lines.append("| " + " | ".join(f"{r[k]:.4g}" if isinstance(r.get(k), float) else str(r.get(k, ""))
                                       for k in keys) + " |")
    return "\n".join(lines)


def bench_replay(args: argparse.Namespace) -> list[dict]:
    """Replay a log at each rate; a subscriber here measures the gaps it receives (see module docstring)."""
    import subprocess

    from common.errors import ConfigError
    from common.transport import endpoint, free_tcp_port, open_session, reliable_put, session_config

    if args.log is None or not args.log.is_file():
        raise ConfigError("bench replay: give --log RUN.mcap (a recorded fleet run)")
    log = open_run_log(args.log)
    schedule = ReplaySchedule.build(log.messages, log.keys.prefix, "bench/replay", None)
    recorded = np.array([it.offset_ns for it in schedule.items], dtype=float)
    rows = []
    for rate in [float(r) for r in args.rates.split(",")]:
        ep = endpoint(free_tcp_port())
        proc = subprocess.Popen([sys.executable, "-m", "deploy.cli", "replay", str(args.log), "--rate", str(rate),
                                 "--prefix", "bench/replay", "--start-paused", "--listen", ep],
                                stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        got: list[int] = []
        try:
            assert proc.stdout is not None
            first = proc.stdout.readline()
            if "ready" not in first:
                raise ConfigError(f"bench replay: the replay did not start: {first.strip()}")
            with open_session(session_config("client", connect=[ep])) as s:
                def on_sample(sample: object, got: list[int] = got) -> None:
                    if str(sample.key_expr) != replay_control("bench/replay"):  # type: ignore[attr-defined]
                        got.append(time.monotonic_ns())

                sub = s.declare_subscriber("bench/replay/**", on_sample)
                time.sleep(0.5)  # the subscription reaches the router
                reliable_put(s, replay_control("bench/replay"), b"resume")
                proc.wait(timeout=schedule.duration_ns / 1e9 / rate + 60)
                time.sleep(0.3)
                sub.undeclare()
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
        played = np.array(got[:len(recorded)], dtype=float)
        n = min(len(played), len(recorded))
        gap_err = np.abs(np.diff(played[:n]) - np.diff(recorded[:n]) / rate) / 1e6
        rows.append({"rate": rate, "messages_sent": len(recorded), "messages_received": len(got),
                     "log_s": round(recorded[-1] / 1e9, 3), "played_s": round((played[n - 1] - played[0]) / 1e9, 3),
                     "speedup": round(recorded[n - 1] / (played[n - 1] - played[0]), 3),
                     "gap_err_p50_ms": round(float(np.percentile(gap_err, 50)), 4),
                     "gap_err_p99_ms": round(float(np.percentile(gap_err, 99)), 4),
                     "gap_err_max_ms": round(float(gap_err.max()), 3)})
    return rows


def bench_lab_memory(args: argparse.Namespace) -> list[dict]:
    """A long simulated-clock fleet run (default 8 vehicles, 2 simulated hours, no stop at the formation): the
    lab's resident memory one point a wall minute, and its growth after the first 10 simulated minutes."""
    import tempfile

    from common.scenario import formation
    from deploy.fleet.launch import run_fleet

    n = (args.vehicles or [8])[0]
    duration = args.duration or 7200.0
    cfg = load_config(args.config, [*args.overrides, f"sim.duration_s={duration}", "sim.stop_at_formation=false",
                                    "lab.clock=simulated"])
    out = args.out or Path(tempfile.mkdtemp(prefix="scdmpc-lab-memory-"))
    summary = run_fleet(cfg, formation(n, args.seeds[0], cfg), "scdmpc", out, timeout_s=duration * 10, quiet=False)
    series = summary["memory_mb"]["lab"]["series"]
    ten_min = int(600 / cfg.controller.dt_s)
    after = [p for p in series if p[2] >= ten_min]
    rows = [{"wall_min": round(t / 60, 1), "sim_min": round(step * cfg.controller.dt_s / 60, 1), "lab_rss_mb": mb}
            for t, mb, step in series]
    if after:
        lo, hi = after[0][1], max(p[1] for p in after)
        rows.append({"wall_min": "after 10 sim min", "sim_min": f"{after[0][2] * cfg.controller.dt_s / 60:.1f}-"
                     f"{after[-1][2] * cfg.controller.dt_s / 60:.1f}", "lab_rss_mb": f"{lo:.1f} -> max {hi:.1f} "
                     f"(+{100 * (hi - lo) / lo:.1f} %)"})
    rows.append({"wall_min": "log", "sim_min": round(summary["steps"] * cfg.controller.dt_s / 60, 1),
                 "lab_rss_mb": f"{(out / 'run.mcap').stat().st_size / 1e6:.0f} MB, {summary['recorded_messages']} messages"})
    return rows


def bench_plant(args: argparse.Namespace) -> list[dict]:
    """Each plant's cost of a step at N vehicles (N in a row, each on a plan that speeds up and weaves), the two
    plants interleaved step by step, over ``--duration`` simulated seconds (default 40: 200 steps)."""
    from common.messages import Command
    from common.model import VehicleModel
    from lab_sim.plant import make_plant

    rows = []
    for n in args.vehicles or [4, 8, 20]:
        plants, cmds = {}, {}
        for name in ("ideal", "cpm"):
            cfg = load_config(args.config, [*args.overrides, f"lab.plant={name}"])
            model, dt_ns = VehicleModel(cfg.vehicle), int(round(cfg.controller.dt_s * 1e9))
            steps = int(round((args.duration or 40.0) / cfg.controller.dt_s))
            starts = np.column_stack([np.linspace(0.3, 3.7, n), np.full(n, 0.5), np.full(n, np.pi / 2)])
            plants[name] = make_plant(cfg, starts)
            k = np.arange(cfg.controller.horizon_steps)
            inputs = np.column_stack([np.minimum(0.128 * (k + 1), 0.5), 0.2 * np.sin(k / 2)])
            cmds[name] = (model, dt_ns, inputs)
        times: dict[str, list[float]] = {"ideal": [], "cpm": []}
        for step in range(steps):
            for name, plant in plants.items():
                model, dt_ns, inputs = cmds[name]
                t0 = time.perf_counter()
                states = plant.measured()
                lab_s = time.perf_counter() - t0
                commands = [Command(sender=j, step=step, vehicle_id=j, start_time_ns=step * dt_ns, dt_ns=dt_ns,
                                    inputs=inputs, plan=model.rollout(states[j], inputs, dt_ns * 1e-9)) for j in range(n)]
                t0 = time.perf_counter()  # (the plans are the agents' work: not timed)
                for cmd in commands:
                    plant.apply(cmd, step * dt_ns)
                plant.advance(step * dt_ns, dt_ns)
                times[name].append(lab_s + time.perf_counter() - t0)
        for name in ("ideal", "cpm"):
            ms = np.array(times[name]) * 1e3
            rows.append({"vehicles": n, "plant": name, "steps": steps, "median_ms": round(float(np.median(ms)), 3),
                         "p99_ms": round(float(np.percentile(ms, 99)), 3),
                         "cpm/ideal (median)": round(float(np.median(times["cpm"]) / np.median(times["ideal"])), 2)})
    return rows


def bench_solvers(args: argparse.Namespace) -> list[dict]:
    from deploy.study.solver_bench import bench_solvers as run

    return run(args)


def bench_chaos(args: argparse.Namespace) -> list[dict]:
    from deploy.study.chaos import bench_chaos as run

    return run(args, load_config(args.config, args.overrides))


def main(args: argparse.Namespace) -> int:
    # the relay bench measures other processes (which would inherit the pinning)
    if args.kind in ("relay", "replay", "lab-memory", "chaos"):  # it measures other processes (which would inherit the pinning)
        pinned = "not pinned (other processes measured)"
    elif args.kind == "matrix":  # one worker process per core; timings are noisy, decisions are not
        pinned = f"{args.cores} worker process(es)"
    else:
        pinned = _pin(args.cores)
    t0 = time.monotonic()
    kinds = {"ocp": bench_ocp, "cmpc": bench_cmpc, "agent": bench_agent, "scaling": bench_scaling, "relay": bench_relay, "matrix": bench_matrix,
             "replay": bench_replay, "lab-memory": bench_lab_memory,
             "chaos": bench_chaos, "solvers": bench_solvers, "plant": bench_plant}
    rows = kinds[args.kind](args)
    cmd = "scdmpc bench " + " ".join(sys.argv[2:]) if len(sys.argv) > 2 else f"scdmpc bench {args.kind}"
    print(f"# {cmd}  ({pinned}, {time.monotonic() - t0:.0f} s)")
    print(_markdown(rows))
    if args.json:
        write_json_atomic(args.json, {"command": cmd, "pinned": pinned, "rows": rows})
    return 0
