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
        base = MultiVehicleOcp(model, cfg.controller, m, None, slots, tube=tube)
        t0 = time.perf_counter()
        other = MultiVehicleOcp(model, (against or cfg).controller, m, None, slots, tube=tube,
                                source=None if against is not None else build)
        ready_s = time.perf_counter() - t0
        a_name, b_name = ("base", "against") if against is not None else ("interpreted", "compiled")
        row = {"vehicles": m, "slots": slots, "tube": tube, "solver": base.solver_name, "problems": len(picked),
               **({"against": " ".join(args.against)} if against is not None else {}),
               **_interleaved(base, other, picked, a_name, b_name)}
        if against is None:
            row["compiled_ready_s"] = round(ready_s, 2)
        rows.append(row)
        print(f"solvers: {row}", file=sys.stderr)
    if against is None:
        print(f"solvers: {build.summary()}", file=sys.stderr)
    return rows


def _interleaved(a: MultiVehicleOcp, b: MultiVehicleOcp, picked: list, a_name: str, b_name: str) -> dict:
    """Each recorded problem solved by ``a`` and ``b`` in alternating order: their medians and p99, the median of the
    per-problem ratios, iterations, whether they converged alike, and how far apart their solutions are."""
    times: dict[int, list[float]] = {id(a): [], id(b): []}
    iters: dict[int, list[int]] = {id(a): [], id(b): []}
    ratios, diffs, same_iter, same_status = [], [], 0, 0
    for k, (args, kw) in enumerate(picked):
        pair = (a, b) if k % 2 == 0 else (b, a)
        results = {id(o): o.solve(*args, **kw) for o in pair}
        for o in pair:
            times[id(o)].append(results[id(o)].solve_time_s * 1e3)
            iters[id(o)].append(results[id(o)].iterations)
        ra, rb = results[id(a)], results[id(b)]
        ratios.append(rb.solve_time_s / ra.solve_time_s)
        diffs.append(float(np.abs(ra.states - rb.states).max()))
        same_iter += ra.iterations == rb.iterations
        same_status += ra.success == rb.success
    out: dict = {}
    for o, name in ((a, a_name), (b, b_name)):
        out[f"{name}_median_ms"] = round(float(np.median(times[id(o)])), 2)
        out[f"{name}_p99_ms"] = round(float(np.percentile(times[id(o)], 99)), 2)
    out["ratio_median"] = round(float(np.median(ratios)), 3)
    for o, name in ((a, a_name), (b, b_name)):
        out[f"{name}_iterations_median"] = float(np.median(iters[id(o)]))
    out.update({"same_iterations": f"{same_iter}/{len(picked)}", "same_convergence": f"{same_status}/{len(picked)}",
                "state_diff_p50": f"{np.median(diffs):.1e}", "max_state_diff": f"{max(diffs):.1e}"})
    return out
