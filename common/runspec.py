"""The run specification the launcher writes and every process of a fleet reads (``run_spec.json``)."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

from common.config import Config, build_config
from common.errors import ConfigError
from common.files import write_atomic
from common.scenario import Scenario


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
            return RunSpec(run_id=d["run_id"], endpoint=d["endpoint"], controller=d["controller"],
                           cfg=build_config(d["config"]), scenario=Scenario.from_dict(d["scenario"]),
                           out_dir=Path(d["out_dir"]))
        except (OSError, ValueError, KeyError, TypeError) as exc:
            raise ConfigError(f"run spec {path}: {type(exc).__name__}: {exc}") from None
