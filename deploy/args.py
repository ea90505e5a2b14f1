"""Argument types shared by the subcommands (each error is one line saying what was expected), and how a
subcommand is stopped."""

from __future__ import annotations

import argparse
import contextlib
import signal
import threading
from collections.abc import Iterator
from typing import Any, NoReturn

EXIT_OK, EXIT_NOT_REACHED, EXIT_BAD_INPUT = 0, 1, 2


class OneLineParser(argparse.ArgumentParser):
    """argparse that reports a usage error as one line: ``scdmpc <cmd>: error: ...``."""

    def error(self, message: str) -> NoReturn:
        self.exit(EXIT_BAD_INPUT, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def _raise_interrupt(*_: Any) -> None:
    raise KeyboardInterrupt


@contextlib.contextmanager
def sigterm_as_interrupt() -> Iterator[None]:
    """Within it, SIGTERM raises KeyboardInterrupt as Ctrl-C does (in the main thread; elsewhere nothing changes), so
    that a terminated command stops its processes and writes what it has, as an interrupted one does; the previous
    handler is restored on exit."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    old = signal.signal(signal.SIGTERM, _raise_interrupt)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, old)


@contextlib.contextmanager
def interrupts_held() -> Iterator[None]:
    """Within it, Ctrl-C and SIGTERM wait: one that comes is raised as KeyboardInterrupt on exit (main thread only), so
    that a step such as starting a child process and registering it is not cut in half (a child started but not yet
    registered would be left behind by the cleanup). Unlike a blocked signal mask, nothing is inherited by a child."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    came: list[int] = []
    stops = (signal.SIGINT, signal.SIGTERM)
    old = {s: signal.signal(s, lambda signum, _frame: came.append(signum)) for s in stops}
    try:
        yield
    finally:
        for s, handler in old.items():
            signal.signal(s, handler)
    if came:
        raise KeyboardInterrupt


def positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {value}")
    return value


def seed_number(text: str) -> int:
    """A random seed: a non-negative integer (numpy's generators take no negative one)."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a non-negative integer, got {text!r}") from None
    if value < 0:
        raise argparse.ArgumentTypeError(f"expected a non-negative integer, got {value}")
    return value


def seconds(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a duration in seconds, got {text!r}") from None
    if not value > 0 or value != value or value == float("inf"):
        raise argparse.ArgumentTypeError(f"expected a positive finite duration in seconds, got {text!r}")
    return value


def int_list(text: str) -> list[int]:
    out = []
    for part in text.split(","):
        part = part.strip()
        if "-" in part:
            lo, hi = part.split("-", 1)
            out += list(range(positive_int(lo), positive_int(hi) + 1))
        elif part:
            out.append(positive_int(part))
    if not out:
        raise argparse.ArgumentTypeError(f"expected a list like 2,4,8 or 1-5, got {text!r}")
    return out
