"""Compiled solvers and their cache: compiled once (one small solver, -O0), the same solutions as interpreted,
loaded by later processes, a new key for any change, and the fallbacks (no compiler, a broken file)."""

import numpy as np
import pytest

from agent import solvers
from agent.ocp import MultiVehicleOcp
from agent.protocol import SolverBank
from common.config import build_config
from common.model import VehicleModel
from deploy.cli import main
from deploy.solvers import missing

pytestmark = pytest.mark.xdist_group("compiler")


def _cfg(cache, *extra):
    return build_config({}, [f"controller.solver_cache_dir={cache}", "controller.solver_jit_flags=-O0", *extra])


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    """A cache holding the one solver of a 1-vehicle CMPC fleet, compiled by the command."""
    d = tmp_path_factory.mktemp("solvers")
    common = ["--controller", "cmpc", "--vehicles", "1", "--set", f"controller.solver_cache_dir={d}",
              "--set", "controller.solver_jit_flags=-O0"]
    assert main(["build-solvers", "--check", *common]) == 1  # nothing there yet
    assert main(["build-solvers", "--quiet", *common]) == 0
    assert main(["build-solvers", "--check", *common]) == 0
    return d


def _solve(ocp):
    z0 = np.array([[0.5, 0.5, 0.3, 0.4, 0.1]])
    t = 0.2 * np.arange(1, ocp.np_ + 1)
    ref = np.column_stack([0.5 + 0.5 * t, 0.5 + 0.1 * t, np.zeros_like(t), np.full_like(t, 0.5)])[None]
    return ocp.solve(z0, ref, np.ones(1))


def test_a_compiled_solver_from_the_cache_solves_exactly_as_the_interpreted_one(cache):
    cfg = _cfg(cache)
    bank = SolverBank(VehicleModel(cfg.vehicle), cfg)
    assert bank.cached(1, 0, False)
    compiled = bank.get(1, 0, False)
    assert bank.source.loaded == 1 and bank.source.interpreted == 0 and bank.source.built == 0
    interpreted = MultiVehicleOcp(VehicleModel(cfg.vehicle), cfg.controller, 1, None, 0)
    a, b = _solve(compiled), _solve(interpreted)
    assert a.success and b.success and a.iterations == b.iterations
    assert np.abs(a.states - b.states).max() < 1e-9


def test_a_setting_that_enters_the_problem_is_another_solver(cache):
    cfg = _cfg(cache, "controller.horizon_steps=12")
    bank = SolverBank(VehicleModel(cfg.vehicle), cfg)
    assert not bank.cached(1, 0, False)
    bank.get(1, 0, False)  # cached mode: interpreted, nothing compiled
    assert bank.source.interpreted == 1 and bank.source.built == 0
    # a setting that does not enter the problem finds the same solver: nothing to compile
    cfg = _cfg(cache, "controller.deadline_fraction=0.5")
    assert missing(cfg, [(1, 0, False)]) == [] and missing(cfg, [(1, 1, False)]) == [(1, 1, False)]
    assert SolverBank(VehicleModel(cfg.vehicle), cfg).cached(1, 0, False)  # known by its descriptor from now on


def test_without_a_compiler_build_mode_runs_interpreted_with_one_notice(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(solvers, "compiler_id", lambda: None)
    cfg = _cfg(tmp_path, "controller.compiled_solvers=build")
    bank = SolverBank(VehicleModel(cfg.vehicle), cfg)
    bank.get(1, 0, False)
    bank.get(1, 1, False)
    assert bank.source.interpreted == 2 and bank.source.built == 0
    assert capsys.readouterr().err.count("no C compiler") == 1
    assert not list(tmp_path.iterdir())


def test_a_broken_cache_file_is_ignored_and_interpreted(cache, tmp_path, capsys):
    good = SolverBank(VehicleModel(_cfg(cache).vehicle), _cfg(cache))
    good.get(1, 0, False)
    broken = tmp_path / "c"
    broken.mkdir()
    for f in (f for f in cache.iterdir() if f.is_file()):
        (broken / f.name).write_bytes(f.read_bytes()[:1000] if f.suffix == ".casadi" else f.read_bytes())
    cfg = _cfg(broken)
    bank = SolverBank(VehicleModel(cfg.vehicle), cfg)
    ocp = bank.get(1, 0, False)
    assert bank.source.interpreted == 1 and "does not load" in capsys.readouterr().err
    assert _solve(ocp).success


def test_bad_jit_flags_are_refused_by_the_config_loader():
    from common.errors import ConfigError

    with pytest.raises(ConfigError, match="solver_jit_flags"):
        build_config({}, ["controller.solver_jit_flags=-O2; rm -rf /"])


def test_an_unwritable_cache_in_build_mode_runs_interpreted_with_one_notice(tmp_path, capsys):
    blocked = tmp_path / "file"
    blocked.write_text("not a folder")
    cfg = _cfg(blocked / "cache", "controller.compiled_solvers=build")
    bank = SolverBank(VehicleModel(cfg.vehicle), cfg)
    assert _solve(bank.get(1, 0, False)).success
    assert bank.source.interpreted == 1 and capsys.readouterr().err.count("cannot write the solver cache") == 1


def test_a_cached_solver_is_loaded_by_its_descriptor_without_building_the_problem(cache, monkeypatch):
    cfg = _cfg(cache)
    reference = _solve(MultiVehicleOcp(VehicleModel(cfg.vehicle), cfg.controller, 1, None, 0))

    def no_build(self):
        raise AssertionError("the problem's expressions were built")

    monkeypatch.setattr(MultiVehicleOcp, "_build", no_build)
    ocp = SolverBank(VehicleModel(cfg.vehicle), cfg).get(1, 0, False)
    res = _solve(ocp)
    assert res.iterations == reference.iterations and np.abs(res.states - reference.states).max() < 1e-9
