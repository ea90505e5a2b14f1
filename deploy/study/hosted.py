"""The experiment's side of the run host (:mod:`deploy.study.runhost`): it starts the host with the experiment's
config, hands it runs and follows their exits; each forked run looks like a child process to the experiment
(:class:`HostedRun`: a pid that leads its process group, ``poll``, ``wait``)."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

from common.errors import ScdmpcError

STOP_WAIT_S = 15.0  # how long the host waits for its runs to end on a stop before it kills them


class RunHost:
    """The run host as ``scdmpc experiment`` sees it: started with the experiment's config, given runs, followed."""

    def __init__(self, runs_dir: Path, vehicles: int, config: str | None, overrides: list[str], env: dict[str, str],
                 cwd: Path, log_path: Path):
        cmd = [sys.executable, "-m", "deploy.study.runhost", "--runs", str(runs_dir), "--vehicles", str(vehicles)]
        cmd += ["--config", config] if config else []
        for o in overrides:
            cmd += ["--set", o]
        self.log = open(log_path, "ab")  # noqa: SIM115 - closed in close()
        self.proc = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=self.log, env=env,
                                     cwd=str(cwd), start_new_session=True, text=True, bufsize=1)
        self.lock = threading.Condition()
        self.built, self.ready, self.dead = (0, 0), False, False
        self.pids: dict[str, int] = {}
        self.exits: dict[str, int] = {}
        threading.Thread(target=self._read, name="run host reports", daemon=True).start()

    def _read(self) -> None:
        for line in self.proc.stdout:  # type: ignore[union-attr]
            try:
                msg = json.loads(line)
            except ValueError:
                continue
            with self.lock:
                if "built" in msg:
                    self.built = (int(msg["built"]), int(msg["of"]))
                elif "ready" in msg:
                    self.ready = True
                elif "started" in msg:
                    self.pids[msg["started"]] = int(msg["pid"])
                elif "exit" in msg:
                    self.exits[msg["exit"]] = int(msg["code"])
                self.lock.notify_all()
        with self.lock:
            self.dead = True
            self.lock.notify_all()

    def wait_ready(self, progress: Any) -> bool:
        """Until the host has built its solvers (``progress(done, total)`` meanwhile); False if it failed."""
        with self.lock:
            while not self.ready and not self.dead:
                self.lock.wait(0.2)
                if self.built[1]:
                    progress(*self.built)
            return self.ready and not self.dead

    def start(self, run_id: str, argv: list[str], log: Path) -> HostedRun:
        """Fork run ``run_id`` (``scdmpc ARGV``, its output to ``log``); raise ScdmpcError if the host is gone."""
        try:
            self.proc.stdin.write(json.dumps({"run": run_id, "argv": argv, "log": str(log)}) + "\n")  # type: ignore[union-attr]
            self.proc.stdin.flush()  # type: ignore[union-attr]
        except (BrokenPipeError, ValueError):
            pass  # the host is gone: reported below
        with self.lock:
            while run_id not in self.pids and not self.dead:
                self.lock.wait(0.1)
            if run_id not in self.pids:
                raise ScdmpcError("the run host is gone")
            return HostedRun(self, run_id, self.pids[run_id])

    def close(self) -> None:
        """End the host (its runs are stopped already, or it stops them) and wait for it."""
        with contextlib.suppress(OSError, ValueError):
            if self.ready:
                self.proc.stdin.close()  # type: ignore[union-attr]
            else:  # still building: nothing of its own to stop
                os.killpg(self.proc.pid, signal.SIGTERM)
        try:
            self.proc.wait(timeout=STOP_WAIT_S + 5)
        except subprocess.TimeoutExpired:
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.killpg(self.proc.pid, signal.SIGKILL)
            self.proc.wait()
        self.log.close()


class HostedRun:
    """A run forked by the host, as the experiment sees a child process: its pid (a group leader), poll, wait."""

    def __init__(self, host: RunHost, run_id: str, pid: int):
        self.host, self.run_id, self.pid = host, run_id, pid

    def poll(self) -> int | None:
        with self.host.lock:
            if self.run_id in self.host.exits:
                return self.host.exits[self.run_id]
            if not self.host.dead:
                return None
        with contextlib.suppress(ProcessLookupError, PermissionError):  # the host died under it: no one waits for it
            os.killpg(self.pid, signal.SIGKILL)
        return -1

    def wait(self, timeout: float | None = None) -> int:
        deadline = None if timeout is None else time.monotonic() + timeout
        while (code := self.poll()) is None:
            if deadline is not None and time.monotonic() > deadline:
                raise subprocess.TimeoutExpired(f"run {self.run_id}", timeout or 0)
            time.sleep(0.05)
        return code
