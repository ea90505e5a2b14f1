"""The agent host's input checks (its forking runs in tests/deploy/test_fleet.py)."""

from __future__ import annotations

import io

import pytest

from agent.forkhost import main, parse_ids, read_inputs
from common.config import build_config
from common.errors import ConfigError
from common.runspec import RunSpec, process_input_line
from common.scenario import formation


def test_ids_are_distinct_vehicle_ids_or_a_one_line_error():
    assert parse_ids("0,3,1") == [0, 3, 1]
    for bad in ("", "a", "1,,2", "-1", "2,2"):
        with pytest.raises(ConfigError, match="--ids"):
            parse_ids(bad)


def _spec(controller: str = "scdmpc", run: str = "r1", n: int = 3) -> RunSpec:
    cfg = build_config({}, ["lab.access_control=false"])
    return RunSpec(run, "tcp/127.0.0.1:7447", controller, cfg, formation(n, 1, cfg), "/tmp")


def test_the_inputs_are_one_line_per_agent_of_one_scdmpc_run():
    ok = read_inputs([0, 2], io.StringIO((process_input_line(_spec(), None) * 2).decode()))
    assert [spec.run_id for spec, _ in ok] == ["r1", "r1"]
    cases = {"of one run": process_input_line(_spec(), None) + process_input_line(_spec(run="r2"), None),
             "SCDMPC agents only": process_input_line(_spec("cmpc"), None) * 2,
             "one JSON line": process_input_line(_spec(), None)}  # the second line is missing
    for what, text in cases.items():
        with pytest.raises(ConfigError, match=what):
            read_inputs([0, 1], io.StringIO(text.decode()))
    with pytest.raises(ConfigError, match=r"expected ids 0..2"):
        read_inputs([3], io.StringIO(process_input_line(_spec(), None).decode()))


def test_bad_arguments_end_the_host_with_status_2_and_one_line(capsys):
    assert main(["--ids", "x", "--logs", "/tmp", "--report-fd", "99", "--parent", "1"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("agent host: error: --ids")
