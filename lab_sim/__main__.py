"""``python -m lab_sim --spec run_spec.json``: the lab simulator process of a fleet run (argument parsing only)."""

import argparse
import contextlib
import os
import signal
import sys
from typing import Any

from common.access import user_of
from common.errors import ConfigError, ScdmpcError
from common.files import write_json_atomic
from common.nodes import LAB
from common.runspec import process_input
from lab_sim.process import LabProcess


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m lab_sim", description="The lab simulator process of a fleet run.")
    p.add_argument("--spec", required=True, help="run_spec.json written by scdmpc launch, or - to read the spec and "
                                                 "the lab's credential from standard input (how the launcher starts it)")
    args = p.parse_args(argv)
    try:
        spec, credential = process_input(args.spec, user_of(LAB))
    except ConfigError as exc:
        print(f"lab_sim: error: {exc}", file=sys.stderr)
        return 2
    lab = LabProcess(spec, spec.endpoint, credential)
    # The lab emulates the network and the vehicles: it must not be starved by the agents'
    # computation, or its deliveries come late (measured: +1 ms median on a loaded 2-core machine).
    # Raising the priority needs privileges; without them the lab runs at normal priority.
    with contextlib.suppress(OSError):
        os.nice(-10)

    def on_signal(signum: int, _frame: Any) -> None:
        lab.request_stop(f"signal {signal.Signals(signum).name}")

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    try:
        summary = lab.run()
    except ScdmpcError as exc:  # the router could not be opened
        print(f"lab_sim: error: {exc}", file=sys.stderr)
        return 2
    write_json_atomic(spec.out_dir / "lab_summary.json", summary)
    lab.say(f"done: {summary['steps']} steps in {lab.stepping_s:.2f} s, reached {summary['reached_formation']}")
    return 0


sys.exit(main())
