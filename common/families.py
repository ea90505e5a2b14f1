"""Scenario families: seeded generators of conflict scenarios, usable wherever a scenario is (``--scenario-family``).

Every family draws its randomness from ``numpy.random.default_rng(seed)`` only, so a (family, N,
seed) triple is the same scenario on every machine. Reference paths are the Dubins paths of
:meth:`common.scenario.Scenario.paths`; a draw whose paths would leave the area (by
``scenario.path_margin_m``) or whose starts or goals are closer than ``scenario.min_start_separation_m``
is redrawn, and a family that cannot be drawn says so (:class:`common.errors.ConfigError`).

========== ======= ==============================================================================
family     N       what
========== ======= ==============================================================================
formation  1–20    the paper's formation (:func:`common.scenario.formation`; starts 0.5 m apart beyond 16)
crossing   2–8     an intersection: up to two vehicles per approach (E, N, W, S), each in its right
                   lane with a random lateral offset, at random distances (so random arrival
                   times), going straight across
swap       4–12    antipodal swap on a circle (radius 1.5 m) with a random rotation and jitter:
                   every vehicle drives through the centre to the opposite point
corridor   2–6     head-on passing in a corridor: vehicles alternate directions along y = 2 m,
                   random lateral offsets of up to 0.12 m, so every pair must pass each other
random     1–12    random starts and random goals anywhere in the area, random headings
========== ======= ==============================================================================
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import replace

import numpy as np

from common.config import Config
from common.errors import ConfigError
from common.scenario import Pose, Scenario, _inside, _make_path, formation

AREA_M = (4.5, 4.0)  # the CPM Lab's driving area
LIMITS = {"formation": (1, 20), "crossing": (2, 8), "swap": (4, 12), "corridor": (2, 6), "random": (1, 12)}


def _checked(name: str, n: int, seed: int, cfg: Config, area: tuple[float, float],
             draw: Callable[[np.random.Generator], tuple[list[Pose], list[Pose]]]) -> Scenario:
    """Draw until every path stays inside the area and starts and goals are apart; the scenario."""
    rng = np.random.default_rng(seed)
    sep = cfg.scenario.min_start_separation_m
    for _ in range(500):
        starts, goals = draw(rng)
        apart = all(math.hypot(p[0] - q[0], p[1] - q[1]) >= sep for poses in (starts, goals)
                    for k, p in enumerate(poses) for q in poses[k + 1:])
        if apart and all(_inside(_make_path(s, g, 0.0, cfg).points, area, cfg.scenario.path_margin_m)
                         for s, g in zip(starts, goals)):
            return Scenario(area_m=area, starts=tuple(starts), goals=tuple(goals), approach_m=0.0, seed=seed,
                            source=f"family:{name}")
    raise ConfigError(f"scenario family {name}: could not draw {n} vehicles (seed {seed}) whose paths stay inside "
                      f"the {area[0]} x {area[1]} m area")


def _crossing(n: int, seed: int, cfg: Config) -> Scenario:
    cx, cy = AREA_M[0] / 2, AREA_M[1] / 2
    lane = 0.15  # right-hand lane: this far right of the approach's centre line

    def draw(rng: np.random.Generator) -> tuple[list[Pose], list[Pose]]:
        starts, goals = [], []
        first = rng.uniform(0.8, 1.05, size=4)
        for k in range(n):
            d, second = k % 4, k // 4
            yaw = d * math.pi / 2  # E-bound, N-bound, W-bound, S-bound
            dist = first[d] + 0.65 * second
            off = lane + rng.uniform(-0.05, 0.05)
            ux, uy = math.cos(yaw), math.sin(yaw)
            rx, ry = uy, -ux  # right of the heading
            starts.append((cx - dist * ux + off * rx, cy - dist * uy + off * ry, yaw))
            reach = 1.6 - 0.65 * second  # the first of a lane goes farthest
            goals.append((cx + reach * ux + off * rx, cy + reach * uy + off * ry, yaw))
        return starts, goals

    return _checked("crossing", n, seed, cfg, AREA_M, draw)


def _swap(n: int, seed: int, cfg: Config) -> Scenario:
    cx, cy, r = AREA_M[0] / 2, AREA_M[1] / 2, 1.5

    def draw(rng: np.random.Generator) -> tuple[list[Pose], list[Pose]]:
        rot = rng.uniform(0, 2 * math.pi)
        starts, goals = [], []
        for k in range(n):
            a = rot + 2 * math.pi * k / n + rng.uniform(-1, 1) * math.pi / (4 * n)
            x, y = cx + r * math.cos(a), cy + r * math.sin(a)
            yaw = a + math.pi  # towards the centre, and on to the opposite point
            starts.append((x, y, math.atan2(math.sin(yaw), math.cos(yaw))))
            goals.append((cx - r * math.cos(a), cy - r * math.sin(a), math.atan2(math.sin(yaw), math.cos(yaw))))
        return starts, goals

    return _checked("swap", n, seed, cfg, AREA_M, draw)


def _corridor(n: int, seed: int, cfg: Config) -> Scenario:
    y0 = 2.0

    def draw(rng: np.random.Generator) -> tuple[list[Pose], list[Pose]]:
        starts, goals = [], []
        for k in range(n):
            east, slot = k % 2 == 0, k // 2
            count = (n + 1) // 2 if east else n // 2  # vehicles going this way
            y = y0 + rng.uniform(-0.12, 0.12)
            x_start = 0.45 + 0.65 * slot + rng.uniform(0.0, 0.1)
            x_goal = AREA_M[0] - 0.45 - 0.65 * (count - 1 - slot)  # the first one in front goes farthest
            if east:
                starts.append((x_start, y, 0.0))
                goals.append((x_goal, y, 0.0))
            else:
                starts.append((AREA_M[0] - x_start, y, math.pi))
                goals.append((AREA_M[0] - x_goal, y, math.pi))
        return starts, goals

    return _checked("corridor", n, seed, cfg, AREA_M, draw)


def _random(n: int, seed: int, cfg: Config) -> Scenario:
    margin = 0.45

    def draw(rng: np.random.Generator) -> tuple[list[Pose], list[Pose]]:
        def poses() -> list[Pose]:
            out: list[Pose] = []
            for _ in range(10000):
                if len(out) == n:
                    break
                x, y = rng.uniform(margin, AREA_M[0] - margin), rng.uniform(margin, AREA_M[1] - margin)
                if all(math.hypot(x - p[0], y - p[1]) >= cfg.scenario.min_start_separation_m for p in out):
                    out.append((float(x), float(y), float(rng.uniform(-math.pi, math.pi))))
            return out

        return poses(), poses()

    return _checked("random", n, seed, cfg, AREA_M, draw)


def _formation(n: int, seed: int, cfg: Config) -> Scenario:
    if n > 16:  # 17-20 starts do not fit the start band 0.6 m apart by random sequential drawing: 0.5 m
        cfg = replace(cfg, scenario=replace(cfg.scenario, min_start_separation_m=min(
            cfg.scenario.min_start_separation_m, 0.5)))
    return formation(n, seed, cfg)


GENERATORS: dict[str, Callable[[int, int, Config], Scenario]] = {
    "formation": _formation, "crossing": _crossing, "swap": _swap, "corridor": _corridor, "random": _random}


def family_scenario(name: str, n: int, seed: int, cfg: Config) -> Scenario:
    """The scenario of family ``name`` with ``n`` vehicles for ``seed``; ConfigError for bad input."""
    if name not in GENERATORS:
        raise ConfigError(f"--scenario-family {name!r}: expected one of {', '.join(GENERATORS)}")
    lo, hi = LIMITS[name]
    if not lo <= n <= hi:
        raise ConfigError(f"--scenario-family {name}: expected {lo} to {hi} vehicles, got {n}")
    return GENERATORS[name](n, seed, cfg)
