"""The interleaved comparison of two solvers on recorded problems (scdmpc bench solvers), on stand-in solvers."""

from types import SimpleNamespace

import numpy as np

from deploy.study.solver_bench import _interleaved

ORDER: list[str] = []


class _Solver:
    def __init__(self, name: str, time_s: float, iterations: int, offset: float):
        self.name, self.time_s, self.iterations, self.offset, self.calls = name, time_s, iterations, offset, []

    def solve(self, x, **kw):
        self.calls.append(x)
        ORDER.append(self.name)
        return SimpleNamespace(solve_time_s=self.time_s, iterations=self.iterations, success=x != 2,
                               states=np.full((2, 3), x + self.offset))


def test_both_solve_every_problem_in_alternating_order_and_the_figures_are_theirs():
    a, b = _Solver("a", 0.010, 8, 0.0), _Solver("b", 0.005, 6, 0.25)
    picked = [((x,), {}) for x in range(4)]
    out = _interleaved(a, b, picked, "base", "against")
    assert a.calls == b.calls == [0, 1, 2, 3] and ORDER == ["a", "b", "b", "a", "a", "b", "b", "a"]
    assert out["base_median_ms"] == 10.0 and out["against_median_ms"] == 5.0 and out["ratio_median"] == 0.5
    assert out["base_iterations_median"] == 8 and out["against_iterations_median"] == 6
    assert out["same_iterations"] == "0/4" and out["same_convergence"] == "4/4"
    assert out["max_state_diff"] == "2.5e-01"
