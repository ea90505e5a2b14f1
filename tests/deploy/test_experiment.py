"""The experiment runner: a small sweep end to end, the CSV schema, resumption, bad input."""

from __future__ import annotations

import csv
import json
import os

import pytest

from deploy.cli import main
from deploy.study.experiment import RunParams
from deploy.study.results import FIXED_COLUMNS

SUMMARY_KEYS_DOC = "docs/summary.md"


def _rows(out):
    with open(out / "results.csv", newline="") as f:
        return list(csv.DictReader(f))


@pytest.fixture(scope="module")
def small_sweep(tmp_path_factory):
    out = tmp_path_factory.mktemp("exp")
    code = main(["experiment", "--vehicles", "2,3", "--seeds", "1-2", "--duration", "3", "--jobs", "2",
                 "--out", str(out), "--quiet"])
    return out, code


def test_a_small_sweep_writes_results_table_and_figures(small_sweep):
    out, code = small_sweep
    assert code == 0
    rows = _rows(out)
    assert len(rows) == 8
    assert {(r["controller"], r["vehicles"], r["seed"]) for r in rows} == {
        (c, str(n), str(s)) for c in ("cmpc", "scdmpc") for n in (2, 3) for s in (1, 2)}
    summary = json.loads((out / "runs" / "scdmpc-n2-s1" / "summary.json").read_text())
    row = next(r for r in rows if r["run_id"] == "scdmpc-n2-s1")
    for key, value in summary.items():  # every summary key is a column, with the run's value
        assert key in row, key
        if isinstance(value, float):
            assert float(row[key]) == pytest.approx(value, rel=1e-12)
    assert list(rows[0])[:len(FIXED_COLUMNS)] == list(FIXED_COLUMNS)
    assert all(r["status"] in ("reached", "not_reached") for r in rows)
    table = (out / "table.md").read_text()
    assert "8 of 8 runs finished" in table and "| scdmpc | 3 | 2 |" in table and "CMPC / SCDMPC" in table
    for fig in ("fig_deviation.png", "fig_computation.png"):
        assert (out / fig).read_bytes()[:4] == b"\x89PNG"


def test_a_finished_run_is_not_redone_and_a_missing_one_is(small_sweep, capsys):
    out, _ = small_sweep
    done = out / "runs" / "cmpc-n3-s2"
    stamp = (done / "summary.json").stat().st_mtime_ns
    redo = out / "runs" / "scdmpc-n2-s2"
    os.remove(redo / "summary.json")  # as if it had been interrupted
    assert main(["experiment", "--vehicles", "2,3", "--seeds", "1-2", "--duration", "3", "--out", str(out)]) == 0
    err = capsys.readouterr().err
    assert "resuming: 7 of 8 runs already finished" in err and "1 runs to do" in err
    assert "[1/1] scdmpc-n2-s2" in err
    assert (done / "summary.json").stat().st_mtime_ns == stamp
    assert (redo / "summary.json").is_file()
    assert len(_rows(out)) == 8


def test_run_ids_name_every_swept_value():
    assert RunParams("scdmpc", 4, 2).run_id == "scdmpc-n4-s2"
    assert RunParams("cmpc", 4, 2, eth_delay_ms=5.0, wifi_delay_ms=0.0).run_id == "cmpc-n4-s2-eth5-wifi0"


@pytest.mark.parametrize("argv, words", [
    (["--clock", "realtime"], "only with --runtime fleet"),
    (["--vehicles", "40"], "start"),
    (["--controllers", "dmpc"], "expected a list of scdmpc, cmpc"),
    (["--runtime", "fleet", "--eth-delay", "5,x"], "expected a number"),
])
def test_bad_input_is_one_line_and_writes_nothing(tmp_path, capsys, argv, words):
    out = tmp_path / "exp"
    assert main(["experiment", *argv, "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and words in err, err
    assert not out.exists()


@pytest.mark.xdist_group("fleet")
def test_a_fleet_delay_sweep_keeps_each_runs_log(tmp_path, capsys):
    out = tmp_path / "sweep"
    assert main(["experiment", "--runtime", "fleet", "--vehicles", "2", "--seeds", "1", "--controllers", "scdmpc",
                 "--wifi-delay", "0,20", "--duration", "3", "--out", str(out), "--quiet"]) == 0
    rows = _rows(out)
    assert [r["wifi_delay_ms"] for r in rows] == ["0.0", "20.0"]
    for r in rows:
        assert (out / "runs" / r["run_id"] / "run.mcap").is_file()
        assert r["network_config.wifi.delay_ms"] == r["wifi_delay_ms"]
    assert float(rows[1]["network.wifi_delay_ms.p50"]) >= 19.0
    assert (out / "fig_delay_sweep.png").is_file()


def test_runs_forked_from_the_run_host_give_the_summaries_of_spawned_runs(tmp_path):
    argv = ["experiment", "--vehicles", "3", "--seeds", "1", "--eth-delay", "10", "--loss", "0.05", "--duration", "6",
            "--no-figures", "--quiet"]
    assert main([*argv, "--out", str(tmp_path / "fork")]) == 0
    assert main([*argv, "--start", "spawn", "--out", str(tmp_path / "spawn")]) == 0
    for run in ("scdmpc-n3-s1-eth10-loss0.05", "cmpc-n3-s1-eth10-loss0.05"):
        forked, spawned = (json.loads((tmp_path / m / "runs" / run / "summary.json").read_text()) for m in ("fork", "spawn"))
        assert forked == spawned, run  # modelled timing: every key, computation times too
    log = (tmp_path / "fork" / "runs" / "scdmpc-n3-s1-eth10-loss0.05" / "run.log").read_text()
    assert "forked with the SCDMPC solvers built once" in log
    assert "solvers built in" in (tmp_path / "fork" / "runhost.log").read_text()
    assert not (tmp_path / "spawn" / "runhost.log").exists()


def test_a_sweep_whose_run_host_dies_spawns_the_rest_of_its_runs(tmp_path):
    import signal
    import subprocess
    import sys
    import time

    out = tmp_path / "sweep"
    proc = subprocess.Popen([sys.executable, "-m", "deploy.cli", "experiment", "--controllers", "scdmpc", "--vehicles", "3",
                             "--seeds", "1-4", "--duration", "4", "--jobs", "1", "--no-figures", "--out", str(out)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 90
        while not list(out.glob("runs/*/summary.json")) and time.monotonic() < deadline and proc.poll() is None:
            time.sleep(0.1)  # a forked run has finished
        hosts = [pid for pid in _children_of_sweep(out) if b"deploy.study.runhost" in open(f"/proc/{pid}/cmdline", "rb").read()]
        assert hosts, "no run host"
        os.kill(min(hosts), signal.SIGKILL)  # the host (its forked runs have larger pids)
        proc.wait(timeout=120)
        assert "the run host" in proc.stderr.read()  # type: ignore[union-attr]
        finished = list(out.glob("runs/*/summary.json"))
        assert len(finished) >= 3  # at most the run under way when the host died is lost (tried again next time)
        assert _children_of_sweep(out) == []
    finally:
        _kill_sweep(proc, out)


def _kill_sweep(proc, out) -> None:
    """Whatever a test's sweep left running: the experiment and every process of its runs."""
    import signal

    if proc.poll() is None:
        proc.kill()
        proc.wait()
    for pid in _children_of_sweep(out):
        os.kill(pid, signal.SIGKILL)


def _children_of_sweep(out) -> list[int]:
    """Pids of the processes whose command line names the sweep's run directories (its runs)."""
    pids = []
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                with open(f"/proc/{entry}/cmdline", "rb") as f:
                    if str(out / "runs").encode() in f.read():
                        pids.append(int(entry))
            except OSError:
                continue
    return pids


@pytest.mark.parametrize("start", ["fork", "spawn"])
def test_a_terminated_sweep_stops_its_runs_and_writes_the_finished_ones(tmp_path, start):
    """SIGTERM (a scheduler's cancel, ``kill``) does what Ctrl-C does: the running runs are stopped, none is left
    behind (forked runs and their host neither), the table of the finished ones is written, exit status 130."""
    import signal
    import subprocess
    import sys
    import time

    out = tmp_path / "sweep"
    proc = subprocess.Popen([sys.executable, "-m", "deploy.cli", "experiment", "--controllers", "scdmpc",
                             "--vehicles", "4", "--seeds", "1-3", "--duration", "120", "--jobs", "1", "--start", start,
                             "--set", "sim.stop_at_formation=false", "--out", str(out)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 60
        while not (list(out.glob("runs/*/run.log")) and _children_of_sweep(out)) and time.monotonic() < deadline \
                and proc.poll() is None:
            time.sleep(0.1)  # a run has started (its log is opened just before its process)
        children = _children_of_sweep(out)
        assert children, "the sweep started no run"
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=30) == 130
        assert "interrupted" in proc.stderr.read()  # type: ignore[union-attr]
        assert _children_of_sweep(out) == []
        assert (out / "results.csv").is_file() and (out / "table.md").is_file()
    finally:
        _kill_sweep(proc, out)


def test_a_delay_sweep_with_several_losses_draws_one_figure_per_loss(tmp_path):
    from deploy.study.results import figures

    rows = [{"run_id": f"r{e}-{loss}", "status": "reached", "controller": "scdmpc", "vehicles": 4, "seed": 1,
             "eth_delay_ms": e, "wifi_delay_ms": 0.0, "loss": loss, "path_deviation_m": 1.0 + (loss or 0.0),
             "min_distance_m": 0.26, "deadline_misses": 0, "fallbacks": 0, "collisions": 0}
            for e in (0.0, 20.0) for loss in (None, 0.1)]
    names = sorted(p.name for p in figures(tmp_path, rows))
    assert names == ["fig_delay_sweep_loss0.1.png", "fig_delay_sweep_loss0.png"]
    (tmp_path / "one").mkdir()
    assert [p.name for p in figures(tmp_path / "one", [r for r in rows if r["loss"] is None])] == ["fig_delay_sweep.png"]
