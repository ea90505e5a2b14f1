"""The agent host: one process that builds the fleet's solvers once and forks the agents of this machine from it.

Every SCDMPC agent of a fleet builds the same solver bank (:meth:`agent.protocol.SolverBank.for_fleet`: one
OCP per cluster size and obstacle slots, seconds to half a minute each agent). Spawned as fresh interpreters,
N agents on one machine build it N times; forked from this process, they share one build (copy on write) and
are up as soon as it is done. ``scdmpc launch`` starts the agents of the lab's machine this way
(``lab.agent_start = "fork"``); agents on other hosts are spawned there and build their own.

The host never touches Zenoh (a forked Zenoh runtime is not usable): it reads every agent's run spec and
credential from standard input (one :func:`common.runspec.process_input_line` per id, in the order of
``--ids``), builds (while the lab comes up), waits for the line ``go`` (the router is up; end of input: stop
without forking), and forks one child per agent, each with its own log (``LOGS/agent-<i>.log``), its own
credential and its own session, opened after the fork. Then it exits, so that its children are adopted by the
launcher (``--parent``, a child subreaper: :mod:`deploy.fleet.adopt`) and are its children like spawned ones.

Reports go to the launcher on the file descriptor ``--report-fd``, one line each:

* ``built D T``: D of the T solvers are built (the launcher's progress and its start-up timeout);
* ``agent I PID``: agent I runs as process PID and is the launcher's child now (written by the agent);

A stop (SIGTERM) while it builds ends the host before any agent exists; the signals are blocked while it
forks, so every agent that exists has reported itself.
"""

from __future__ import annotations

import argparse
import io
import os
import signal
import sys
import time
import traceback
from typing import IO, Any, NoReturn

from agent.process import run_agent
from agent.protocol import SolverBank
from common.access import Credential, user_of
from common.errors import ConfigError
from common.nodes import Node
from common.runspec import RunSpec, process_input

ADOPTION_TIMEOUT_S = 10.0  # a forked agent waits this long for the host to exit and the launcher to adopt it
STOP_SIGNALS = {signal.SIGTERM, signal.SIGINT}


class _Orphaned(Exception):
    """The launcher is gone while the host builds."""


def parse_ids(text: str) -> list[int]:
    """``0,1,5`` -> [0, 1, 5]: distinct vehicle ids >= 0 (a one-line error otherwise)."""
    try:
        ids = [int(part) for part in text.split(",")]
    except ValueError:
        raise ConfigError(f"--ids {text!r}: expected vehicle ids separated by commas, e.g. 0,1,2") from None
    if any(i < 0 for i in ids) or len(set(ids)) != len(ids):
        raise ConfigError(f"--ids {text!r}: expected distinct vehicle ids >= 0")
    return ids


def read_inputs(ids: list[int], stdin: IO[str]) -> list[tuple[RunSpec, Credential | None]]:
    """Each agent's run spec and credential, one standard-input line per id; all of one SCDMPC run."""
    inputs = [process_input("-", user_of(Node.agent(i)), io.StringIO(stdin.readline())) for i in ids]
    runs = {spec.run_id for spec, _ in inputs}
    spec = inputs[0][0]
    if len(runs) != 1:
        raise ConfigError(f"standard input: expected the specs of one run, got runs {sorted(runs)}")
    if spec.controller != "scdmpc":
        raise ConfigError(f"the run's controller is {spec.controller}: the agent host forks SCDMPC agents only")
    if not all(i < spec.scenario.n for i in ids):
        raise ConfigError(f"--ids: expected ids 0..{spec.scenario.n - 1}")
    return inputs


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m agent.forkhost",
                                description="Build a fleet's solvers once and fork its agents (started by scdmpc launch).")
    p.add_argument("--ids", required=True, help="the vehicle ids of the agents to fork, e.g. 0,1,2")
    p.add_argument("--logs", required=True, help="the run's logs folder: agent I writes LOGS/agent-I.log")
    p.add_argument("--report-fd", type=int, required=True, help="file descriptor for the reports to the launcher")
    p.add_argument("--parent", type=int, required=True, help="the launcher's process id (it adopts the agents)")
    args = p.parse_args(argv)
    try:
        ids = parse_ids(args.ids)
        inputs = read_inputs(ids, sys.stdin)
        report = os.fdopen(args.report_fd, "w", buffering=1)
    except (ConfigError, OSError) as exc:
        print(f"agent host: error: {exc}", file=sys.stderr)
        return 2
    spec = inputs[0][0]

    built = [0]

    def on_built(done: int, total: int) -> None:
        if os.getppid() != args.parent:
            raise _Orphaned
        built[0] = done
        report.write(f"built {done} {total}\n")

    t0 = time.perf_counter()
    try:
        bank = SolverBank.for_fleet(spec.cfg, spec.scenario.n, on_built=on_built)
    except _Orphaned:
        print("agent host: the launcher is gone; stopping", file=sys.stderr)
        return 0
    print(f"[agent host] {built[0]} solvers built in {time.perf_counter() - t0:.2f} s", file=sys.stderr, flush=True)
    if sys.stdin.readline().strip() != "go":  # the launcher says go once the lab's router is up
        print("[agent host] not told to fork the agents (the launcher stopped); stopping", file=sys.stderr)
        return 0
    print(f"[agent host] forking agents {args.ids}", file=sys.stderr, flush=True)
    signal.pthread_sigmask(signal.SIG_BLOCK, STOP_SIGNALS)  # no stop between two forks: every agent reports itself
    sys.stdout.flush()
    sys.stderr.flush()
    host = os.getpid()
    for vehicle, (spec_i, credential) in zip(ids, inputs):
        if os.fork() == 0:
            _agent(vehicle, spec_i, credential, bank, args, host, report)
    os._exit(0)  # at once (no teardown of the bank): the agents wait for this exit to be adopted


def _agent(vehicle: int, spec: RunSpec, credential: Credential | None, bank: Any, args: argparse.Namespace,
           host: int, report: IO[str]) -> NoReturn:
    """A forked agent: its own log, adopted by the launcher, then the agent process's main loop."""
    code = 1
    try:
        log = os.open(os.path.join(args.logs, f"agent-{vehicle}.log"), os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        os.dup2(log, 1)
        os.dup2(log, 2)
        os.close(log)
        null = os.open(os.devnull, os.O_RDONLY)
        os.dup2(null, 0)
        os.close(null)
        deadline = time.monotonic() + ADOPTION_TIMEOUT_S
        while os.getppid() == host and time.monotonic() < deadline:
            time.sleep(0.001)
        if os.getppid() == args.parent:
            report.write(f"agent {vehicle} {os.getpid()}\n")
            report.close()
            signal.pthread_sigmask(signal.SIG_UNBLOCK, STOP_SIGNALS)
            code = run_agent(spec, Node.agent(vehicle), credential, bank)
        else:
            print(f"agent: error: not adopted by the launcher (pid {args.parent}) after the agent host's exit; "
                  f"parent is {os.getppid()}", file=sys.stderr)
            code = 2
    except BaseException:  # noqa: BLE001 - a forked child must never return into the host's code
        traceback.print_exc()
    finally:
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)


if __name__ == "__main__":
    sys.exit(main())
