"""A fleet across hosts (issue 15): the host inventory, and real runs over namespace hosts with veth links."""

import json
import os
import re
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from common.config import build_config
from common.errors import ConfigError
from common.keys import Keys
from common.scenario import formation
from deploy.args import EXIT_NOT_REACHED, EXIT_OK
from deploy.fleet.hosts import load_inventory
from deploy.inprocess import simulate
from deploy.logs.reader import read_log
from tests.deploy.netns import LabNetwork, lab_network, leftover_pids

DECISION_KEYS = ("reached_formation", "steps", "collisions", "safety_violations", "fallbacks", "outer_iterations_max",
                 "sync_rounds_max")
ROOT = Path(__file__).resolve().parents[2]


def _inventory(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "hosts.toml"
    path.write_text(text)
    return path


def test_an_inventory_places_agents_on_hosts(tmp_path):
    inv = load_inventory(_inventory(tmp_path, """
[lab]
address = "10.0.0.1"
port = 7447
[hosts.node1]
address = "10.0.0.11"
prefix = "ssh lab@10.0.0.11"
python = "/opt/venv/bin/python"
agents = [0, 1]
[hosts.node2]
address = "10.0.0.12"
prefix = ["ip", "netns", "exec", "n2"]
agents = [3]
"""), "scdmpc", 4)
    assert (inv.lab_address, inv.lab_port) == ("10.0.0.1", 7447)
    assert inv.hosts[0].prefix == ("ssh", "lab@10.0.0.11") and inv.hosts[1].prefix == ("ip", "netns", "exec", "n2")
    assert inv.placement() == {"0": "node1", "1": "node1", "3": "node2"}  # agent 2 runs on the lab's machine


@pytest.mark.parametrize("text, why", [
    ("[hosts.a]\naddress='10.0.0.2'\n", "expected a \\[lab\\] table"),
    ("[lab]\naddress='nowhere'\n", "expected an IP address"),
    ("[lab]\naddress='10.0.0.1'\nport=70000\n", "expected a TCP port"),
    ("[lab]\naddress='10.0.0.1'\n[hosts.a]\naddress='10.0.0.2'\nagents=[7]\n", "not a controller of this run"),
    ("[lab]\naddress='10.0.0.1'\n[hosts.a]\naddress='10.0.0.2'\nagents=[1]\n[hosts.b]\naddress='10.0.0.3'\nagents=[1]\n",
     "also placed on a"),
    ("[lab]\naddress='10.0.0.1'\n[hosts.a]\naddress='10.0.0.2'\nuser='x'\n", "unknown key"),
    ("[lab]\naddress='10.0.0.1'\n[hosts.a]\nagents=[0]\n", "expected an IP address"),
    ("[lab\n", "not TOML"),
])
def test_a_bad_inventory_is_one_line_error(tmp_path, text, why):
    with pytest.raises(ConfigError, match=why):
        load_inventory(_inventory(tmp_path, text), "scdmpc", 4)


def _net_inventory(tmp_path: Path, net: LabNetwork, placement: list[list[int]]) -> Path:
    text = f'[lab]\naddress = "{net.lab_address}"\n'
    for i, agents in enumerate(placement):
        text += (f'[hosts.h{i + 1}]\naddress = "{net.addresses[i]}"\nprefix = "ip netns exec {net.hosts[i]}"\n'
                 f"agents = {agents}\n")
    return _inventory(tmp_path, text)


def _launch(net: LabNetwork, out: Path, hosts: Path, args: list[str]) -> subprocess.Popen:
    """``scdmpc launch --hosts`` on the lab host (its namespace), as a user runs it there."""
    env = dict(os.environ, PYTHONPATH=str(ROOT), PYTHONUNBUFFERED="1")
    return subprocess.Popen([*net.exec_prefix(net.lab), sys.executable, "-m", "deploy.cli", "launch", "--out", str(out),
                             "--hosts", str(hosts), *args], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            env=env, cwd=ROOT)


@pytest.mark.xdist_group("fleet")
@pytest.mark.parametrize("network", ["fabric", "direct"])
def test_six_vehicles_on_three_hosts_decide_as_on_one(tmp_path, network):
    """The lab emulating the Ethernet (fabric) or the agents sending to each other (direct): the decisions of the
    single-host simulated-clock run, and every message between agents in the log."""
    cfg = build_config({}, [])
    with lab_network(3) as net:
        hosts = _net_inventory(tmp_path, net, [[0, 1], [2, 3], [4, 5]])
        proc = _launch(net, tmp_path / "fleet", hosts, ["--vehicles", "6", "--seed", "1", "--quiet", "--network", network])
        output, _ = proc.communicate(timeout=600)
        assert proc.returncode == 0, output
        assert leftover_pids(net) == [], "a process was left on a host"
    summary = json.loads((tmp_path / "fleet" / "summary.json").read_text())
    ref = simulate(formation(6, 1, cfg), cfg, "scdmpc").summary
    for key in DECISION_KEYS:
        assert summary[key] == ref[key], key
    assert summary["min_distance_m"] == pytest.approx(ref["min_distance_m"], abs=1e-6)
    placed = {p["id"]: p["host"] for p in summary["processes"] if p["role"] == "agent"}
    assert placed == {0: "h1", 1: "h1", 2: "h2", 3: "h2", 4: "h3", 5: "h3"}
    assert summary["hosts_lost"] == [] and summary["agents_lost"] == []
    spec = json.loads((tmp_path / "fleet" / "run_spec.json").read_text())
    assert spec["endpoint"].startswith(f"tcp/{net.lab_address}:")
    assert "up (solvers built" in (tmp_path / "fleet" / "logs" / "agent-4.log").read_text()  # logs came back
    _, msgs = read_log(tmp_path / "fleet" / "run.mcap")
    eth = [m for m in msgs if m.link == "eth"]
    assert len(eth) == summary["network"]["messages_relayed"] > 0
    assert all(m.log_ns >= m.publish_ns for m in eth)
    keys = Keys(spec["run_id"])
    assert {keys.link_ends(m.topic) for m in eth} <= {(q, j) for q in range(6) for j in range(6) if q != j}
    assert not summary["network"]["messages_malformed"] and summary["foreign_messages"] == 0


@pytest.mark.xdist_group("fleet")
def test_a_host_whose_link_goes_down_loses_its_vehicles_and_only_those(tmp_path):
    """Host h2 (vehicles 2, 3) is cut off at step 20: the lab loses both by their lease, says so in the
    summary, their vehicles stop at the end of their agreed plans; nobody collides, nothing is left running."""
    args = ["--vehicles", "6", "--seed", "1", "--set", "sim.stop_at_formation=false", "--set", "sim.duration_s=16"]
    with lab_network(3) as net:
        hosts = _net_inventory(tmp_path, net, [[0, 1], [2, 3], [4, 5]])
        proc = _launch(net, tmp_path / "fleet", hosts, args)
        lines = []
        cut_at = None
        assert proc.stdout is not None
        deadline = time.monotonic() + 600
        for line in proc.stdout:
            lines.append(line)
            m = re.search(r"fleet: step (\d+)/", line)
            if cut_at is None and m and int(m.group(1)) >= 20:
                net.link_down(1)
                cut_at = int(m.group(1))
            assert time.monotonic() < deadline, "".join(lines[-20:])
        proc.wait(timeout=60)
        assert cut_at is not None, "".join(lines[-20:])
        assert leftover_pids(net) == [], "a process was left on a host"
    out = tmp_path / "fleet"
    summary = json.loads((out / "summary.json").read_text())
    # the run ends normally: reached, or not (two vehicles stopped where their agreed plans ended)
    assert proc.returncode in (EXIT_OK, EXIT_NOT_REACHED), "".join(lines[-20:])
    lost = summary["hosts_lost"]
    assert [h["host"] for h in lost] == ["h2"] and lost[0]["agents"] == ["2", "3"], summary["hosts_lost"]
    assert sorted(summary["agents_lost"]) == ["2", "3"]
    assert summary["collisions"] == 0
    _, msgs = read_log(out / "run.mcap")
    truth = [m.message for m in msgs if m.topic == Keys(json.loads((out / "run_spec.json").read_text())["run_id"]).truth()]
    lost_step = lost[0]["step"]
    assert lost_step >= cut_at
    after = [s for s in truth if s.step >= lost_step]
    stopped = next(s.step for s in after if np.abs(s.states[[2, 3], 3]).max() < 1e-3)
    horizon = build_config({}, []).controller.horizon_steps
    assert stopped - lost_step <= horizon + 1, "the cut-off vehicles stop by the end of their agreed plans"
    for s in truth:
        xy = s.states[:, :2]
        d = np.hypot(*(xy[:, None] - xy[None]).transpose(2, 0, 1))
        np.fill_diagonal(d, np.inf)
        assert d.min() >= 0.24, s.step
    print(f"host h2 cut at step {cut_at}, lost at step {lost_step}, its vehicles at rest at step {stopped} "
          f"({(stopped - lost_step) * 0.2:.1f} s simulated)")
