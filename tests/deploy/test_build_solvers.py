"""``scdmpc build-solvers``'s progress while solvers compile (the compilation itself: tests/agent/test_solvers.py)."""

from __future__ import annotations

import io
import re
import time

from common.config import build_config
from deploy import solvers


def _slow_compile(cfg_dict: dict, problem: tuple) -> tuple[tuple, float]:
    time.sleep(2.5 if problem[0] == 3 else 0.2)
    return problem, 2.5


class _Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_the_progress_ticks_while_a_solver_compiles_and_names_it(monkeypatch):
    """A large solver compiles for minutes: the display is rewritten every second meanwhile (the elapsed time moves)
    and names the solvers being compiled, then counts each one done."""
    problems = [(3, 0, True), (2, 0, True)]
    monkeypatch.setattr(solvers, "missing", lambda cfg, ps: list(ps))
    monkeypatch.setattr(solvers, "_compile", _slow_compile)
    monkeypatch.setattr("agent.solvers.compiler_id", lambda: "gcc test")
    term = _Terminal()
    monkeypatch.setattr(solvers.sys, "stderr", term)  # deploy.progress writes to the same sys.stderr
    report = solvers.build(build_config({}, []), problems, jobs=1, show=True)
    assert (report.built, report.failed) == (2, 0)
    lines = [x for x in term.getvalue().split("\r") if x]
    ticks = [x for x in lines if "solver 0/2" in x and "compiling 3 vehicles/0 slots" in x]
    assert len(ticks) >= 2, lines  # rewritten while the first one compiles, not only when it is done
    assert len({re.search(r"(\d+\.\d) s", x).group(1) for x in ticks}) >= 2  # ... with the elapsed time moving
    assert not any("2 vehicles" in x for x in ticks)  # one job: the other one waits, and is not named
    assert any("solver 2/2" in x for x in lines)


def _dying_compile(cfg_dict: dict, problem: tuple) -> tuple[tuple, float]:
    import os

    os._exit(3)  # the worker process dies (killed, out of memory)


def test_a_worker_that_dies_leaves_every_solver_not_built_counted_as_failed_and_stops_nothing_else(monkeypatch, capsys):
    problems = [(3, 0, True), (2, 0, True), (1, 0, True)]
    monkeypatch.setattr(solvers, "missing", lambda cfg, ps: list(ps))
    monkeypatch.setattr(solvers, "_compile", _dying_compile)
    monkeypatch.setattr("agent.solvers.compiler_id", lambda: "gcc test")
    report = solvers.build(build_config({}, []), problems, jobs=1, show=False)
    assert (report.built, report.failed) == (0, 3)
    assert "3 failed (interpreted)" in report.line(solvers.Path("/cache"))
    assert "a compilation failed" in capsys.readouterr().err
