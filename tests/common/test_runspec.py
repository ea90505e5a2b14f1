"""A fleet process's run spec and credential: on standard input (the launcher) or beside the spec (by hand)."""

import io
import json

import pytest

from common.access import make_credentials
from common.config import build_config
from common.errors import ConfigError
from common.nodes import controller_nodes
from common.runspec import RunSpec, process_input, process_input_line
from common.scenario import formation


def _spec(tmp_path, overrides=()):
    cfg = build_config({}, list(overrides))
    return RunSpec("r1", "tcp/10.0.0.1:7447", "scdmpc", cfg, formation(2, 1, cfg), tmp_path, hosts={"1": "node1"})


def test_the_launchers_line_gives_the_spec_and_credential(tmp_path):
    spec = _spec(tmp_path)
    cred = make_credentials(tmp_path, controller_nodes("scdmpc", 2))["agent-1"]
    got, got_cred = process_input("-", "agent-1", io.StringIO(process_input_line(spec, cred).decode()))
    assert got == spec and got_cred == cred and got.hosts == {"1": "node1"}


def test_a_spec_file_reads_the_credential_beside_it(tmp_path):
    spec = _spec(tmp_path)
    creds = make_credentials(tmp_path, controller_nodes("scdmpc", 2))
    spec.write(tmp_path / "run_spec.json")
    assert process_input(str(tmp_path / "run_spec.json"), "agent-0") == (spec, creds["agent-0"])
    (tmp_path / "credentials" / "agent-0.json").unlink()
    with pytest.raises(ConfigError, match="agent-0.json"):
        process_input(str(tmp_path / "run_spec.json"), "agent-0")


@pytest.mark.parametrize("line, why", [
    ("", "expected one JSON line"),
    ("[1, 2]", "expected one JSON line"),
    ('{"spec": 3}', "run spec on standard input"),
    ("{not json", "expected one JSON line"),
])
def test_a_bad_line_is_one_line_error(line, why):
    with pytest.raises(ConfigError, match=why):
        process_input("-", "agent-0", io.StringIO(line + "\n"))


def test_access_control_needs_a_credential(tmp_path):
    line = json.dumps({"spec": _spec(tmp_path).to_dict(), "credential": None})
    with pytest.raises(ConfigError, match="no credential"):
        process_input("-", "agent-0", io.StringIO(line))
    off = json.dumps({"spec": _spec(tmp_path, ["lab.access_control=false"]).to_dict(), "credential": None})
    assert process_input("-", "agent-0", io.StringIO(off))[1] is None
    bad = json.dumps({"spec": _spec(tmp_path).to_dict(), "credential": {"user": "agent-0"}})
    with pytest.raises(ConfigError, match="a user and a password"):
        process_input("-", "agent-0", io.StringIO(bad))


def test_colocated_counts_the_controller_processes_on_a_nodes_host(tmp_path):
    cfg = build_config({}, [])
    sc = formation(5, 1, cfg)
    spec = RunSpec("r1", "tcp/10.0.0.1:7447", "scdmpc", cfg, sc, tmp_path, hosts={"1": "a", "2": "a", "3": "b"})
    from common.nodes import Node
    assert [spec.colocated(Node.agent(i)) for i in range(5)] == [2, 2, 2, 1, 2]  # 0 and 4 on the lab's machine
    assert RunSpec("r1", "tcp/10.0.0.1:7447", "scdmpc", cfg, sc, tmp_path).colocated(Node.agent(3)) == 5


def test_a_machine_is_crowded_with_more_agents_per_core_than_the_setting_times_the_time_scale(tmp_path, monkeypatch):
    import os

    from common.nodes import Node
    monkeypatch.setattr(os, "sched_getaffinity", lambda _pid: {0, 1}, raising=False)
    cfg = build_config({}, [])
    sc = formation(8, 1, cfg)
    here = RunSpec("r1", "tcp/10.0.0.1:7447", "scdmpc", cfg, sc, tmp_path)
    assert here.crowded(Node.agent(0))  # 8 agents on 2 cores: 4 a core, more than 2
    spread = RunSpec("r1", "tcp/10.0.0.1:7447", "scdmpc", cfg, sc, tmp_path, hosts={str(i): f"h{i % 2}" for i in range(6)})
    assert not spread.crowded(Node.agent(0)) and not spread.crowded(Node.agent(6))  # 3 on h0, 2 on the lab's machine
    tight = build_config({}, ["controller.committed_alike_agents_per_core=1"])
    assert RunSpec("r1", "tcp/10.0.0.1:7447", "scdmpc", tight, sc, tmp_path, hosts=spread.hosts).crowded(Node.agent(0))
    slow = build_config({}, ["lab.time_scale=2"])
    assert not RunSpec("r1", "tcp/10.0.0.1:7447", "scdmpc", slow, sc, tmp_path).crowded(Node.agent(0))
