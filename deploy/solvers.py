"""``scdmpc build-solvers``: compile every NLP solver a fleet needs into the cache, in parallel, with progress.

Also what ``launch`` and ``sim`` call before a run (:func:`prepare_solvers`): with
``controller.compiled_solvers = build`` they compile what the cache lacks first; with ``cached``
(the default) they say in one line how many solvers will run interpreted and how to compile them.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from common.config import Config, build_config, load_config
from deploy.args import EXIT_NOT_REACHED, EXIT_OK, positive_int
from deploy.progress import Progress

Problem = tuple[int, int, bool]  # (vehicles, obstacle slots, tube)
# agent.protocol and agent.solvers (casadi) are imported where they are used: the command line parser imports
# this module for every command


def fleet_problems(cfg: Config, controller: str, n_vehicles: int) -> list[Problem]:
    """Every OCP the controllers of an ``n_vehicles`` fleet build (CMPC: one over the whole fleet)."""
    from agent.protocol import SolverBank

    if controller == "cmpc":
        return [(n_vehicles, 0, False)]
    return SolverBank.fleet_problems(cfg, n_vehicles)


def _bank(cfg: Config, mode: str) -> Any:
    from agent.protocol import SolverBank
    from agent.solvers import SolverSource
    from common.model import VehicleModel

    bank = SolverBank(VehicleModel(cfg.vehicle), cfg)
    bank.source = replace(SolverSource.from_config(cfg.controller), mode=mode)
    return bank


def missing(cfg: Config, problems: list[Problem]) -> list[Problem]:
    """The problems whose compiled solver the cache does not hold: by their descriptors (nothing built), and
    where a descriptor is not known while the cache holds solvers, by building the problem's expressions."""
    bank = _bank(cfg, "cached")
    unknown = [p for p in problems if not bank.cached(*p)]
    if not unknown or not any(bank.source.cache_dir.glob("*.casadi")):
        return unknown
    for problem in unknown:  # a setting that does not enter the problem changed its descriptor: look it up exactly
        _bank(cfg, "cached").get(*problem)  # (names it by its descriptor if the cache holds it)
    return [p for p in unknown if not bank.cached(*p)]


def _compile(cfg_dict: dict, problem: Problem) -> tuple[Problem, float]:
    """Worker: compile one problem's solver into the cache; returns it and the seconds it took."""
    t0 = time.perf_counter()
    _bank(build_config(cfg_dict, []), "build").get(*problem)
    return problem, time.perf_counter() - t0


@dataclass
class BuildReport:
    problems: int
    cached: int
    built: int
    seconds: float
    compiler: bool
    failed: int = 0

    def line(self, cache_dir: Path) -> str:
        if not self.compiler:
            return f"solvers: no C compiler found: {self.problems - self.cached} of {self.problems} run interpreted"
        failed = f", {self.failed} failed (interpreted)" if self.failed else ""
        return (f"solvers: {self.cached + self.built} of {self.problems} compiled in {cache_dir} ({self.cached} were "
                f"there, {self.built} compiled in {self.seconds:.0f} s{failed})")


def build(cfg: Config, problems: list[Problem], jobs: int, show: bool) -> BuildReport:
    """Compile what the cache lacks of ``problems``, ``jobs`` at a time, largest first."""
    from agent.solvers import compiler_id

    todo = sorted(missing(cfg, problems), key=lambda p: (-p[0], -p[1]))
    report = BuildReport(len(problems), len(problems) - len(todo), 0, 0.0, compiler_id() is not None)
    if not todo or not report.compiler:
        return report
    t0 = time.monotonic()
    progress = Progress("build-solvers", show, unit="solver")
    progress(0, len(todo))
    workers = max(1, min(jobs, len(todo)))
    with ProcessPoolExecutor(max_workers=workers) as pool:
        queue, pending, done, last = list(todo), {}, 0, ""
        while queue or pending:
            while queue and len(pending) < workers:  # as many in flight as compile: the display names them
                problem = queue.pop(0)
                try:
                    pending[pool.submit(_compile, cfg.to_dict(), problem)] = problem
                except BrokenProcessPool:  # a worker died (its failure is counted): the rest stay interpreted
                    report.failed += 1 + len(queue)
                    queue.clear()
            # a large solver compiles for minutes: the display ticks every second meanwhile
            finished, _ = wait(pending, timeout=1.0, return_when=FIRST_COMPLETED)
            for future in finished:
                del pending[future]
                done += 1
                last = _finished(future, report) or last
            progress(done, len(todo), f"  compiling {_names(pending.values()) or '-'}{last}")
    progress.close()
    report.seconds = time.monotonic() - t0
    return report


def _finished(future: Future, report: BuildReport) -> str:
    """Count one finished compilation; the progress note about it (a failure is said in a line of its own)."""
    try:
        (m, k, _), seconds = future.result()
    except Exception as exc:  # a compiler error: that solver stays interpreted, the others go on
        report.failed += 1
        print(f"solvers: a compilation failed ({str(exc).strip().splitlines()[-1][:160]})", file=sys.stderr)
        return ""
    report.built += 1
    return f"; last: {m} vehicles, {k} slots, {seconds:.0f} s"


def _names(problems: Any) -> str:
    return ", ".join(f"{m} vehicles/{k} slots" for m, k, _ in problems)


def prepare_solvers(cfg: Config, controller: str, n_vehicles: int, quiet: bool) -> None:
    """Before a run: compile the fleet's missing solvers (``build``), or say how many run interpreted (``cached``)."""
    mode = cfg.controller.compiled_solvers
    if mode == "off":
        return
    from agent.solvers import SolverSource

    problems = fleet_problems(cfg, controller, n_vehicles)
    source = SolverSource.from_config(cfg.controller)
    if mode == "build":
        report = build(cfg, problems, os.cpu_count() or 1, not quiet)
        if report.built or not report.compiler:
            print(report.line(source.cache_dir), file=sys.stderr)
        return
    lacking = missing(cfg, problems)
    if lacking and not quiet:
        print(f"solvers: {len(lacking)} of {len(problems)} not compiled yet, they run interpreted (slower, same "
              f"results); `scdmpc build-solvers --vehicles {n_vehicles}` compiles them once", file=sys.stderr)


def add_parser(sub: argparse._SubParsersAction) -> None:
    """``scdmpc build-solvers``."""
    p = sub.add_parser("build-solvers", help="compile the NLP solvers a fleet needs into the cache (faster agents; "
                                             "once per machine and settings)")
    p.add_argument("--vehicles", type=positive_int, default=4,
                   help="fleet size whose solvers to compile (default 4; a fleet of N needs those of 1..min(N, 8) vehicles)")
    p.add_argument("--controller", choices=("scdmpc", "cmpc"), default="scdmpc", help="whose solvers (default scdmpc)")
    p.add_argument("--jobs", type=positive_int, default=os.cpu_count() or 1,
                   help="compilers run at once (default: the number of cores)")
    p.add_argument("--config", type=Path, default=None, help="config TOML file (settings that enter the problem matter)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="SECTION.FIELD=VALUE")
    p.add_argument("--check", action="store_true",
                   help="only say which solvers the cache holds, compile nothing (exit 1 if any is missing)")
    p.add_argument("--quiet", action="store_true", help="no progress output")
    p.set_defaults(func=cmd_build_solvers)


def cmd_build_solvers(args: argparse.Namespace) -> int:
    from agent.solvers import SolverSource

    cfg = load_config(args.config, args.overrides)
    problems = fleet_problems(cfg, args.controller, args.vehicles)
    source = SolverSource.from_config(cfg.controller)
    if args.check:
        lacking = missing(cfg, problems)
        print(f"solvers: {len(problems) - len(lacking)} of {len(problems)} compiled in {source.cache_dir}")
        for m, k, tube in lacking:
            print(f"  missing: {m} vehicles, {k} obstacle slots{', tube' if tube else ''}")
        return EXIT_OK if not lacking else EXIT_NOT_REACHED
    report = build(cfg, problems, args.jobs, not args.quiet)
    print(report.line(source.cache_dir))
    return EXIT_OK if report.compiler and not report.failed else EXIT_NOT_REACHED
