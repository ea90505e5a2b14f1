"""The one progress display: a line on stderr, redrawn on a terminal, every 10 % otherwise."""

from __future__ import annotations

import sys
import time


class Progress:
    """``progress(done, total, note="")`` after each unit of work; ``close()`` at the end."""

    def __init__(self, label: str, enabled: bool = True, unit: str = "step"):
        self.label, self.enabled, self.unit = label, enabled, unit
        self.tty = sys.stderr.isatty()
        self.t0 = time.monotonic()
        self.last_decile = -1

    def __call__(self, done: int, total: int, note: str = "") -> None:
        if not self.enabled:
            return
        elapsed = time.monotonic() - self.t0
        if self.tty:
            sys.stderr.write(f"\r{self.label}: {self.unit} {done}/{total}  {elapsed:5.1f} s{note}\x1b[K")  # erase the rest
            sys.stderr.flush()
        else:
            decile = int(10 * done / max(total, 1))
            if decile != self.last_decile:
                self.last_decile = decile
                sys.stderr.write(f"{self.label}: {self.unit} {done}/{total} ({elapsed:.1f} s){note}\n")

    def close(self) -> None:
        if self.enabled and self.tty:
            sys.stderr.write("\n")
