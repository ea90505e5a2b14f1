"""Benchmarks: ``scdmpc bench ocp | cmpc | scaling``. Not timed tests: numbers to read and record.

* ``ocp``: solve time of the local OCP with M = 2..6 vehicles at the default horizon, on the
  problems an agent really meets: closed-loop SCDMPC runs of the formation in which every agent is
  coupled to every other (so each local problem has M vehicles), every solve timed.
* ``cmpc``: solve time of the central OCP for N vehicles in closed-loop CMPC runs.
* ``scaling``: ``scdmpc sim`` with both controllers on the same seeds; the ratio of the maximum
  computation time CMPC / SCDMPC (the paper's Fig. 3).

The process is pinned to one core (``--cores 1``, the default) so the solvers run as on one
compute node. Report medians and p99; the machine is shared and noisy.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

from common.config import load_config
from common.scenario import formation


def add_arguments(p: argparse.ArgumentParser) -> None:
    from deploy.cli import _int_list

    p.add_argument("kind", choices=("ocp", "cmpc", "scaling"), help="what to measure")
    p.add_argument("--vehicles", type=_int_list, default=None,
                   help="vehicle counts (default: ocp 2-6, cmpc 2,4,8,12,16, scaling 8,16)")
    p.add_argument("--seeds", type=_int_list, default=[1, 2, 3], help="scenario seeds (default 1-3)")
    p.add_argument("--duration", type=float, default=None, help="simulated seconds per run (default: config)")
    p.add_argument("--config", type=Path, default=None, help="config TOML file")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="SECTION.FIELD=VALUE")
    p.add_argument("--cores", type=int, default=1, help="pin the benchmark to this many cores (default 1)")
    p.add_argument("--json", type=Path, default=None, help="also write the results as JSON here")


def _pin(cores: int) -> str:
    try:
        available = sorted(os.sched_getaffinity(0))
        os.sched_setaffinity(0, set(available[:cores]))
        return f"pinned to core(s) {sorted(os.sched_getaffinity(0))}"
    except (AttributeError, OSError):
        return "not pinned (sched_setaffinity unavailable)"


def _stats(times_s: list[float]) -> dict:
    ms = np.array(times_s) * 1e3
    return {"solves": int(ms.size), "median_ms": float(np.median(ms)), "p99_ms": float(np.percentile(ms, 99)),
            "max_ms": float(ms.max())}


def _solve_rows(args: argparse.Namespace, counts: list[int], controller: str, full_coupling: bool) -> list[dict]:
    from deploy import inprocess

    rows = []
    for n in counts:
        overrides = list(args.overrides)
        if full_coupling:  # every agent coupled to every other: each local OCP has n vehicles
            overrides += ["coupling.radius_m=100", "coupling.obstacle_radius_m=100", f"coupling.max_degree={n - 1}"]
        if args.duration:
            overrides.append(f"sim.duration_s={args.duration}")
        cfg = load_config(args.config, overrides)
        log: dict[int, list[float]] = {}
        failures = 0
        for seed in args.seeds:
            failures += inprocess.simulate(formation(n, seed, cfg), cfg, controller, solve_log=log).summary["solver_failures"]
        choice = cfg.controller.solver if cfg.controller.solver != "auto" else ("fatrop" if n <= 6 else "ipopt")
        rows.append({"vehicles": n, "solver": choice, **_stats(log.get(n, [])), "not_converged": failures})
        print(f"{controller}, OCP with {n} vehicles: {rows[-1]}", file=sys.stderr)
    return rows


def bench_ocp(args: argparse.Namespace) -> list[dict]:
    return _solve_rows(args, args.vehicles or [2, 3, 4, 5, 6], "scdmpc", full_coupling=True)


def bench_cmpc(args: argparse.Namespace) -> list[dict]:
    return _solve_rows(args, args.vehicles or [2, 4, 8, 12, 16], "cmpc", full_coupling=False)


def bench_scaling(args: argparse.Namespace) -> list[dict]:
    from deploy import inprocess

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


def _markdown(rows: list[dict]) -> str:
    keys = list(rows[0])
    lines = ["| " + " | ".join(keys) + " |", "|" + "---|" * len(keys)]
    for r in rows:
        lines.append("| " + " | ".join(f"{r[k]:.2f}" if isinstance(r[k], float) else str(r[k]) for k in keys) + " |")
    return "\n".join(lines)


def main(args: argparse.Namespace) -> int:
    pinned = _pin(args.cores)
    t0 = time.monotonic()
    rows = {"ocp": bench_ocp, "cmpc": bench_cmpc, "scaling": bench_scaling}[args.kind](args)
    cmd = "scdmpc bench " + " ".join(sys.argv[2:]) if len(sys.argv) > 2 else f"scdmpc bench {args.kind}"
    print(f"# {cmd}  ({pinned}, {time.monotonic() - t0:.0f} s)")
    print(_markdown(rows))
    if args.json:
        args.json.write_text(json.dumps({"command": cmd, "pinned": pinned, "rows": rows}, indent=2) + "\n")
    return 0
