"""The run specification the launcher writes and every process of a fleet reads (``run_spec.json``)."""

from __future__ import annotations

import json
import re
import shutil
import time
from dataclasses import dataclass
from pathlib import Path

from common.config import Config, build_config
from common.errors import ConfigError
from common.files import write_atomic
from common.keys import Keys
from common.scenario import Scenario

_ENDPOINT = re.compile(r"^tcp/[A-Za-z0-9.\-\[\]:]+:(\d{1,5})$")


@dataclass(frozen=True)
class RunSpec:
    """run_id: key prefix; endpoint: the lab's Zenoh router; controller: scdmpc or cmpc."""

    run_id: str
    endpoint: str
    controller: str
    cfg: Config
    scenario: Scenario
    out_dir: Path

    def to_json(self) -> str:
        return json.dumps({"run_id": self.run_id, "endpoint": self.endpoint, "controller": self.controller,
                           "config": self.cfg.to_dict(), "scenario": self.scenario.to_dict(),
                           "out_dir": str(self.out_dir)}, indent=2)

    def write(self, path: Path) -> None:
        write_atomic(path, self.to_json() + "\n")

    @staticmethod
    def read(path: str | Path) -> RunSpec:
        try:
            d = json.loads(Path(path).read_text(encoding="utf-8"))
            spec = RunSpec(run_id=d["run_id"], endpoint=d["endpoint"], controller=d["controller"],
                           cfg=build_config(d["config"]), scenario=Scenario.from_dict(d["scenario"]),
                           out_dir=Path(d["out_dir"]))
            Keys(spec.run_id)  # ValueError: not a valid run id
        except (OSError, ValueError, KeyError, TypeError) as exc:
            raise ConfigError(f"run spec {path}: {type(exc).__name__}: {exc}") from None
        m = _ENDPOINT.match(str(spec.endpoint))
        if m is None or not 0 < int(m.group(1)) < 65536:
            raise ConfigError(f"run spec {path}: endpoint {spec.endpoint!r}: expected tcp/HOST:PORT (port 1-65535)")
        if spec.controller not in ("scdmpc", "cmpc"):
            raise ConfigError(f"run spec {path}: controller {spec.controller!r}: expected scdmpc or cmpc")
        return spec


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
    logs = out / "logs"
    if logs.is_dir():
        for f in logs.glob("*.log"):
            f.unlink()
        if not any(logs.iterdir()):
            shutil.rmtree(logs)
