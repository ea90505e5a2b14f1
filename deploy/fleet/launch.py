"""``scdmpc launch``: start, watch and stop a fleet (``scdmpc netem`` is :mod:`deploy.fleet.netem`).

The launcher starts the lab simulator (which hosts the Zenoh router), waits for its liveliness
token, starts one agent process per vehicle (or the central CMPC process; the agents of this machine
forked from one agent host that builds their solvers once, :mod:`agent.forkhost`), waits for every
agent's token (liveliness, never sleeps), tells the lab to start, shows progress, and when the
lab is done, stops every process and writes ``DIR/summary.json``. Every exit path (the end, a
crashed lab, a timeout, Ctrl-C, an exception) goes through :meth:`Fleet.shutdown`: SIGTERM, then
SIGKILL after a grace period, so no process is left behind. A crashed agent is reported and the
run goes on (its vehicle drives its agreed plan to its end, at rest). Per-process logs go to ``DIR/logs/``.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import queue
import secrets
import shlex
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

from common.access import Credential, make_credentials, user_of
from common.config import Config
from common.errors import ConfigError, ScdmpcError
from common.files import write_json_atomic
from common.keys import Keys
from common.nodes import CENTRAL, LAB, Node, controller_nodes
from common.runspec import RunSpec, claim_run_dir, process_input_line
from common.scenario import Scenario
from common.transport import endpoint, free_tcp_port, open_session, reliable_put
from deploy.args import sigterm_as_interrupt
from deploy.fleet.adopt import Adopted, HostReports, set_subreaper
from deploy.fleet.hosts import LAB_HOST, Inventory
from deploy.progress import Progress

PROJECT_ROOT = Path(__file__).resolve().parents[2]
GRACE_S = 5.0
AGENT_HOST = "agent-host"  # the process that builds the solvers once and forks the local agents (agent/forkhost.py)
DEFAULT_FOXGLOVE_PORT = 8765  # Foxglove's default for a WebSocket connection


def child_env(**extra: str) -> dict[str, str]:
    """Environment of a child process of ours: this project importable, plus ``extra``."""
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(PROJECT_ROOT), env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    env.update(extra)
    return env


def _progress_report(info: Any) -> tuple[int, int, list[int]] | None:
    """(steps done, total, lost vehicles) of a progress message, or None if it is not a well-formed one."""
    if not isinstance(info, dict):
        return None
    step, total, lost = info.get("step", 0), info.get("total", 1), info.get("lost") or []
    if not all(isinstance(v, int) and not isinstance(v, bool) and 0 <= v < 2**40 for v in (step, total)) \
            or not isinstance(lost, list) or not all(isinstance(v, int) for v in lost):
        return None
    return step, max(total, 1), lost[:64]


def _startup_report(payload: bytes) -> tuple[int, int] | None:
    """(solvers built, of) of an agent's startup report, or None if it is not a well-formed one."""
    try:
        info = json.loads(payload)
    except ValueError:
        return None
    if not isinstance(info, dict):
        return None
    done, total = info.get("built"), info.get("of")
    if not isinstance(done, int) or not isinstance(total, int) or not 0 <= done <= total or total < 1:
        return None
    return done, total


def _startup_progress(built: dict[str, tuple[int, int, int]], agents: int) -> tuple[int, int]:
    """(solvers built, solvers to build) of a fleet's start-up from its reporters' (built, of, agents it builds
    for): an agent builds its own, the agent host one set for all it forks; an agent not heard of yet counts
    as many as the others build each."""
    covered = sum(a for _, _, a in built.values())
    per_agent = max((t for _, t, _ in built.values()), default=0)
    return sum(b for b, _, _ in built.values()), sum(t for _, t, _ in built.values()) + max(agents - covered, 0) * per_agent


class FleetError(ScdmpcError):
    """The fleet could not be brought up or the lab failed."""


class Fleet:
    """The processes of one run."""

    def __init__(self, spec: RunSpec, out: Path, quiet: bool = False, foxglove_port: int | None = None,
                 credentials: dict[str, Credential] | None = None, inventory: Inventory | None = None):
        self.spec, self.out, self.quiet = spec, out, quiet
        self.credentials = credentials or {}
        self.inventory = inventory
        self.foxglove_port = foxglove_port
        self.last_step = 0  # the steps the lab reported done
        self.live: Any = None
        self.logs = out / "logs"
        self.logs.mkdir(parents=True, exist_ok=True)
        self.keys = Keys(spec.run_id)
        self.procs: dict[str, subprocess.Popen] = {}
        self.roles: dict[str, tuple[str, Any]] = {}
        self.placed: dict[str, str] = {}  # process name -> host name
        self._log_files: list[Any] = []
        self.events: queue.Queue = queue.Queue(maxsize=10000)
        self.reported_exits: set[str] = set()
        self.failures: list[str] = []
        self.memory: dict[str, dict[str, Any]] = {}
        self.startup_s: dict[str, float] = {}  # seconds from the start of run() until the lab / the agents were up
        self.host_reports: HostReports | None = None  # the agent host's reports, if the local agents are forked
        self.forked: list[str] = []  # the agents forked from the agent host
        self.unadopted: set[str] = set()  # forked agents whose process the launcher has not been told yet
        self.subreaper = False
        self._host_asked = False  # start_agent_host() ran
        self.t0 = time.monotonic()

    def say(self, text: str) -> None:
        if not self.quiet:
            print(text, file=sys.stderr, flush=True)

    def _spawn(self, name: str, role: str | None, ident: Any, module: str, extra: list[str], nodes: list[Node],
               pass_fds: tuple[int, ...] = (), keep_stdin: bool = False) -> None:
        """Start a process on its host (the inventory's prefix, or here) with the spec and the credential of each of
        ``nodes`` on stdin (one line each; keep_stdin: stdin stays open for more); role None: a helper, not one of
        the run's processes."""
        log = open(self.logs / f"{name}.log", "wb")  # noqa: SIM115 - closed in shutdown()
        self._log_files.append(log)
        host = self.inventory.host_of(nodes[0]) if self.inventory is not None else None
        python = host.python if host is not None and host.python else sys.executable
        spec_arg = ["--spec", "-"] if role is not None else []
        cmd = [*(host.prefix if host is not None else ()), python, "-u", "-m", module, *spec_arg, *extra]
        try:
            proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.PIPE, env=child_env(),
                                    pass_fds=pass_fds)
        except OSError as exc:
            raise FleetError(f"cannot start {name}{f' on {host.name}' if host else ''} ({shlex.join(cmd[:3])} ...): "
                             f"{exc.strerror}") from None
        self.procs[name] = proc
        if role is not None:
            self.roles[name] = (role, ident)
            self.placed[name] = host.name if host is not None else LAB_HOST
        with contextlib.suppress(BrokenPipeError):  # a process that died at once is reported by check_children
            for node in nodes:
                proc.stdin.write(process_input_line(self.spec, self.credentials.get(user_of(node))))  # type: ignore[union-attr]
            if keep_stdin:
                proc.stdin.flush()  # type: ignore[union-attr]
            else:
                proc.stdin.close()  # type: ignore[union-attr]

    def start_lab(self) -> None:
        self._spawn("lab", "lab", None, "lab_sim", [], [LAB])

    def start_agent_host(self) -> None:
        """Start the agent host of this machine's SCDMPC agents if they are forked (``lab.agent_start``), so that it
        builds their solvers while the lab comes up; :meth:`start_agents` lets it fork them."""
        if self._host_asked:
            return
        self._host_asked = True
        nodes = controller_nodes(self.spec.controller, self.spec.scenario.n)
        local = [n for n in nodes if n.is_agent and (self.inventory is None or self.inventory.host_of(n) is None)]
        if self.spec.cfg.lab.agent_start == "fork" and local and self.spec.controller == "scdmpc":
            self.subreaper = set_subreaper(True)  # False where impossible: then they are spawned
        if not self.subreaper:
            return
        # it builds, forks them once told to (``go`` on its stdin) and exits; the launcher, a child subreaper, adopts
        # the agents as they report themselves (:meth:`adopt`)
        read_fd, write_fd = os.pipe()
        try:
            self._spawn(AGENT_HOST, None, None, "agent.forkhost",
                        ["--ids", ",".join(str(n.vehicle) for n in local), "--logs", str(self.logs),
                         "--report-fd", str(write_fd), "--parent", str(os.getpid())], local, pass_fds=(write_fd,),
                        keep_stdin=True)
        except FleetError:
            os.close(read_fd)
            raise
        finally:
            os.close(write_fd)
        self.host_reports = HostReports(read_fd)
        self.forked = [f"agent-{n.vehicle}" for n in local]
        self.unadopted = set(self.forked)

    def start_agents(self) -> list[str]:
        """One process per controller node; returns their names (``agent-<i>`` or ``central``). The SCDMPC agents of
        this machine are forked from the agent host (:meth:`start_agent_host`), the others spawned one by one."""
        self.start_agent_host()
        host = self.procs.get(AGENT_HOST)
        if host is not None and host.stdin is not None:
            with contextlib.suppress(BrokenPipeError):  # a host that died is reported by check_children
                host.stdin.write(b"go\n")  # fork them once built: the router is up now
                host.stdin.close()
        forked = set(self.forked)
        names = []
        for node in controller_nodes(self.spec.controller, self.spec.scenario.n):
            name = "central" if node == CENTRAL else f"agent-{node.vehicle}"
            if name in forked:
                self.roles[name] = ("agent", node.vehicle)
                self.placed[name] = LAB_HOST
            elif node == CENTRAL:
                self._spawn(name, "central", "central", "agent", ["--central"], [node])
            else:
                self._spawn(name, "agent", node.vehicle, "agent", ["--id", str(node.vehicle)], [node])
            names.append(name)
        return names

    def adopt(self) -> None:
        """Take over every forked agent that has reported its process."""
        reports = self.host_reports
        while reports is not None and not reports.agents.empty():
            vehicle, pid = reports.agents.get()
            name = f"agent-{vehicle}"
            if name in self.unadopted:
                self.unadopted.discard(name)
                self.procs[name] = Adopted(pid)

    def check_children(self) -> None:
        """Report every child that exited; raise FleetError if the lab died before it was done."""
        for name, p in self.procs.items():
            code = p.poll()
            if code is None or name in self.reported_exits:
                continue
            self.reported_exits.add(name)
            if name == AGENT_HOST:  # it exits once it has forked the agents
                if code != 0:
                    raise FleetError(f"the agent host (it builds the solvers and forks the agents) exited with status "
                                     f"{code}; see {self.logs / (AGENT_HOST + '.log')}")
                continue
            if name == "lab":
                if code != 0:
                    raise FleetError(f"the lab process exited with status {code}; see {self.logs / 'lab.log'}")
                continue
            if code == 0 and "agents" in self.startup_s:
                continue  # an agent that stops by itself once up: the lab (its token) went at the end of the run
            msg = f"{name} (pid {p.pid}) exited with status {code} during the run; see {self.logs / (name + '.log')}"
            self.failures.append(msg)
            self.say(f"warning: {msg}")

    def wait_alive(self, session: Any, tokens: list[str], timeout_s: float, what: str, startup: bool = False) -> None:
        """Block until every liveliness token in ``tokens`` is present (or a child dies, or ``timeout_s`` passes).

        startup: the agents tell how many of their solvers they have built (their startup keys); each such report
        restarts the timeout, shows progress and tells the lab to keep waiting for the start, so a slow start-up
        that progresses is waited for and one that hangs is not."""
        missing = set(tokens)
        built: dict[str, tuple[int, int, int]] = {}  # reporter -> (solvers built, of, agents it builds for)
        shown = Progress(what, not self.quiet and startup, unit="solver")
        last_wait = [0.0]

        def progressed() -> float:
            """A start-up report came: show it, keep the lab waiting; the new deadline."""
            shown(*_startup_progress(built, len(tokens)))
            if time.monotonic() - last_wait[0] > 1.0:  # the lab gives up waiting for its start otherwise
                last_wait[0] = time.monotonic()
                session.put(self.keys.control(), b"wait")
            return time.monotonic() + timeout_s

        def on_token(sample: Any) -> None:
            with contextlib.suppress(queue.Full):
                self.events.put_nowait(("alive", str(sample.key_expr), str(sample.kind)))

        def on_startup(sample: Any) -> None:
            with contextlib.suppress(queue.Full):
                self.events.put_nowait(("startup", str(sample.key_expr), sample.payload.to_bytes()))

        subs = [session.liveliness().declare_subscriber(self.keys.all_alive(), on_token, history=True)]
        if startup:
            subs.append(session.declare_subscriber(self.keys.all_startup(), on_startup))
        try:
            deadline = time.monotonic() + timeout_s
            while missing or (startup and self.unadopted):
                self.check_children()
                self.adopt()
                reports = self.host_reports
                while startup and reports is not None and not reports.built.empty():
                    built[AGENT_HOST] = (*reports.built.get(), len(self.forked))
                    deadline = progressed()
                for name in list(self.procs):
                    if name in self.reported_exits and name not in ("lab", AGENT_HOST):
                        raise FleetError(f"{name} exited before it was up; see {self.logs / (name + '.log')}")
                if time.monotonic() > deadline:
                    raise FleetError(f"{what}: still waiting for {', '.join(sorted(missing))} after {timeout_s:.0f} s"
                                     f"{' without progress' if built else ''} (logs in {self.logs}; "
                                     f"--set lab.ready_timeout_s=S waits longer)")
                try:
                    kind, key, data = self.events.get(timeout=0.05)
                except queue.Empty:
                    continue
                if kind == "alive" and "PUT" in data:
                    missing.discard(key)
                elif kind == "startup" and (report := _startup_report(data)) is not None:
                    built[key] = (*report, 1)
                    deadline = progressed()
        finally:
            shown.close()
            for sub in subs:
                sub.undeclare()

    def shutdown(self) -> dict[str, int | None]:
        """Stop every process: SIGTERM, wait, SIGKILL. Returns exit statuses."""
        self._stop_agent_host()
        for name, p in self.procs.items():
            if p.poll() is None and name != "lab":
                with contextlib.suppress(ProcessLookupError):
                    p.send_signal(signal.SIGTERM)
        lab = self.procs.get("lab")
        deadline = time.monotonic() + GRACE_S
        for name, p in self.procs.items():
            if name == "lab":
                continue
            with contextlib.suppress(subprocess.TimeoutExpired):
                p.wait(timeout=max(deadline - time.monotonic(), 0.1))
        if lab is not None and lab.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                lab.send_signal(signal.SIGTERM)
            with contextlib.suppress(subprocess.TimeoutExpired):
                lab.wait(timeout=GRACE_S)
        for name, p in self.procs.items():
            if p.poll() is None:
                self.say(f"{name} (pid {p.pid}) did not stop; killing it")
                with contextlib.suppress(ProcessLookupError):
                    p.kill()
                p.wait()
        for f in self._log_files:
            f.close()
        if self.subreaper:
            self.subreaper = not set_subreaper(False)
        return {name: p.returncode for name, p in self.procs.items()}

    def _stop_agent_host(self) -> None:
        """Stop the agent host if it still builds (it has forked nobody then), or wait for it if it forks, and adopt
        every agent it forked, so that the rest of :meth:`shutdown` stops them too."""
        host = self.procs.get(AGENT_HOST)
        if host is None or self.host_reports is None:
            return
        if host.stdin is not None and not host.stdin.closed:
            with contextlib.suppress(BrokenPipeError):
                host.stdin.close()  # not told to fork: a host that has built exits
        if host.poll() is None:
            host.send_signal(signal.SIGTERM)  # blocked while it forks: then it finishes forking and exits
            with contextlib.suppress(subprocess.TimeoutExpired):
                host.wait(timeout=GRACE_S)
        if host.poll() is None:
            host.kill()
            host.wait()
        if self.unadopted and not self.host_reports.done(GRACE_S + 1.0):
            self.say(f"the agent host's agents did not all report: {', '.join(sorted(self.unadopted))}")
        self.adopt()

    def _say_alike_start(self) -> None:
        """Real time, committed variant: say if the agents on this machine start with their clusters led, as each of
        them decides (:meth:`common.runspec.RunSpec.crowded`; their logs say so too)."""
        spec = self.spec
        local = [n for n in controller_nodes(spec.controller, spec.scenario.n) if n.name not in spec.hosts]
        if spec.controller == "scdmpc" and spec.cfg.lab.clock == "realtime" and local and spec.crowded(local[0]):
            self.say(f"{len(local)} agents on this machine: their clusters are led, not solved by every member, for the "
                     f"first {spec.cfg.controller.committed_alike_holdoff_steps} steps "
                     f"(controller.committed_alike_agents_per_core, docs/controller.md item 3)")

    def run(self, timeout_s: float, progress: Progress, kills: list[tuple[int, int]], on_started: Any = None) -> None:
        """Bring the fleet up (lab, then agents, each waited for by liveliness), start it, watch it to the end."""
        spec, keys = self.spec, self.keys
        t0 = time.monotonic()
        self.start_lab()
        self.start_agent_host()  # builds the solvers while the lab comes up
        self.say(f"lab started (pid {self.procs['lab'].pid}), router {spec.endpoint}, run {spec.run_id}")
        with open_session(spec.operator_config()) as session:
            self.wait_alive(session, [keys.lab_alive()], spec.cfg.lab.ready_timeout_s, "lab")
            self.startup_s["lab"] = round(time.monotonic() - t0, 2)
            if self.foxglove_port is not None:
                self.start_live_view(session)
            names = self.start_agents()
            tokens = [keys.agent_alive(node) for node in controller_nodes(spec.controller, spec.scenario.n)]
            self.wait_alive(session, tokens, spec.cfg.lab.ready_timeout_s, "agents", startup=True)
            self.startup_s["agents"] = round(time.monotonic() - t0, 2)
            self.say(f"{len(names)} agent process(es) up after {self.startup_s['agents']:.1f} s; starting")
            self._say_alike_start()
            if on_started is not None:
                on_started(self)

            def on_progress(sample: Any) -> None:
                with contextlib.suppress(queue.Full, ValueError):
                    self.events.put_nowait(("progress", json.loads(sample.payload.to_bytes())))

            sub = session.declare_subscriber(keys.progress(), on_progress)
            reliable_put(session, keys.control(), b"start")
            try:
                self.watch(time.monotonic() + timeout_s, timeout_s, progress, kills)
            finally:
                sub.undeclare()
                if self.procs["lab"].poll() is None:
                    reliable_put(session, keys.control(), b"stop")
                if self.live is not None:
                    self.live.close()

    def start_live_view(self, session: Any) -> None:
        """The Foxglove live view (:mod:`deploy.foxglove.live`) on 127.0.0.1:``foxglove_port``."""
        from deploy.foxglove.live import LiveView

        try:
            self.live = LiveView(self.spec, self.foxglove_port).start(session)
        except RuntimeError as exc:  # the SDK's error for a port in use or not allowed
            raise FleetError(f"--foxglove: cannot serve on 127.0.0.1:{self.foxglove_port}: {exc}") from None
        self.say(f"live view: ws://127.0.0.1:{self.live.port} (Foxglove: Open connection, Foxglove WebSocket)")

    def watch(self, deadline: float, timeout_s: float, progress: Progress, kills: list[tuple[int, int]]) -> None:
        """Until the lab ends: check the children, sample memory, show progress, inject the kills."""
        lab = self.procs["lab"]
        next_sample = 0.0
        while lab.poll() is None:
            self.check_children()
            if time.monotonic() >= next_sample:
                self.sample_memory()
                next_sample = time.monotonic() + 5.0
            if time.monotonic() > deadline:
                raise FleetError(f"timeout: the run did not finish within {timeout_s:.0f} s")
            try:
                kind, info, *_ = self.events.get(timeout=0.1)
            except queue.Empty:
                continue
            report = _progress_report(info) if kind == "progress" else None
            if report is None:
                continue  # not the lab's progress report (anyone can put on the key): ignored
            done, total, lost = report
            self.last_step = done
            progress(done, total, f", lost: {', '.join(map(str, lost))}" if lost else "")
            for ident, step in kills:
                proc = self.procs[f"agent-{ident}"]
                if done >= step and proc.poll() is None:
                    self.say(f"fault injection: killing agent {ident} (pid {proc.pid}) at step {done}")
                    proc.kill()
        self.check_children()

    def sample_memory(self) -> None:
        """Resident memory [MB] of every running child: first, last, maximum, and a series (one point a minute:
        wall seconds since start, MB, steps the lab reported done)."""
        for name, p in self.procs.items():
            if p.poll() is not None:
                continue
            try:
                text = Path(f"/proc/{p.pid}/status").read_text()
            except OSError:
                continue
            for line in text.splitlines():
                if line.startswith("VmRSS:"):
                    mb = int(line.split()[1]) / 1024
                    rec = self.memory.setdefault(name, {"first_mb": mb, "last_mb": mb, "max_mb": mb, "series": []})
                    rec["last_mb"] = mb
                    rec["max_mb"] = max(rec["max_mb"], mb)
                    t = round(time.monotonic() - self.t0, 1)
                    if not rec["series"] or t - rec["series"][-1][0] >= 60.0:
                        rec["series"].append([t, round(mb, 2), self.last_step])

    def processes(self) -> list[dict[str, Any]]:
        return [{"role": role, "id": ident, "host": self.placed[name], "pid": self.procs[name].pid,
                 "exit_status": self.procs[name].returncode} for name, (role, ident) in self.roles.items()
                if name in self.procs]  # a forked agent that never reported itself has no process to show

    def hosts_lost(self, losses: list[dict[str, Any]]) -> list[dict[str, Any]]:
        """The hosts (of the inventory) all of whose agents the lab lost at once and never got back: the host's
        name and address, the step and simulated time of the first loss, the agents."""
        if self.inventory is None:
            return []
        out = []
        for host in self.inventory.hosts:
            names = {n.name for n in host.nodes}
            mine = [e for e in losses if e["node"] in names]
            final = {e["node"]: e for e in mine}  # each node's last event
            if names and set(final) == names and all(e["event"] == "lost" for e in final.values()):
                first = min((e for e in mine if e["event"] == "lost"), key=lambda e: e["step"])
                out.append({"host": host.name, "address": host.address, "step": first["step"],
                            "sim_time_s": first["sim_time_s"], "agents": sorted(names, key=lambda s: (len(s), s))})
        return out


def launch_overrides(args: argparse.Namespace) -> list[str]:
    """The config overrides of the launch-only options (clock, time scale)."""
    out = []
    if getattr(args, "clock", None):
        out.append(f"lab.clock={args.clock}")
    if getattr(args, "time_scale", None) is not None:
        out.append(f"lab.time_scale={args.time_scale}")
    if getattr(args, "network", None):
        out.append(f"lab.network={args.network}")
    return out


def parse_port(text: str) -> int:
    """A TCP port 0..65535 (0: any free port)."""
    try:
        port = int(text)
    except ValueError:
        port = -1
    if not 0 <= port <= 65535:
        raise argparse.ArgumentTypeError(f"expected a TCP port 0..65535, got {text!r}")
    return port


def parse_kill(text: str) -> tuple[int, int]:
    """``ID@STEP`` -> (agent id, step)."""
    try:
        ident, step = text.split("@", 1)
        return int(ident), int(step)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected AGENT_ID@STEP, e.g. 2@25, got {text!r}") from None


def _check_options(cfg: Config, scenario: Scenario, controller: str, kills: list[tuple[int, int]],
                   foxglove_port: int | None) -> None:
    """One-line errors for launch options that cannot work, before anything starts."""
    n_steps = int(round(cfg.sim.duration_s / cfg.controller.dt_s))
    eth = [cfg.network.eth, *(v for k, v in cfg.network.links.items() if k.startswith("eth"))]
    if cfg.lab.network == "direct" and any(s.delay_ms or s.jitter_ms or s.loss for s in eth):
        raise ConfigError("--network direct: the agents' messages go over the real network, which the lab does not "
                          "emulate; remove the network.eth settings (the WiFi ones still apply)")
    if cfg.lab.network == "direct" and cfg.lab.clock == "simulated" and cfg.sim.timing == "modelled":
        raise ConfigError("--network direct with sim.timing = modelled: the simulated time line runs in the lab's "
                          "fabric, and in direct mode the agents send to each other (set sim.timing = auto or ideal)")
    for ident, step in kills:
        if controller != "scdmpc" or not 0 <= ident < scenario.n:
            raise ConfigError(f"--kill-agent {ident}: expected an agent id 0..{scenario.n - 1} of an scdmpc fleet")
        if not 0 <= step < n_steps:
            raise ConfigError(f"--kill-agent {ident}@{step}: expected a step 0..{n_steps - 1} of this run")
    if foxglove_port is not None:
        from deploy.foxglove import sdk

        sdk()  # the optional extra is installed


def _new_run(cfg: Config, scenario: Scenario, controller: str, out: Path, overwrite: bool,
             inventory: Inventory | None) -> tuple[RunSpec, dict[str, Credential]]:
    """The run's folder, spec (the router on the inventory's lab address, or 127.0.0.1) and credentials."""
    address = inventory.lab_address if inventory is not None else "127.0.0.1"
    try:
        port = free_tcp_port(address)
        port = inventory.lab_port if inventory is not None and inventory.lab_port else port
    except OSError as exc:
        raise ConfigError(f"--hosts: the lab's address {address} is not one of this machine's ({exc.strerror}); "
                          f"run scdmpc launch on the lab host") from None
    claim_run_dir(out, overwrite)  # never read another run's lab summary, never mix two runs' files
    out.mkdir(parents=True, exist_ok=True)
    spec = RunSpec(run_id=f"run{secrets.token_hex(4)}", endpoint=endpoint(port, address), controller=controller,
                   cfg=cfg, scenario=scenario, out_dir=out.resolve(),
                   hosts=inventory.placement() if inventory is not None else {})
    credentials = make_credentials(out, controller_nodes(controller, scenario.n)) if cfg.lab.access_control else {}
    spec.write(out / "run_spec.json")
    return spec, credentials


def run_fleet(cfg: Config, scenario: Scenario, controller: str, out: Path, timeout_s: float | None = None,
              quiet: bool = False, kills: list[tuple[int, int]] | None = None,
              on_started: Any = None, foxglove_port: int | None = None, overwrite: bool = False,
              inventory: Inventory | None = None) -> dict[str, Any]:
    """Run a fleet to completion and return the summary (also written to out/summary.json).

    foxglove_port: serve the live view (:mod:`deploy.foxglove.live`) on this port (0: any free one).
    overwrite: replace the run ``out`` holds (default: refuse such a folder, :func:`common.runspec.claim_run_dir`).
    inventory: the hosts the agents run on (:mod:`deploy.fleet.hosts`); None: every process here, on 127.0.0.1.

    kills: fault injection, (agent id, step): SIGKILL that agent's process once the lab reports
    that step. on_started: called with the :class:`Fleet` once every process is up (tests).
    """
    _check_options(cfg, scenario, controller, kills or [], foxglove_port)
    spec, credentials = _new_run(cfg, scenario, controller, out, overwrite, inventory)
    if timeout_s is None:
        timeout_s = 120 + cfg.sim.duration_s * (cfg.lab.time_scale if cfg.lab.clock == "realtime" else 6.0)
    fleet = Fleet(spec, out, quiet, foxglove_port, credentials, inventory)
    progress = Progress("fleet", not quiet)
    interrupted = False
    error: str | None = None
    try:
        with sigterm_as_interrupt():  # a terminated launcher still stops its fleet
            fleet.run(timeout_s, progress, kills or [], on_started)
    except KeyboardInterrupt:
        interrupted = True
        error = "interrupted"
    except FleetError as exc:
        error = str(exc)
    finally:
        progress.close()
        statuses = fleet.shutdown()
    lab_summary_path = out / "lab_summary.json"
    if not lab_summary_path.exists():
        raise FleetError(error or f"the lab wrote no summary; see {out / 'logs' / 'lab.log'}")
    summary = json.loads(lab_summary_path.read_text())
    summary["processes"] = fleet.processes()
    summary["hosts_lost"] = fleet.hosts_lost(summary.get("agent_losses", []))
    summary["process_failures"] = fleet.failures
    summary["exit_statuses"] = statuses
    summary["memory_mb"] = fleet.memory
    summary["startup_s"] = fleet.startup_s
    if error:
        summary["error"] = error
    write_json_atomic(out / "summary.json", summary)
    if interrupted:
        raise KeyboardInterrupt
    if error:
        raise FleetError(error)
    return summary


def add_launch_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--clock", choices=("simulated", "realtime"), default=None,
                   help="simulated: the lab waits for every agent (default); realtime: wall-clock periods")
    p.add_argument("--time-scale", type=float, default=None, help="real time only: wall s per simulated s (default 1)")
    p.add_argument("--timeout", type=float, default=None, metavar="S", help="stop the run after this many wall seconds")
    p.add_argument("--foxglove", type=parse_port, nargs="?", const=DEFAULT_FOXGLOVE_PORT, default=None, metavar="PORT",
                   help=f"stream the live view to Foxglove on ws://127.0.0.1:PORT (default port {DEFAULT_FOXGLOVE_PORT}; "
                        "0: any free port); needs the optional extra foxglove")
    p.add_argument("--network", choices=("fabric", "direct"), default=None,
                   help="fabric: the lab relays the agents' messages over emulated Ethernet links (default); direct: "
                        "the agents send to each other through Zenoh, the lab records every message")
    p.add_argument("--hosts", type=Path, default=None, metavar="FILE",
                   help="run the agents on other hosts: a host inventory (TOML: the lab's address, and per host the "
                        "command prefix that starts a process there and its agents; docs/deploy.md)")
    p.add_argument("--kill-agent", dest="kills", type=parse_kill, action="append", default=[], metavar="ID@STEP",
                   help="fault injection: SIGKILL agent ID's process at step STEP (repeatable)")
