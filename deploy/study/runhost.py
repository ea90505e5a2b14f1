"""The experiment's run host: the SCDMPC solvers built once, every in-process run forked from it.

An in-process SCDMPC run spends most of its wall time building its agents' solvers (interpreted, measured with
a second job beside it: 2.3 of 3.9 s for 4 vehicles, 8.3 of 12.3 s for 8), and every run of a grid builds the same
ones. So ``scdmpc experiment`` (``--start fork``, the default in-process) starts this host: it builds the bank once
(:meth:`agent.protocol.SolverBank.for_fleet` for the largest fleet of the grid's SCDMPC runs) and forks every run
from it. The child is ``scdmpc sim`` with the built bank (:func:`deploy.cli.main`), in its own session, writing its
output to the run's ``run.log`` and its run directory as a spawned run does; the same solvers give the same
decisions (tested). A run whose config changes the solvers (another controller or vehicle section) builds its
own, as before.

Protocol, one JSON object per line. The experiment writes on the host's standard input::

    {"run": RUN_ID, "argv": ["sim", ...], "log": PATH}

and the host answers on its standard output::

    {"built": D, "of": T}              while it builds
    {"ready": true}                    it takes runs
    {"started": RUN_ID, "pid": PID}    a run's process (a session leader: stopped by a signal to its group)
    {"exit": RUN_ID, "code": CODE}     its exit status

End of input: the host stops the runs still going (SIGTERM to their groups) and exits once they are gone; so does a
SIGTERM. The host's command line names the experiment's runs folder (``--runs``), and so does every run forked
from it, as a spawned run's does.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import select
import signal
import sys
import time
import traceback
from pathlib import Path
from typing import Any, NoReturn

from agent.protocol import SolverBank
from common.config import load_config
from common.errors import ConfigError
from deploy.study.hosted import STOP_WAIT_S


def _report(**fields: Any) -> None:
    sys.stdout.write(json.dumps(fields) + "\n")
    sys.stdout.flush()


def _run(request: dict[str, Any], bank: SolverBank | None) -> NoReturn:
    """The forked child: ``scdmpc ARGV`` with the host's bank, its output in the run's log; exits with its status."""
    code = 1
    try:
        os.setsid()
        for sig in (signal.SIGTERM, signal.SIGINT):
            signal.signal(sig, signal.SIG_DFL)  # the command installs its own
        log = os.open(request["log"], os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        null = os.open(os.devnull, os.O_RDONLY)
        os.dup2(null, 0)
        os.dup2(log, 1)
        os.dup2(log, 2)
        from deploy.cli import main

        if bank is not None:
            print(f"[run host] run {request['run']} forked with the SCDMPC solvers built once", file=sys.stderr, flush=True)
        code = main(list(request["argv"]), solvers=bank)
    except BaseException:  # noqa: BLE001 - whatever happens, the child reports through its status, never returns
        traceback.print_exc()
    finally:
        with contextlib.suppress(Exception):
            sys.stdout.flush()
            sys.stderr.flush()
        os._exit(code)


def _reap(runs: dict[int, str]) -> None:
    """Report every run that has ended."""
    while runs:
        try:
            pid, status = os.waitpid(-1, os.WNOHANG)
        except ChildProcessError:
            return
        if pid == 0:
            return
        if pid in runs:
            _report(exit=runs.pop(pid), code=os.waitstatus_to_exitcode(status))


def _stop(runs: dict[int, str]) -> None:
    """SIGTERM to every run's group, SIGKILL after STOP_WAIT_S; every exit reported."""
    for pid in runs:
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(pid, signal.SIGTERM)
    deadline = time.monotonic() + STOP_WAIT_S
    while runs and time.monotonic() < deadline:
        time.sleep(0.05)
        _reap(runs)
    for pid in runs:
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(pid, signal.SIGKILL)
    while runs:
        time.sleep(0.05)
        _reap(runs)


def serve(bank: SolverBank | None) -> int:
    """Fork a run for every request on standard input until its end (or a SIGTERM), reporting starts and exits."""
    stop = []
    signal.signal(signal.SIGTERM, lambda _s, _f: stop.append(True))
    runs: dict[int, str] = {}
    while not stop:
        ready, _, _ = select.select([sys.stdin], [], [], 0.1)
        if ready:
            line = sys.stdin.readline()
            if not line:
                break
            request = json.loads(line)
            sys.stdout.flush()
            sys.stderr.flush()
            pid = os.fork()
            if pid == 0:
                _run(request, bank)
            runs[pid] = request["run"]
            _report(started=request["run"], pid=pid)
        _reap(runs)
    _stop(runs)
    return 0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m deploy.study.runhost",
                                description="Build the SCDMPC solvers once and fork the experiment's in-process runs "
                                            "(started by scdmpc experiment).")
    p.add_argument("--runs", type=Path, required=True, help="the experiment's runs folder")
    p.add_argument("--vehicles", type=int, default=0, help="build every solver of an SCDMPC fleet this large (0: none)")
    p.add_argument("--config", type=Path, help="the experiment's config TOML")
    p.add_argument("--set", dest="overrides", action="append", default=[], help="the experiment's config overrides")
    args = p.parse_args(argv)
    try:
        cfg = load_config(args.config, args.overrides)
    except ConfigError as exc:
        print(f"run host: error: {exc}", file=sys.stderr)
        return 2
    t0 = time.perf_counter()
    bank = SolverBank.for_fleet(cfg, args.vehicles, on_built=lambda d, t: _report(built=d, of=t)) if args.vehicles else None
    if bank is not None:
        print(f"[run host] {len(SolverBank.fleet_problems(cfg, args.vehicles))} solvers built in "
              f"{time.perf_counter() - t0:.2f} s", file=sys.stderr, flush=True)
    _report(ready=True)
    return serve(bank)


if __name__ == "__main__":
    sys.exit(main())
