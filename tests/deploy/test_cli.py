"""The scdmpc sim CLI contract: summary keys, exit statuses, one-line errors, nothing half-written."""

import json
import subprocess
import sys

import numpy as np
import pytest

from deploy.cli import main

SUMMARY_KEYS = {"controller", "vehicles", "seed", "steps", "sim_time_s", "reached_formation", "time_to_formation_s",
                "collisions", "min_distance_m", "safety_violations", "path_deviation_m", "speed_deviation_mps",
                "max_computation_time_ms", "p50_computation_time_ms", "p99_computation_time_ms", "max_inconsistency_m",
                "sync_rounds_mean", "sync_rounds_max", "outer_iterations_max", "deadline_misses", "fallbacks"}


def test_console_script_runs_a_small_fleet(tmp_path):
    out = tmp_path / "run"
    proc = subprocess.run([sys.executable, "-m", "deploy.cli", "sim", "--controller", "scdmpc", "--vehicles", "2",
                           "--seed", "1", "--out", str(out)], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    summary = json.loads((out / "summary.json").read_text())
    assert SUMMARY_KEYS <= set(summary)
    assert summary["reached_formation"] and summary["vehicles"] == 2 and summary["controller"] == "scdmpc"
    assert "reached_formation" in proc.stdout


def test_not_reached_exits_1_and_still_writes_the_summary(tmp_path):
    code = main(["sim", "--controller", "cmpc", "--vehicles", "2", "--duration", "1", "--out", str(tmp_path / "r"),
                 "--quiet"])
    assert code == 1
    assert not json.loads((tmp_path / "r" / "summary.json").read_text())["reached_formation"]


SCENARIOS = {
    "bad_toml": "[[vehicles]\nstart = [",
    "no_vehicles": "area = [4.0, 4.0]\n",
    "short_pose": "[[vehicles]]\nstart = [0.5, 0.5]\ngoal = [1.0, 3.5, 1.57]\n",
    "outside": "[[vehicles]]\nstart = [5.5, 0.5, 0.0]\ngoal = [1.0, 3.5, 1.57]\n",
    "overlap": ("[[vehicles]]\nstart = [1.0, 1.0, 0.0]\ngoal = [1.0, 3.5, 1.57]\n"
                "[[vehicles]]\nstart = [1.1, 1.0, 0.0]\ngoal = [2.0, 3.5, 1.57]\n"),
    "extra_key": "speed = 3\n[[vehicles]]\nstart = [0.5, 0.5, 0.0]\ngoal = [1.0, 3.5, 1.57]\n",
    "bad_area": "area = [4.0, -1.0]\n[[vehicles]]\nstart = [0.5, 0.5, 0.0]\ngoal = [1.0, 3.5, 1.57]\n",
    # start and goal inside, but the Dubins path (radius 0.5 m) turns out of the 4 m area to x = 4.1 m
    "path_outside": "[[vehicles]]\nstart = [3.6, 1.0, 0.0]\ngoal = [3.6, 2.0, 3.14159]\n",
}


@pytest.mark.parametrize("name", sorted(SCENARIOS))
def test_bad_scenario_files_exit_2_with_one_line_and_write_nothing(tmp_path, capsys, name):
    f = tmp_path / "s.toml"
    f.write_text(SCENARIOS[name])
    out = tmp_path / "out"
    assert main(["sim", "--scenario", str(f), "--out", str(out), "--quiet"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "error" in err
    assert not out.exists()
    if name == "path_outside":
        assert "reference path" in err and "leaves the area" in err


@pytest.mark.parametrize("argv", [
    ["sim", "--vehicles", "0"],
    ["sim", "--vehicles", "two"],
    ["sim", "--controller", "pid"],
    ["sim", "--duration", "-3"],
    ["sim", "--frobnicate"],
    ["sim", "--scenario", "/nonexistent/s.toml"],
    ["sim", "--set", "controller.horizon_steps=1"],
    ["sim", "--set", "nosuch.key=1"],
    ["sim", "--config", "/nonexistent/c.toml"],
    ["sim", "--vehicles", "40"],
    ["sim", "--seed", "-1"],  # crashed in numpy's generator before
    ["launch", "--seed", "x"],
])
def test_bad_options_exit_2_with_one_line(tmp_path, capsys, argv):
    out = tmp_path / "out"
    assert main([*argv, "--out", str(out), "--quiet"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "error" in err, err
    assert not out.exists()


def test_scenario_file_and_vehicle_count_must_agree(tmp_path, capsys):
    f = tmp_path / "s.toml"
    f.write_text("[[vehicles]]\nstart = [0.5, 0.5, 0.0]\ngoal = [1.0, 3.5, 1.5708]\n")
    assert main(["sim", "--scenario", str(f), "--vehicles", "3", "--out", str(tmp_path / "o"), "--quiet"]) == 2
    assert "contradicts" in capsys.readouterr().err


def test_scenario_file_run(tmp_path):
    f = tmp_path / "s.toml"
    f.write_text("area = [4.0, 4.0]\n[[vehicles]]\nstart = [0.5, 0.5, 0.0]\ngoal = [1.0, 3.5, 1.5708]\n"
                 "[[vehicles]]\nstart = [3.0, 0.5, 3.1416]\ngoal = [2.0, 3.5, 1.5708]\n")
    assert main(["sim", "--scenario", str(f), "--out", str(tmp_path / "o"), "--quiet"]) == 0
    summary = json.loads((tmp_path / "o" / "summary.json").read_text())
    assert summary["vehicles"] == 2 and summary["collisions"] == 0


@pytest.mark.parametrize("argv", [
    ["launch", "--vehicles", "3", "--wifi-delay", "-5"],
    ["launch", "--vehicles", "3", "--loss", "1.5"],
    ["launch", "--vehicles", "3", "--kill-agent", "x"],
    ["launch", "--vehicles", "3", "--kill-agent", "7@3"],
    ["launch", "--vehicles", "3", "--clock", "sundial"],
    ["launch", "--vehicles", "3", "--set", "network.links.eth:0-1.delay_ms=3"],
    # huge finite settings are bad input, not crashes (each crashed a process before)
    ["launch", "--vehicles", "3", "--wifi-delay", "1e303"],
    ["launch", "--vehicles", "3", "--time-scale", "1e300"],
    ["launch", "--vehicles", "3", "--set", "sim.command_timeout_s=1e300"],
    ["launch", "--vehicles", "3", "--set", "lab.step_timeout_s=1e300"],
    ["launch", "--vehicles", "3", "--set", "sim.duration_s=0"],
    ["launch", "--vehicles", "3", "--kill-agent", "1@500"],
    ["launch", "--vehicles", "3", "--network", "direct", "--set", "sim.timing=modelled"],
])
def test_launch_bad_options_exit_2_with_one_line_and_start_nothing(tmp_path, capsys, argv):
    out = tmp_path / "out"
    assert main([*argv, "--out", str(out), "--quiet"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "error" in err, err
    assert not out.exists()


def test_scenario_draws_a_family_and_prints_it_as_a_loadable_file(tmp_path, capsys):
    from common.config import build_config
    from common.families import family_scenario
    from common.scenario import load_scenario

    assert main(["scenario", "--scenario-family", "swap", "--vehicles", "6", "--seed", "2",
                 "--out", str(tmp_path / "s.png")]) == 0
    assert (tmp_path / "s.png").read_bytes()[:4] == b"\x89PNG"
    (tmp_path / "s.toml").write_text(capsys.readouterr().out)
    cfg = build_config({}, [])
    again, drawn = load_scenario(tmp_path / "s.toml", cfg), family_scenario("swap", 6, 2, cfg)
    assert np.allclose(again.starts, drawn.starts, atol=1e-4) and np.allclose(again.goals, drawn.goals, atol=1e-4)
    assert main(["scenario", "--scenario-family", "swap", "--vehicles", "2", "--out", str(tmp_path / "t.png")]) == 2
    assert "expected 4 to 12 vehicles" in capsys.readouterr().err and not (tmp_path / "t.png").exists()


@pytest.mark.parametrize("command", ["sim", "launch"])
def test_an_unwritable_out_is_refused_before_any_work(tmp_path, capsys, command):
    assert main([command, "--vehicles", "2", "--out", "/proc/scdmpc-no/such", "--quiet"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "cannot write there" in err


@pytest.mark.parametrize("command", ["sim", "launch"])
def test_an_out_that_holds_another_run_is_refused_or_replaced(tmp_path, capsys, command):
    """Issue 16, item 3: a folder of an earlier run is refused (naming the run) and nothing in it changes;
    with --overwrite that run's files, agent logs included, are replaced, other files stay."""
    out = tmp_path / "out"
    (out / "logs").mkdir(parents=True)
    (out / "run_spec.json").write_text(json.dumps({"run_id": "runold"}))
    (out / "lab_summary.json").write_text('{"vehicles": 4, "seed": 1, "reached_formation": true}')
    (out / "logs" / "agent-3.log").write_text("an earlier run's agent 3\n")
    (out / "notes.txt").write_text("mine\n")
    before = {p: p.read_bytes() for p in out.rglob("*") if p.is_file()}
    assert main([command, "--vehicles", "2", "--duration", "2", "--out", str(out), "--quiet"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "holds another run (run runold)" in err and "--overwrite" in err
    assert {p: p.read_bytes() for p in out.rglob("*") if p.is_file()} == before
    assert main([command, "--vehicles", "2", "--duration", "2", "--out", str(out), "--quiet", "--overwrite"]) in (0, 1)
    assert (out / "notes.txt").read_text() == "mine\n" and not (out / "logs" / "agent-3.log").exists()
    summary = json.loads((out / "summary.json").read_text())
    assert summary["vehicles"] == 2 and summary["steps"] == 10


def test_a_lab_that_cannot_open_its_router_leaves_the_folder_alone(tmp_path):
    """Issue 16, items 3 and 6: a bad endpoint or run id in the run spec is one line (exit 2), and an existing log
    is not truncated."""
    from common.config import build_config
    from common.runspec import RunSpec
    from common.scenario import formation

    cfg = build_config({}, [])
    (tmp_path / "run.mcap").write_bytes(b"an earlier log")
    for endpoint, run_id in (("tcp/999.1.1.1:1", "run1"), ("tcp/127.0.0.1:99999", "run1"), ("tcp/127.0.0.1:5", "bad id!")):
        spec = RunSpec(run_id, endpoint, "scdmpc", cfg, formation(2, 1, cfg), tmp_path)
        (tmp_path / "run_spec.json").write_text(spec.to_json())
        for module in ("lab_sim", "agent"):
            extra = ["--id", "0"] if module == "agent" else []
            proc = subprocess.run([sys.executable, "-m", module, "--spec", str(tmp_path / "run_spec.json"), *extra],
                                  capture_output=True, text=True, timeout=60)
            assert proc.returncode == 2, (module, endpoint, proc.stderr)
            assert len(proc.stderr.strip().splitlines()) == 1 and "error" in proc.stderr, proc.stderr
    assert (tmp_path / "run.mcap").read_bytes() == b"an earlier log"


def test_a_run_says_in_one_line_how_many_solvers_run_interpreted(tmp_path, capsys):
    common = ["sim", "--controller", "cmpc", "--vehicles", "2", "--duration", "0.4"]
    main([*common, "--out", str(tmp_path / "a"), "--set", f"controller.solver_cache_dir={tmp_path / 'empty'}"])
    err = capsys.readouterr().err
    assert "solvers: 1 of 1 not compiled yet" in err and "scdmpc build-solvers --vehicles 2" in err
    assert len([x for x in err.splitlines() if x.startswith("solvers:")]) == 1
    main([*common, "--out", str(tmp_path / "b"), "--set", "controller.compiled_solvers=off"])
    assert "solvers:" not in capsys.readouterr().err


def test_bench_plant_times_both_plants_on_the_same_steps(tmp_path):
    out = tmp_path / "plant.json"
    # (--cores 64: every core, so that the test process is not left pinned to one)
    assert main(["bench", "plant", "--vehicles", "2", "--duration", "0.6", "--cores", "64", "--json", str(out)]) == 0
    rows = json.loads(out.read_text())["rows"]
    assert [(r["plant"], r["steps"]) for r in rows] == [("ideal", 3), ("cpm", 3)]
    assert all(r["median_ms"] > 0 and r["p99_ms"] >= r["median_ms"] for r in rows)


def test_bench_ocp_reports_iterations_and_fatrops_linear_algebra_per_iteration(tmp_path):
    out = tmp_path / "ocp.json"
    assert main(["bench", "ocp", "--vehicles", "2", "--seeds", "2", "--duration", "2", "--cores", "64",  # 2 solve together
                 "--set", "controller.compiled_solvers=off", "--json", str(out)]) == 0
    (row,) = json.loads(out.read_text())["rows"]
    assert row["vehicles"] == 2 and row["solver"] == "fatrop" and row["solves"] > 0 and row["iterations_median"] >= 1
    # the linear algebra of the median iteration is a part of a solve (the slowest one, at the most)
    assert 0 < row["search_direction_ms_per_iteration"] * row["iterations_median"] < row["max_ms"]


def test_bench_agent_splits_every_agent_step_into_solver_and_the_rest(tmp_path):
    out = tmp_path / "agent.json"
    assert main(["bench", "agent", "--vehicles", "2", "--seeds", "1", "--duration", "1", "--cores", "64",
                 "--set", "controller.compiled_solvers=off", "--json", str(out)]) == 0
    rows = {r["steps"]: r for r in json.loads(out.read_text())["rows"]}
    assert rows["all"]["agent_steps"] == 2 * 5  # 2 agents, 5 steps of 0.2 s
    assert rows["all"]["agent_steps"] == sum(rows[k]["agent_steps"] for k in ("solving", "not solving") if k in rows)
    assert rows["solving"]["solver_median_ms"] > 0
    for r in rows.values():
        assert 0 < r["overhead_median_ms"] <= r["step_median_ms"] and r["step_p99_ms"] >= r["step_median_ms"]


def test_a_stop_that_comes_while_interrupts_are_held_is_raised_when_they_are_released():
    import os
    import signal

    from deploy.args import interrupts_held, sigterm_as_interrupt

    reached = []
    before = signal.getsignal(signal.SIGINT)  # pytest-xdist's workers ignore SIGINT
    with sigterm_as_interrupt(), pytest.raises(KeyboardInterrupt):
        with interrupts_held():
            os.kill(os.getpid(), signal.SIGTERM)
            reached.append("the held block ran to its end")
    assert reached == ["the held block ran to its end"]
    assert signal.getsignal(signal.SIGINT) is before  # the handlers are back
    with interrupts_held():  # nothing came: nothing is raised
        pass
