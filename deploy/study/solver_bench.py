"""``scdmpc bench solvers``: interpreted against compiled solvers on the OCPs agents really meet.

Closed-loop in-process runs (the formation and the crossing family, ``--vehicles`` x ``--seeds``,
SCDMPC and CMPC, interpreted solvers) record every OCP solve; each recorded problem is then solved again by the
interpreted and by the compiled solver of the same problem (from the cache, compiled first if it
is not there), in alternating order, on this process's one core. Per problem size: medians and
p99 of both, the median of the per-problem ratios, whether iterations and solutions agree, and
how long the compiled solver took to compile and to load.

``--against SECTION.FIELD=VALUE`` (repeatable) compares solver settings instead: each recorded problem
is solved by the interpreted solver of the config and by the interpreted solver of the config with
these overrides (say ``controller.solver_mu_init=1e-4``), in alternating order; the row adds both
solvers' median iterations, and whether both converged alike.
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import replace

import numpy as np

from agent.ocp import MultiVehicleOcp
from agent.solvers import SolverSource
from common.config import load_config
from common.families import family_scenario
from common.model import VehicleModel
from common.scenario import formation
from deploy import inprocess

MAX_PER_PROBLEM = 300  # recorded solves replayed per problem size (evenly sampled)


def _record(cfg, scenarios) -> dict[tuple[int, int, bool], list[tuple[tuple, dict]]]:
    """Every solve of closed-loop runs of ``scenarios``, by (vehicles, slots, tube)."""
    calls: dict[tuple[int, int, bool], list[tuple[tuple, dict]]] = {}
    original = MultiVehicleOcp.solve

    def recording(self, *args, **kwargs):
        copy = lambda v: np.array(v, copy=True) if isinstance(v, np.ndarray) else v  # noqa: E731
        calls.setdefault((self.m, self.k_obs, self.tube), []).append(
            (tuple(copy(a) for a in args), {k: copy(v) for k, v in kwargs.items()}))
        return original(self, *args, **kwargs)

    MultiVehicleOcp.solve = recording  # type: ignore[method-assign]
    try:
        for scenario in scenarios:
            for controller in ("scdmpc", "cmpc"):
                inprocess.simulate(scenario, cfg, controller)
    finally:
        MultiVehicleOcp.solve = original  # type: ignore[method-assign]
    return calls


def bench_solvers(args: argparse.Namespace) -> list[dict]:
    extra = [f"sim.duration_s={args.duration}"] if args.duration else []
    cfg = load_config(args.config, [*args.overrides, *extra, "controller.compiled_solvers=off"])
    against = load_config(args.config, [*args.overrides, *extra, "controller.compiled_solvers=off", *args.against]) \
        if args.against else None
    scenarios = [s for n in (args.vehicles or [4]) for seed in args.seeds
                 for s in (formation(n, seed, cfg), family_scenario("crossing", n, seed, cfg))]
    print(f"solvers: recording the OCPs of {2 * len(scenarios)} closed-loop runs", file=sys.stderr)
    calls = _record(cfg, scenarios)
    model = VehicleModel(cfg.vehicle)
    build = replace(SolverSource.from_config(cfg.controller), mode="build")
    rows = []
    for (m, slots, tube), recorded in sorted(calls.items()):
        picked = [recorded[int(i)] for i in np.linspace(0, len(recorded) - 1, min(MAX_PER_PROBLEM, len(recorded)))]
        interpreted = MultiVehicleOcp(model, cfg.controller, m, None, slots, tube=tube)
        if against is not None:
            other = MultiVehicleOcp(model, against.controller, m, None, slots, tube=tube)
            rows.append(_settings_row(m, slots, tube, interpreted, other, picked, args.against))
            continue
        t0 = time.perf_counter()
        compiled = MultiVehicleOcp(model, cfg.controller, m, None, slots, tube=tube, source=build)
        ready_s = time.perf_counter() - t0
        t_int, t_comp, ratios, diffs, same_iter = [], [], [], [], 0
        for k, (a, kw) in enumerate(picked):
            pair = (interpreted, compiled) if k % 2 == 0 else (compiled, interpreted)
            results = {id(o): o.solve(*a, **kw) for o in pair}
            ri, rc = results[id(interpreted)], results[id(compiled)]
            t_int.append(ri.solve_time_s * 1e3)
            t_comp.append(rc.solve_time_s * 1e3)
            ratios.append(rc.solve_time_s / ri.solve_time_s)
            diffs.append(float(np.abs(ri.states - rc.states).max()))
            same_iter += ri.iterations == rc.iterations
        row = {"vehicles": m, "slots": slots, "tube": tube, "solver": interpreted.solver_name, "problems": len(picked),
               "interpreted_median_ms": round(float(np.median(t_int)), 2),
               "interpreted_p99_ms": round(float(np.percentile(t_int, 99)), 2),
               "compiled_median_ms": round(float(np.median(t_comp)), 2),
               "compiled_p99_ms": round(float(np.percentile(t_comp, 99)), 2),
               "ratio_median": round(float(np.median(ratios)), 3),
               "same_iterations": f"{same_iter}/{len(picked)}", "max_state_diff": f"{max(diffs):.1e}",
               "compiled_ready_s": round(ready_s, 2)}
        rows.append(row)
        print(f"solvers: {row}", file=sys.stderr)
    if against is None:
        print(f"solvers: {build.summary()}", file=sys.stderr)
    return rows


def _settings_row(m: int, slots: int, tube: bool, base: MultiVehicleOcp, other: MultiVehicleOcp, picked: list,
                  against: list[str]) -> dict:
    """One problem size solved with the config's settings and with ``against``, interleaved."""
    times: dict[int, list[float]] = {id(base): [], id(other): []}
    iters: dict[int, list[int]] = {id(base): [], id(other): []}
    ratios, diffs, same_status = [], [], 0
    for k, (a, kw) in enumerate(picked):
        pair = (base, other) if k % 2 == 0 else (other, base)
        results = {id(o): o.solve(*a, **kw) for o in pair}
        for o in pair:
            times[id(o)].append(results[id(o)].solve_time_s * 1e3)
            iters[id(o)].append(results[id(o)].iterations)
        rb, ro = results[id(base)], results[id(other)]
        ratios.append(ro.solve_time_s / rb.solve_time_s)
        diffs.append(float(np.abs(rb.states - ro.states).max()))
        same_status += rb.success == ro.success
    row = {"vehicles": m, "slots": slots, "tube": tube, "solver": base.solver_name, "problems": len(picked),
           "against": " ".join(against),
           "base_median_ms": round(float(np.median(times[id(base)])), 2),
           "base_p99_ms": round(float(np.percentile(times[id(base)], 99)), 2),
           "against_median_ms": round(float(np.median(times[id(other)])), 2),
           "against_p99_ms": round(float(np.percentile(times[id(other)], 99)), 2),
           "ratio_median": round(float(np.median(ratios)), 3),
           "base_iterations_median": float(np.median(iters[id(base)])),
           "against_iterations_median": float(np.median(iters[id(other)])),
           "same_convergence": f"{same_status}/{len(picked)}",
           "state_diff_p50": f"{np.median(diffs):.1e}", "state_diff_max": f"{max(diffs):.1e}"}
    print(f"solvers: {row}", file=sys.stderr)
    return row
