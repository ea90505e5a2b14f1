"""The launcher's side of the agent host (:mod:`agent.forkhost`): adopting the agents it forks.

The launcher makes itself a *child subreaper* (Linux ``prctl(PR_SET_CHILD_SUBREAPER)``) before it starts the
host; when the host exits after forking, its children become the launcher's, and :class:`Adopted` handles
them like :class:`subprocess.Popen` handles (status, signals, wait). :class:`HostReports` reads the host's
report lines (``built D T``, ``agent I PID``) in a thread of its own.
"""

from __future__ import annotations

import contextlib
import ctypes
import os
import queue
import signal
import subprocess
import sys
import threading
import time

PR_SET_CHILD_SUBREAPER = 36


def set_subreaper(on: bool) -> bool:
    """Make this process adopt its orphaned descendants (or stop doing so); False where that is not possible."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        return bool(libc.prctl(PR_SET_CHILD_SUBREAPER, 1 if on else 0, 0, 0, 0) == 0)
    except (OSError, AttributeError):
        return False


class Adopted:
    """A :class:`subprocess.Popen`-like handle on a child this process adopted (it did not start it)."""

    def __init__(self, pid: int):
        self.pid = pid
        self.returncode: int | None = None

    def poll(self) -> int | None:
        if self.returncode is None:
            try:
                pid, status = os.waitpid(self.pid, os.WNOHANG)
            except ChildProcessError:  # reaped elsewhere: its status is lost
                self.returncode = -1
            else:
                if pid:
                    self.returncode = os.waitstatus_to_exitcode(status)
        return self.returncode

    def wait(self, timeout: float | None = None) -> int:
        deadline = None if timeout is None else time.monotonic() + timeout
        while self.poll() is None:
            if deadline is not None and time.monotonic() > deadline:
                raise subprocess.TimeoutExpired(f"pid {self.pid}", timeout or 0.0)
            time.sleep(0.01)
        return self.returncode  # type: ignore[return-value]

    def send_signal(self, sig: int) -> None:
        if self.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.kill(self.pid, sig)

    def kill(self) -> None:
        self.send_signal(signal.SIGKILL)


class HostReports:
    """The agent host's report lines, parsed in a thread: ``built`` as (done, total), ``agents`` as
    vehicle -> pid (thread-safe queues; malformed lines are ignored)."""

    def __init__(self, fd: int):
        self.built: queue.SimpleQueue[tuple[int, int]] = queue.SimpleQueue()
        self.agents: queue.SimpleQueue[tuple[int, int]] = queue.SimpleQueue()
        self._thread = threading.Thread(target=self._read, args=(fd,), name="agent-host-reports", daemon=True)
        self._thread.start()

    def _read(self, fd: int) -> None:
        with os.fdopen(fd, "r", encoding="utf-8", errors="replace") as stream:
            for line in stream:
                parts = line.split()
                if len(parts) == 3 and parts[1].isdigit() and parts[2].isdigit():
                    target = self.built if parts[0] == "built" else self.agents if parts[0] == "agent" else None
                    if target is not None:
                        target.put((int(parts[1]), int(parts[2])))

    def done(self, timeout_s: float) -> bool:
        """Wait until every writer closed the pipe (the host and every agent that reported); True if so."""
        self._thread.join(timeout_s)
        return not self._thread.is_alive()
