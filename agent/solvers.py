"""Compiled NLP solvers with a cache: an OCP's casadi functions compiled once per machine, loaded in a blink.

casadi's ``nlpsol`` option ``jit`` compiles the NLP's functions (objective, constraints, their
derivatives) with a C compiler; compiled, one solve of this project's OCPs takes 8-22 % less time,
with the same iterates (``scdmpc bench solvers``, docs/controller.md). Compiling takes tens of seconds per solver, so a compiled solver is kept in a cache
directory: ``KEY.casadi`` (the serialized solver) links to its binary ``lib/KEY/*.so``
(``jit_serialize = "link"``), which loading maps in place (milliseconds, no compiler needed,
nothing unpacked).

A solver's cache key is the SHA-256 of everything that makes it what it is: the casadi version,
the NLP itself (its serialized expression graph: every dimension and every setting that enters the
problem), the solver plugin and its options, the compiler, its version and flags, and the CPU. Any
change gives a new key; nothing is ever looked up by name. Computing it needs the problem's
expressions, which take seconds to build for an agent's solvers, so each problem also has a cheap
name (:func:`problem_descriptor`: its construction inputs and the code that builds it):
``DESCRIPTOR.key`` holds the exact key and ``DESCRIPTOR.npz`` the problem's bounds, and a process
that finds both loads the solver without building anything. They are written when a solver comes
from the cache or the compiler; a stale descriptor costs one exact lookup, never a compilation.

:class:`SolverSource` is what the OCPs ask for a solver (``controller.compiled_solvers``):

* ``off``: interpreted, as casadi builds it by default;
* ``cached`` (the default): compiled if the cache holds it, interpreted otherwise (nothing is
  compiled on the way: a fleet never stalls on a compiler);
* ``build``: compiled, compiling (and caching) a missing one first; what ``scdmpc build-solvers``
  uses, and ``launch`` / ``sim`` compile a fleet's missing solvers in parallel before they start.
  Without a compiler: interpreted, with one notice.

Writers lock the key (``fcntl.flock``), so processes that want the same solver build it once; a
cache file that does not load is removed and rebuilt (``build``) or skipped (``cached``).
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import io
import json
import os
import platform
import shutil
import subprocess
import sys
import time
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np

from common.errors import ConfigError
from common.files import write_atomic

MODES = ("off", "cached", "build")
COMPILER = "gcc"


def default_cache_dir() -> Path:
    """``$XDG_CACHE_HOME/scdmpc/solvers`` (``~/.cache/scdmpc/solvers``)."""
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "scdmpc" / "solvers"


@lru_cache(maxsize=1)
def compiler_id() -> str | None:
    """The C compiler casadi's jit calls, with its version line; None if there is none."""
    path = shutil.which(COMPILER)
    if path is None:
        return None
    try:
        out = subprocess.run([path, "--version"], capture_output=True, text=True, timeout=10, check=False).stdout
    except (OSError, subprocess.SubprocessError):
        return None
    return f"{path} {out.splitlines()[0] if out else '?'}"


@lru_cache(maxsize=1)
def cpu_id() -> str:
    model = ""
    with contextlib.suppress(OSError):
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    return f"{platform.machine()} {model}"


def solver_key(plugin: str, nlp: dict[str, Any], opts: dict[str, Any], flags: tuple[str, ...]) -> str:
    """The cache key of the solver ``nlpsol(_, plugin, nlp, opts)`` compiled with ``flags``."""
    h = hashlib.sha256()
    graph = ca.Function("nlp", [nlp["x"], nlp["p"]], [nlp["f"], nlp["g"]])
    for part in (ca.__version__, plugin, repr(sorted(opts.items())), repr(flags), compiler_id() or "", cpu_id()):
        h.update(part.encode())
        h.update(b"\0")
    h.update(graph.serialize().encode())
    return h.hexdigest()[:32]


def problem_descriptor(parts: dict[str, Any], flags: tuple[str, ...]) -> str:
    """A cheap name for a problem (its construction inputs, the casadi version, the code that builds it, the
    compiler and the CPU), mapped to its exact key by a ``.key`` file when its solver is compiled: whether the
    cache holds a fleet's solvers is then known without building their expressions (seconds at 8 vehicles).
    A changed input only costs one exact lookup, never a compilation."""
    h = hashlib.sha256(json.dumps(parts, sort_keys=True, default=str).encode())
    for part in (ca.__version__, repr(flags), compiler_id() or "", cpu_id(), _code_hash()):
        h.update(part.encode())
    return h.hexdigest()[:32]


@lru_cache(maxsize=1)
def _code_hash() -> str:
    """The code that builds the problems: any edit makes new descriptors."""
    here = Path(__file__).parent
    files = [here / "ocp.py", here / "solvers.py", here.parent / "common" / "model.py"]
    return hashlib.sha256(b"".join(f.read_bytes() for f in files)).hexdigest()


@dataclass
class SolverSource:
    """Where the OCPs get their solvers: interpreted, or compiled from / into the cache (see the module)."""

    mode: str = "cached"
    cache_dir: Path = field(default_factory=default_cache_dir)
    flags: tuple[str, ...] = ("-O2",)
    loaded: int = 0  # solvers loaded compiled from the cache
    built: int = 0  # solvers compiled now
    interpreted: int = 0  # solvers built interpreted (mode off, not cached, or no compiler)
    last_cached: str | None = None  # the key of the last solver asked for, if it came compiled (cache or compiler)
    _pruned: bool = False
    build_s: float = 0.0  # seconds spent compiling
    notices: list[str] = field(default_factory=list)

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ConfigError(f"controller.compiled_solvers: expected one of {', '.join(MODES)}, got {self.mode!r}")
        self.cache_dir = Path(self.cache_dir)

    @staticmethod
    def from_config(cc: Any) -> SolverSource:
        """From the ``[controller]`` settings ``compiled_solvers``, ``solver_cache_dir``, ``solver_jit_flags``."""
        return SolverSource(cc.compiled_solvers, Path(cc.solver_cache_dir) if cc.solver_cache_dir else default_cache_dir(),
                            tuple(cc.solver_jit_flags.split()))

    def path(self, key: str) -> Path:
        return self.cache_dir / f"{key}.casadi"

    def remember(self, descriptor: str, arrays: dict[str, np.ndarray]) -> None:
        """Name the solver just loaded from the cache or compiled by its problem's descriptor, with the arrays the
        OCP needs besides it (its bounds): a later process gets both by :meth:`by_descriptor` without building
        the problem's expressions. The ``.key`` file is written last: it is what makes the entry exist."""
        if self.last_cached is None:
            return
        try:
            buf = io.BytesIO()
            np.savez(buf, **arrays)
            write_atomic(self.cache_dir / f"{descriptor}.npz", buf.getvalue())
            write_atomic(self.cache_dir / f"{descriptor}.key", self.last_cached)
        except OSError:
            pass  # a read-only cache: the exact lookup still works, only slower

    def _entry(self, descriptor: str) -> tuple[str, Path] | None:
        try:
            key = (self.cache_dir / f"{descriptor}.key").read_text().strip()
        except OSError:
            return None
        npz = self.cache_dir / f"{descriptor}.npz"
        return (key, npz) if self.path(key).is_file() and npz.is_file() else None

    def holds(self, descriptor: str) -> bool:
        """Whether the cache holds the compiled solver of the problem named ``descriptor`` (no expressions built)."""
        return self._entry(descriptor) is not None

    def by_descriptor(self, descriptor: str) -> tuple[ca.Function, dict[str, np.ndarray]] | None:
        """The compiled solver and the arrays of the problem named ``descriptor``, or None (mode off, not there,
        or it does not load: then the caller builds the problem)."""
        entry = self._entry(descriptor) if self.mode != "off" else None
        if entry is None:
            return None
        try:
            with np.load(entry[1]) as z:
                arrays = {k: z[k] for k in z.files}
        except (OSError, ValueError):
            return None
        solver = self._load(self.path(entry[0]))
        return None if solver is None else (solver, arrays)

    def nlpsol(self, name: str, plugin: str, nlp: dict[str, Any], opts: dict[str, Any]) -> ca.Function:
        """The solver ``ca.nlpsol(name, plugin, nlp, opts)``, compiled where the mode and the cache allow."""
        if self.mode == "off":
            return self._interpreted(name, plugin, nlp, opts)
        self.last_cached = None
        key = solver_key(plugin, nlp, opts, self.flags)
        path = self.path(key)
        solver = self._load(path)
        if solver is not None:
            self.last_cached = key
            return solver
        if self.mode == "cached":
            return self._interpreted(name, plugin, nlp, opts)
        if compiler_id() is None:
            self._notice(f"no C compiler ({COMPILER}) found: solvers run interpreted (slower, same results)")
            return self._interpreted(name, plugin, nlp, opts)
        try:
            self.cache_dir.mkdir(parents=True, exist_ok=True)
            with open(path.with_suffix(".lock"), "w") as lock:
                fcntl.flock(lock, fcntl.LOCK_EX)  # another process may be building it: wait, then load its file
                solver = self._load(path)
                if solver is None:
                    solver = self._compile(name, plugin, nlp, opts, path)
            self.last_cached = key
        except OSError as e:
            self._notice(f"cannot write the solver cache {self.cache_dir} ({e.strerror or e}): solvers run interpreted")
            return self._interpreted(name, plugin, nlp, opts)
        return solver

    def _interpreted(self, name: str, plugin: str, nlp: dict[str, Any], opts: dict[str, Any]) -> ca.Function:
        self.interpreted += 1
        return ca.nlpsol(name, plugin, nlp, opts)

    def _load(self, path: Path) -> ca.Function | None:
        if not path.is_file():
            return None
        self._prune()
        try:
            solver = ca.Function.load(str(path))
        except RuntimeError as e:  # truncated or from another build: rebuilt (build) or left alone (cached)
            self._notice(f"compiled solver {path} does not load ({str(e).splitlines()[0][:120]}); ignoring it")
            if self.mode == "build":
                with contextlib.suppress(OSError):
                    path.unlink()
            return None
        self.loaded += 1
        return solver

    def _prune(self) -> None:
        """Remove the empty source files casadi creates in a binary's folder on every load (once per process, those
        older than a minute)."""
        if self._pruned:
            return
        self._pruned = True
        now = time.time()
        for f in (self.cache_dir / "lib").glob("*/jit_tmp*.c"):
            with contextlib.suppress(OSError):
                if f.stat().st_size == 0 and now - f.stat().st_mtime > 60:
                    f.unlink()

    def _compile(self, name: str, plugin: str, nlp: dict[str, Any], opts: dict[str, Any], path: Path) -> ca.Function:
        """Compile (the caller holds the key's lock): the binary goes to ``lib/KEY/`` and stays there (the solver
        file links to it: loading maps it in place, nothing is unpacked); the solver file is written last, so
        it exists only for a complete build."""
        t0 = time.perf_counter()
        lib = self.cache_dir / "lib" / path.stem
        shutil.rmtree(lib, ignore_errors=True)  # what a build that died left
        lib.mkdir(parents=True)
        jit = {"jit": True, "compiler": "shell", "jit_serialize": "link", "jit_cleanup": False,
               "jit_options": {"flags": list(self.flags), "verbose": False, "compiler": COMPILER, "cleanup": False,
                               "directory": str(lib) + os.sep}}
        saved = lib / "solver.casadi"
        with contextlib.chdir(lib):  # casadi 3.8 writes the generated source to the working directory
            solver = ca.nlpsol(name, plugin, nlp, {**opts, **jit})
        solver.save(str(saved))
        for f in lib.iterdir():
            if f.suffix in (".c", ".o"):
                f.unlink()
        write_atomic(path, saved.read_bytes())  # whole or not at all: another process may load it now
        saved.unlink()
        self.built += 1
        self.build_s += time.perf_counter() - t0
        loaded = self._load(path)  # what every later process gets: the file, checked now
        if loaded is None:
            raise RuntimeError(f"compiled solver {path} was written but does not load")
        self.loaded -= 1
        return loaded

    def _notice(self, text: str) -> None:
        if text not in self.notices:
            self.notices.append(text)
            print(f"solvers: {text}", file=sys.stderr)

    def summary(self) -> str:
        return (f"{self.loaded} compiled from {self.cache_dir}, {self.built} compiled now ({self.build_s:.0f} s), "
                f"{self.interpreted} interpreted")
