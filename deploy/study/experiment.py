"""``scdmpc experiment``: a grid of runs (controllers x vehicles x seeds x network settings).

Every run is a child process (``scdmpc sim`` for ``--runtime inprocess``, forked by default from the run host that
built the SCDMPC solvers once, :mod:`deploy.study.runhost`; ``scdmpc launch`` for ``--runtime fleet``) writing into
``DIR/runs/<run id>/``; a run is finished when its
``summary.json`` exists, so an interrupted experiment continues where it stopped and never redoes
a finished run (a run that crashed is tried again). Up to ``--jobs`` runs go in parallel. At the
end (and on Ctrl-C, for what is finished) the results are collected into ``DIR/results.csv`` (one
row per run: parameters, status and every summary key, nested keys joined with dots),
``DIR/table.md`` (means and spread per setting) and the figures (``DIR/fig_*.png``), see
:mod:`deploy.study.results`.

Network settings (``--eth-delay`` ... ``--loss``, one value or a list each) work in both runtimes.
In-process (the default) they put every message and every computation on the simulated time line
(``sim.timing = auto`` becomes ``modelled``, see :mod:`deploy.inprocess`): a delay sweep then gives
the same decisions on every machine and costs no real time; the fleet runtime (``--clock realtime``)
validates it.
"""

from __future__ import annotations

import argparse
import contextlib
import itertools
import json
import os
import signal
import subprocess
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from common.errors import ConfigError, ScdmpcError
from common.families import GENERATORS, family_scenario
from common.files import write_atomic, write_json_atomic
from deploy.args import int_list, interrupts_held, positive_int, seconds
from deploy.fleet.launch import PROJECT_ROOT, child_env
from deploy.progress import Progress
from deploy.study import results
from deploy.study.hosted import RunHost

NETWORK_AXES = ("eth_delay_ms", "eth_jitter_ms", "wifi_delay_ms", "wifi_jitter_ms", "loss")
NETWORK_FLAGS = {"eth_delay_ms": "--eth-delay", "eth_jitter_ms": "--eth-jitter", "wifi_delay_ms": "--wifi-delay",
                 "wifi_jitter_ms": "--wifi-jitter", "loss": "--loss"}


@dataclass(frozen=True)
class RunParams:
    """One point of the grid; network values are None when the option was not given (config default)."""

    controller: str
    vehicles: int
    seed: int
    eth_delay_ms: float | None = None
    eth_jitter_ms: float | None = None
    wifi_delay_ms: float | None = None
    wifi_jitter_ms: float | None = None
    loss: float | None = None

    @property
    def run_id(self) -> str:
        parts = [self.controller, f"n{self.vehicles}", f"s{self.seed}"]
        for axis, tag in zip(NETWORK_AXES, ("eth", "ethj", "wifi", "wifij", "loss")):
            value = getattr(self, axis)
            if value is not None:
                parts.append(f"{tag}{value:g}")
        return "-".join(parts)


@dataclass(frozen=True)
class ExperimentSpec:
    """What ``scdmpc experiment`` was asked to run (kept as ``DIR/experiment.json``)."""

    runtime: str
    controllers: tuple[str, ...]
    vehicles: tuple[int, ...]
    seeds: tuple[int, ...]
    network: dict[str, tuple[float, ...] | None]
    duration_s: float | None
    clock: str | None
    time_scale: float | None
    timeout_s: float | None
    config: str | None
    overrides: tuple[str, ...]
    scenario_family: str | None = None  # every run on this family's scenarios (None: the formation)
    jitter_fraction: float | None = None  # a link's jitter, where not swept: this fraction of its delay

    def grid(self) -> list[RunParams]:
        axes = [self.network.get(a) or (None,) for a in NETWORK_AXES]
        runs = []
        for values in itertools.product(*axes):
            for n in self.vehicles:
                for seed in self.seeds:
                    for c in self.controllers:
                        runs.append(RunParams(c, n, seed, *values))
        return runs


def _float_list(text: str) -> tuple[float, ...]:
    out = []
    for part in text.split(","):
        part = part.strip()
        if not part:
            continue
        try:
            value = float(part)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a number or a list like 0,5,20, got {part!r}") from None
        if not value >= 0 or value == float("inf"):
            raise argparse.ArgumentTypeError(f"expected values >= 0, got {part!r}")
        out.append(value)
    if not out:
        raise argparse.ArgumentTypeError(f"expected a list like 0,5,20, got {text!r}")
    return tuple(out)


def _fraction(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number from 0 to 10, got {text!r}") from None
    if not 0 <= value <= 10:
        raise argparse.ArgumentTypeError(f"expected a number from 0 to 10, got {text!r}")
    return value


def _controllers(text: str) -> tuple[str, ...]:
    out = tuple(c.strip() for c in text.split(",") if c.strip())
    bad = [c for c in out if c not in ("scdmpc", "cmpc")]
    if bad or not out:
        raise argparse.ArgumentTypeError(f"expected a list of scdmpc, cmpc; got {text!r}")
    return out


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--vehicles", type=int_list, default=[2, 4, 6, 8], help="vehicle counts, e.g. 2,4,8 or 2-6 (default 2,4,6,8)")
    p.add_argument("--seeds", type=int_list, default=[1, 2, 3], help="seeds, e.g. 1-10 (default 1-3)")
    p.add_argument("--controllers", type=_controllers, default=("cmpc", "scdmpc"), help="default cmpc,scdmpc")
    p.add_argument("--runtime", choices=("inprocess", "fleet"), default="inprocess",
                   help="inprocess: `scdmpc sim` per run (default); fleet: `scdmpc launch` per run (MCAP log kept)")
    p.add_argument("--start", choices=("fork", "spawn"), default="fork",
                   help="in-process runs: fork (default) every run from one host process that builds the SCDMPC solvers "
                        "once, or spawn each as a new scdmpc sim process that builds its own (the same results)")
    p.add_argument("--jobs", type=positive_int, default=None,
                   help="runs in parallel (default: the core count in-process, 1 for the fleet)")
    p.add_argument("--duration", type=seconds, default=None, help="simulated seconds per run (default sim.duration_s)")
    p.add_argument("--config", type=Path, default=None, help="config TOML for every run")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="SECTION.FIELD=VALUE",
                   help="config override for every run (repeatable)")
    for axis, flag in NETWORK_FLAGS.items():
        unit = "probability" if axis == "loss" else "ms"
        p.add_argument(flag, dest=axis, type=_float_list, default=None, metavar="LIST",
                       help=f"{axis.replace('_', ' ').replace(' ms', '')} [{unit}], one value or a list (a sweep)")
    p.add_argument("--jitter-fraction", type=_fraction, default=None, metavar="F",
                   help="each link's jitter (where not given) is this fraction of its delay, e.g. 0.2")
    p.add_argument("--clock", choices=("simulated", "realtime"), default=None,
                   help="fleet runtime: lab clock (default simulated; delays only change decisions in realtime)")
    p.add_argument("--time-scale", type=float, default=None, help="fleet runtime, realtime clock: wall s per simulated s")
    p.add_argument("--timeout", type=seconds, default=None, help="fleet runtime: wall seconds per run before it is stopped")
    p.add_argument("--scenario-family", default=None, choices=tuple(GENERATORS), metavar="FAMILY",
                   help=f"every run on this scenario family ({', '.join(GENERATORS)}; default: the formation)")
    p.add_argument("--out", type=Path, required=True, help="experiment directory (created; resumed if it exists)")
    p.add_argument("--no-figures", action="store_true", help="write results.csv and table.md only")
    p.add_argument("--quiet", action="store_true", help="no progress lines")


def spec_from_args(args: argparse.Namespace) -> ExperimentSpec:
    network = {a: getattr(args, a) for a in NETWORK_AXES}
    if args.runtime == "inprocess":
        given = [f for f, v in (("--clock", args.clock), ("--time-scale", args.time_scale), ("--timeout", args.timeout))
                 if v is not None]
        if given:
            raise ConfigError(f"{', '.join(given)}: only with --runtime fleet (in-process runs are on the simulated time line)")
    if args.out.exists() and not args.out.is_dir():
        raise ConfigError(f"--out {args.out} exists and is not a directory")
    return ExperimentSpec(runtime=args.runtime, controllers=tuple(args.controllers), vehicles=tuple(args.vehicles),
                          seeds=tuple(args.seeds), network=network, duration_s=args.duration, clock=args.clock,
                          time_scale=args.time_scale, timeout_s=args.timeout,
                          config=str(args.config.resolve()) if args.config else None, overrides=tuple(args.overrides),
                          scenario_family=args.scenario_family, jitter_fraction=args.jitter_fraction)


def run_command(spec: ExperimentSpec, run: RunParams, out: Path) -> list[str]:
    """The child command line of one run."""
    cmd = [sys.executable, "-m", "deploy.cli", "sim" if spec.runtime == "inprocess" else "launch",
           "--controller", run.controller, "--vehicles", str(run.vehicles), "--seed", str(run.seed),
           "--out", str(out), "--overwrite", "--quiet"]  # a resumed run replaces its unfinished attempt
    if spec.scenario_family is not None:
        cmd += ["--scenario-family", spec.scenario_family]
    if spec.duration_s is not None:
        cmd += ["--duration", repr(spec.duration_s)]
    if spec.config:
        cmd += ["--config", spec.config]
    for o in spec.overrides:
        cmd += ["--set", o]
    for axis, flag in NETWORK_FLAGS.items():
        value = getattr(run, axis)
        if value is None and spec.jitter_fraction is not None and axis.endswith("_jitter_ms"):
            delay = getattr(run, axis.replace("_jitter_ms", "_delay_ms"))
            value = None if delay is None else delay * spec.jitter_fraction
        if value is not None:
            cmd += [flag, repr(value)]
    if spec.runtime == "fleet":
        for flag, value in (("--clock", spec.clock), ("--time-scale", spec.time_scale), ("--timeout", spec.timeout_s)):
            if value is not None:
                cmd += [flag, str(value)]
    return cmd


def _validate_first(spec: ExperimentSpec) -> None:
    """Fail before starting anything if the config or a scenario of the grid is invalid."""
    from common.config import load_config
    from common.scenario import formation

    overrides = list(spec.overrides)
    if spec.duration_s is not None:
        overrides.append(f"sim.duration_s={spec.duration_s}")
    cfg = load_config(Path(spec.config) if spec.config else None, overrides)
    for n in spec.vehicles:
        for seed in spec.seeds:
            if spec.scenario_family is None:
                formation(n, seed, cfg)
            else:
                family_scenario(spec.scenario_family, n, seed, cfg)


def is_finished(run_dir: Path) -> bool:
    return (run_dir / "summary.json").is_file()


class Runner:
    """Runs the grid in parallel child processes; see the module docstring."""

    def __init__(self, spec: ExperimentSpec, out: Path, jobs: int, quiet: bool, start: str = "spawn"):
        """start: ``fork`` (in-process runs forked from the run host, :mod:`deploy.study.runhost`) or ``spawn``."""
        self.spec, self.out, self.jobs, self.quiet = spec, out, jobs, quiet
        self.fork = start == "fork" and spec.runtime == "inprocess"
        # one thread per run: the runs are the parallelism, and timing must not fight hidden BLAS threads
        self.env = child_env(OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1", MKL_NUM_THREADS="1")
        self.running: dict[str, tuple[Any, RunParams, float, Any]] = {}  # (Popen or HostedRun, run, start, log)
        self.failed: list[str] = []
        self.host: RunHost | None = None
        self.building: Progress | None = None  # the host's build, while it goes on

    def say(self, text: str) -> None:
        if not self.quiet:
            print(text, file=sys.stderr, flush=True)

    def _start(self, run: RunParams, forked: bool) -> None:
        run_dir = self.out / "runs" / run.run_id
        run_dir.mkdir(parents=True, exist_ok=True)
        write_json_atomic(run_dir / "params.json", asdict(run))
        log = open(run_dir / "run.log", "wb")  # noqa: SIM115 - closed when the run ends
        # a stop (Ctrl-C, SIGTERM) that came while the child is started but not yet in self.running would leave it
        # behind (seen in CI): the stop waits until it is registered, then the cleanup finds it
        with interrupts_held():
            proc: Any = None
            if forked and self.host is not None:
                try:
                    proc = self.host.start(run.run_id, run_command(self.spec, run, run_dir)[3:], run_dir / "run.log")
                except ScdmpcError:
                    self.say(f"the run host is gone (see {self.out / 'runhost.log'}): every run is its own process")
                    self.host.close()
                    self.host = None
            if proc is not None:
                log.close()  # the forked run writes it itself
                log = None
            else:
                proc = subprocess.Popen(run_command(self.spec, run, run_dir), stdout=log, stderr=subprocess.STDOUT,
                                        stdin=subprocess.DEVNULL, env=self.env, cwd=str(PROJECT_ROOT),
                                        start_new_session=True)
            self.running[run.run_id] = (proc, run, time.monotonic(), log)

    def _start_host(self, todo: list[RunParams]) -> None:
        """The run host, to build the SCDMPC solvers for the largest fleet of ``todo`` (see :meth:`_next_run`)."""
        vehicles = max((r.vehicles for r in todo if r.controller == "scdmpc"), default=0)
        self.host = RunHost(self.out / "runs", vehicles, self.spec.config, list(self.spec.overrides), self.env,
                            PROJECT_ROOT, self.out / "runhost.log")
        self.building = Progress(f"building the SCDMPC solvers of {vehicles} vehicles once for every run",
                                 not self.quiet, unit="solver")

    def _watch_host(self) -> None:
        """The host's build progress; a host that failed to start: every run is its own process from now on."""
        host = self.host
        if host is None or self.building is None:
            return
        if host.built[1]:
            self.building(*host.built)
        if host.ready or host.dead:
            self.building.close()
            self.building = None
        if not host.ready and host.dead:
            self.say(f"the run host failed (see {self.out / 'runhost.log'}): every run is its own process")
            host.close()
            self.host = None

    def _next_run(self, pending: list[RunParams]) -> tuple[RunParams, bool] | None:
        """The run to start now (taken from ``pending``) and whether it is forked from the host, or None (not now).
        While the host builds (on one core), runs that need no SCDMPC solvers start as their own processes on
        the other cores."""
        host = self.host
        if host is not None and not host.ready:
            i = next((k for k, r in enumerate(pending) if r.controller != "scdmpc"), None)
            if i is None or len(self.running) >= self.jobs - 1:
                return None
            return pending.pop(i), False
        if not pending or len(self.running) >= self.jobs:
            return None
        return pending.pop(0), host is not None

    def _reap(self, done: int, total: int, t_start: float) -> int:
        for run_id, (proc, _run, t0, log) in list(self.running.items()):
            code = proc.poll()
            if code is None:
                continue
            if log is not None:
                log.close()
            del self.running[run_id]
            run_dir = self.out / "runs" / run_id
            wall = time.monotonic() - t0
            write_atomic(run_dir / "exit_status", f"{code} {wall:.3f}\n")
            done += 1
            if is_finished(run_dir):
                s = json.loads((run_dir / "summary.json").read_text())
                arrived = "" if s.get("reached_formation") or "vehicles_at_goal" not in s else \
                    f" ({s['vehicles_at_goal']}/{s.get('vehicles')} at their goals, {s.get('goal_distance_left', 0):.0%} of the way left)"
                what = (f"{'reached' if s.get('reached_formation') else 'NOT reached'}{arrived}, collisions {s.get('collisions')}, "
                        f"path dev {s.get('path_deviation_m', float('nan')):.3f} m, "
                        f"max comp {s.get('max_computation_time_ms', float('nan')):.1f} ms")
            else:
                self.failed.append(run_id)
                tail = (run_dir / "run.log").read_text(errors="replace").strip().splitlines()[-1:] or ["no output"]
                what = f"FAILED (exit {code}): {tail[0]} - see {run_dir / 'run.log'}"
            elapsed = time.monotonic() - t_start
            eta = elapsed / max(done, 1) * (total - done)
            self.say(f"[{done}/{total}] {run_id}: {what} ({wall:.0f} s; elapsed {elapsed / 60:.1f} min, "
                     f"about {eta / 60:.1f} min left)")
        return done

    def run(self, todo: list[RunParams]) -> None:
        total, done, t_start = len(todo), 0, time.monotonic()
        pending = list(todo)
        try:
            if self.fork and pending:
                self._start_host(pending)
            while pending or self.running:
                self._watch_host()
                while (nxt := self._next_run(pending)) is not None:
                    self._start(*nxt)
                time.sleep(0.2)
                done = self._reap(done, total, t_start)
        finally:
            for proc, _run, _t0, log in self.running.values():
                # the child's own handlers stop its processes (the fleet launcher shuts its fleet down)
                with contextlib.suppress(ProcessLookupError, PermissionError):
                    os.killpg(proc.pid, signal.SIGTERM)
                try:
                    proc.wait(timeout=15)
                except subprocess.TimeoutExpired:
                    with contextlib.suppress(ProcessLookupError, PermissionError):
                        os.killpg(proc.pid, signal.SIGKILL)
                    proc.wait()
                if log is not None:
                    log.close()
            if self.host is not None:
                self.host.close()


def cmd_experiment(args: argparse.Namespace) -> int:
    spec = spec_from_args(args)
    _validate_first(spec)
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    spec_file = out / "experiment.json"
    write_json_atomic(spec_file, asdict(spec))
    grid = spec.grid()
    todo = [r for r in grid if not is_finished(out / "runs" / r.run_id)]
    jobs = args.jobs or ((os.cpu_count() or 1) if spec.runtime == "inprocess" else 1)
    runner = Runner(spec, out, jobs, args.quiet, args.start)
    if len(todo) < len(grid):
        runner.say(f"resuming: {len(grid) - len(todo)} of {len(grid)} runs already finished in {out}")
    runner.say(f"{len(todo)} runs to do, {jobs} in parallel ({spec.runtime})")
    interrupted = False
    try:
        runner.run(todo)
    except KeyboardInterrupt:
        interrupted = True
        runner.say("interrupted: writing the results of the finished runs; run the same command again to continue")
    rows = results.collect(out, grid)
    results.write_outputs(out, rows, spec, with_figures=not args.no_figures)
    finished = sum(1 for r in rows if r["status"] != "missing")
    runner.say(f"{finished}/{len(grid)} runs finished; results: {out / 'results.csv'}, {out / 'table.md'}")
    if interrupted:
        return 130
    return 0 if not runner.failed else 1
