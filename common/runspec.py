"""The run specification the launcher writes and every process of a fleet reads (``run_spec.json``)."""

from __future__ import annotations

import json
import os
import re
import shutil
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

from common.access import OPERATOR, Credential, read_credential
from common.config import Config, build_config
from common.errors import ConfigError
from common.files import write_atomic
from common.keys import Keys
from common.nodes import Node, controller_nodes
from common.scenario import Scenario
from common.transport import session_config

_ENDPOINT = re.compile(r"^tcp/[A-Za-z0-9.\-\[\]:]+:(\d{1,5})$")


@dataclass(frozen=True)
class RunSpec:
    """run_id: key prefix; endpoint: the lab's Zenoh router (on the lab host's address); controller: scdmpc or
    cmpc; hosts: the host each controller process runs on, by node name (``"3"``, ``"central"``; empty: all on
    the lab's machine)."""

    run_id: str
    endpoint: str
    controller: str
    cfg: Config
    scenario: Scenario
    out_dir: Path
    hosts: dict[str, str] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return {"run_id": self.run_id, "endpoint": self.endpoint, "controller": self.controller,
                "config": self.cfg.to_dict(), "scenario": self.scenario.to_dict(), "out_dir": str(self.out_dir),
                "hosts": dict(self.hosts)}

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2)

    def write(self, path: Path) -> None:
        write_atomic(path, self.to_json() + "\n")

    @staticmethod
    def read(path: str | Path) -> RunSpec:
        try:
            d = json.loads(Path(path).read_text(encoding="utf-8"))
        except (OSError, ValueError) as exc:
            raise ConfigError(f"run spec {path}: {type(exc).__name__}: {exc}") from None
        return RunSpec.from_dict(d, f"run spec {path}")

    @staticmethod
    def from_dict(d: Any, where: str) -> RunSpec:
        try:
            hosts = d.get("hosts", {})
            if not isinstance(hosts, dict) or not all(isinstance(v, str) for v in hosts.values()):
                raise TypeError("hosts: expected an object of host names")
            spec = RunSpec(run_id=d["run_id"], endpoint=d["endpoint"], controller=d["controller"],
                           cfg=build_config(d["config"]), scenario=Scenario.from_dict(d["scenario"]),
                           out_dir=Path(d["out_dir"]), hosts={str(k): v for k, v in hosts.items()})
            Keys(spec.run_id)  # ValueError: not a valid run id
        except (ValueError, KeyError, TypeError, AttributeError) as exc:
            raise ConfigError(f"{where}: {type(exc).__name__}: {exc}") from None
        m = _ENDPOINT.match(str(spec.endpoint))
        if m is None or not 0 < int(m.group(1)) < 65536:
            raise ConfigError(f"{where}: endpoint {spec.endpoint!r}: expected tcp/HOST:PORT (port 1-65535)")
        if spec.controller not in ("scdmpc", "cmpc"):
            raise ConfigError(f"{where}: controller {spec.controller!r}: expected scdmpc or cmpc")
        return spec

    def colocated(self, node: Node) -> int:
        """How many controller processes of this run (``node`` included) run on ``node``'s host."""
        here = self.hosts.get(node.name)
        return sum(self.hosts.get(q.name) == here for q in controller_nodes(self.controller, self.scenario.n))

    def crowded(self, node: Node) -> bool:
        """Whether ``node``'s machine (this one: the caller runs there) runs more controller processes than
        ``controller.committed_alike_agents_per_core`` per core this process may use, times the time scale (a slower
        clock gives each step more wall time): there a real-time agent starts with its clusters led
        (:class:`agent.committed.AlikeGate`)."""
        cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
        return self.colocated(node) > self.cfg.controller.committed_alike_agents_per_core * cores * self.cfg.lab.time_scale

    def credential(self, user: str) -> Credential | None:
        """The credential of ``user`` from this run's folder, or None when the run has no access control."""
        return read_credential(self.out_dir, user) if self.cfg.lab.access_control else None

    def client_config(self, credential: Credential | None) -> Any:
        """The Zenoh config of a client of this run's router presenting ``credential``."""
        return session_config("client", connect=[self.endpoint], credential=credential, lease_s=self.cfg.lab.lease_s)

    def operator_config(self) -> Any:
        """The Zenoh config of a tool of the run's operator (the launcher, ``scdmpc netem``, benches, tests)."""
        return self.client_config(self.credential(OPERATOR))


def process_input(spec_arg: str, user: str, stdin: IO[str] | None = None) -> tuple[RunSpec, Credential | None]:
    """The run spec and credential of a fleet process: ``-`` reads ``{"spec": ..., "credential": ...}`` from
    standard input (how the launcher starts every process, on any host); a path reads ``run_spec.json`` and
    the credential of ``user`` beside it (a process started by hand)."""
    if spec_arg != "-":
        spec = RunSpec.read(spec_arg)
        return spec, spec.credential(user)
    stream = stdin if stdin is not None else sys.stdin
    try:
        d = json.loads(stream.readline())
        if not isinstance(d, dict):
            raise ValueError("not an object")
    except ValueError as exc:
        raise ConfigError(f"standard input: expected one JSON line with the run spec and credential ({exc})") from None
    spec = RunSpec.from_dict(d.get("spec"), "run spec on standard input")
    cred = d.get("credential")
    credential = Credential.from_dict(cred, "credential on standard input") if cred is not None else None
    if spec.cfg.lab.access_control and credential is None:
        raise ConfigError("standard input: the run has access control, but no credential was given")
    return spec, credential


def process_input_line(spec: RunSpec, credential: Credential | None) -> bytes:
    """What the launcher writes to a process's standard input (:func:`process_input`)."""
    return (json.dumps({"spec": spec.to_dict(), "credential": credential.to_dict() if credential else None}) + "\n").encode()


# the files that say a folder holds a run (of `scdmpc launch` or `scdmpc sim`), and what else a run writes
RUN_MARKERS = ("run_spec.json", "run.mcap", "summary.json", "lab_summary.json", "run.json")
RUN_FILES = (*RUN_MARKERS, "run.mcap.orig", "run.view.mcap", "run.view.layout.json")


def claim_run_dir(out: Path, overwrite: bool = False) -> None:
    """Make ``out`` this run's folder: refuse one that holds another run (saying which), or with ``overwrite``
    remove that run's files (and its process logs) first, so two runs' files never mix. Other files stay."""
    out = Path(out)
    found = [name for name in RUN_MARKERS if (out / name).exists()]
    if not found:
        return
    if not overwrite:
        what = ""
        try:
            what = f" (run {json.loads((out / 'run_spec.json').read_text())['run_id']})"
        except (OSError, ValueError, KeyError, TypeError):
            pass
        stamp = time.strftime("%Y-%m-%d %H:%M", time.localtime(max((out / n).stat().st_mtime for n in found)))
        raise ConfigError(f"--out {out} holds another run{what}: {', '.join(found)} of {stamp}; choose a new "
                          f"folder or pass --overwrite to replace that run")
    for name in RUN_FILES:
        (out / name).unlink(missing_ok=True)
    shutil.rmtree(out / "credentials", ignore_errors=True)
    logs = out / "logs"
    if logs.is_dir():
        for f in logs.glob("*.log"):
            f.unlink()
        if not any(logs.iterdir()):
            shutil.rmtree(logs)
