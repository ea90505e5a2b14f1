"""``scdmpc netem --run DIR TARGET``: change (or show) a running fleet's emulated links.

The request goes to the lab's netem queryable (:mod:`lab_sim.netem`) of the run in ``DIR``; the
change is recorded in the run's MCAP log.
"""

from __future__ import annotations

import argparse
import json
import sys
from typing import Any

from common.errors import ConfigError
from common.keys import Keys
from common.runspec import RunSpec
from common.transport import open_session


def cmd_netem(args: argparse.Namespace) -> int:
    spec = RunSpec.read(args.run / "run_spec.json")
    keys = Keys(spec.run_id)
    if args.target == "show":
        request: dict[str, Any] = {"target": "show"}
    else:
        request = {"target": args.target}
        for name in ("delay_ms", "jitter_ms", "loss"):
            value = getattr(args, name)
            if value is not None:
                request[name] = value
        if len(request) == 1:
            raise ConfigError("netem: give at least one of --delay, --jitter, --loss")
    with open_session(spec.operator_config()) as session:
        replies = list(session.get(keys.netem(), payload=json.dumps(request).encode(), timeout=5.0))
    answers = [json.loads(r.ok.payload.to_bytes()) for r in replies if r.ok is not None]
    if not answers:
        print(f"scdmpc netem: error: no lab answered on {spec.endpoint} (is the run {spec.run_id} still going?)",
              file=sys.stderr)
        return 1
    answer = answers[0]
    if not answer.get("ok"):
        print(f"scdmpc netem: error: {answer.get('error')}", file=sys.stderr)
        return 2
    print(json.dumps({k: v for k, v in answer.items() if k != "ok"}, indent=2))
    return 0
