"""The formation scenario (DESIGN.md §5): start poses, goals, Dubins reference paths, references.

* :func:`formation` draws seeded random start poses inside the area (minimum separation, paths
  that stay inside the area) and puts the goals side by side near the top, facing +y.
* :func:`load_scenario` reads a scenario TOML file instead (see the README).
* :class:`ReferencePath` is a sampled path with a speed profile (reference speed, slowing to 0 at
  the goal); :class:`ProgressTracker` follows a vehicle's arc-length progress along its path
  deterministically from its measured positions, so every agent derives the same reference for
  the same vehicle.
"""

from __future__ import annotations

import bisect
import hashlib
import itertools
import math
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from common import dubins
from common.config import Config, read_toml
from common.errors import ConfigError
from common.geometry import closer_than

Pose = tuple[float, float, float]


class ReferencePath:
    """A path sampled densely as [x, y, yaw, s] (K, 4) with a speed profile.

    The reference speed at arc length s is ``min(v_ref, sqrt(2 a (L - s)))``: cruise at v_ref,
    brake at a to stop exactly at the goal.
    """

    def __init__(self, points: np.ndarray, speed_mps: float, decel_mps2: float,
                 area_m: tuple[float, float] | None = None):
        self.area_m = area_m  # the scenario's area, if known (where a re-planned path must stay)
        self.points = np.asarray(points, dtype=float)
        self.s = self.points[:, 3]
        self.length_m = float(self.s[-1])
        self.speed_mps = speed_mps
        self.decel_mps2 = decel_mps2
        # continuous yaw along the path, so interpolation never crosses a 2 pi jump
        self.yaw = np.unwrap(self.points[:, 2])
        self.arc_lengths = self.s.tolist()  # s as a list, for bisect (a tenth of the cost of np.searchsorted's call)
        self.digest = hashlib.blake2b(np.array([speed_mps, decel_mps2]).tobytes() + self.points.tobytes(),
                                      digest_size=8).digest()  # FleetReferences.digest

    def speed_at(self, s: np.ndarray | float, stop_s: float | None = None) -> np.ndarray:
        """Reference speed at arc length s, braking to stop at the goal (or at ``stop_s``)."""
        end = self.length_m if stop_s is None else stop_s
        rest = np.maximum(end - np.asarray(s, dtype=float), 0.0)  # np.clip's call costs ten times as much
        return np.minimum(self.speed_mps, np.sqrt(2 * self.decel_mps2 * rest))

    def pose_at(self, s: np.ndarray | float) -> np.ndarray:
        """Interpolated [x, y, yaw] (..., 3) at arc length s (clipped to [0, L])."""
        s = np.minimum(np.maximum(np.asarray(s, dtype=float), 0.0), self.length_m)
        out = np.empty((*s.shape, 3))
        out[..., 0] = np.interp(s, self.s, self.points[:, 0])
        out[..., 1] = np.interp(s, self.s, self.points[:, 1])
        out[..., 2] = np.interp(s, self.s, self.yaw)
        return out

    def xy_at(self, s: float) -> tuple[float, float]:
        """The position [m] at arc length s (clipped to [0, L]): :meth:`pose_at`'s x and y, for one s."""
        s = min(max(float(s), 0.0), self.length_m)
        return float(np.interp(s, self.s, self.points[:, 0])), float(np.interp(s, self.s, self.points[:, 1]))

    def project(self, xy: np.ndarray, s_lo: float = 0.0, s_hi: float = math.inf) -> float:
        """Arc length of the path point nearest to xy among points with s in [s_lo, s_hi]."""
        i0 = bisect.bisect_left(self.arc_lengths, s_lo)
        i1 = bisect.bisect_right(self.arc_lengths, s_hi)
        i0 = min(max(i0, 0), len(self.arc_lengths) - 1)
        i1 = max(i1, i0 + 1)
        seg = self.points[i0:i1, :2]
        return self.arc_lengths[i0 + int(np.argmin(((seg - xy) ** 2).sum(axis=1)))]

    def distance_to(self, xy: np.ndarray) -> float:
        """Distance [m] from xy to the nearest point of the whole path."""
        return float(np.sqrt(((self.points[:, :2] - xy) ** 2).sum(axis=1).min()))

    def trajectory(self, s0: float, steps: int, dt_s: float, stop_s: float | None = None) -> np.ndarray:
        """Reference [x, y, yaw, speed] (steps, 4) at times dt, 2 dt, ... from progress s0.

        Progress advances along the speed profile (midpoint rule); yaw is continuous. ``stop_s``: the
        reference stops there instead of at the goal (braking at the same deceleration).
        """
        s_k, v_k = [0.0] * steps, [0.0] * (steps + 1)  # progress and speed at dt, 2 dt, ...; v_k[k]: at s_k[k - 1]
        s = s0
        length = self.length_m if stop_s is None else min(max(stop_s, s0), self.length_m)
        v_ref, two_a, sqrt = self.speed_mps, 2 * self.decel_mps2, math.sqrt
        v_k[0] = min(v_ref, sqrt(two_a * max(length - s, 0.0)))
        for k in range(steps):  # scalar speed profile: v(s) = min(v_ref, sqrt(2 a (L - s))), as speed_at
            s_mid = s + 0.5 * dt_s * v_k[k]
            v_mid = min(v_ref, sqrt(two_a * max(length - s_mid, 0.0)))
            s = min(s + dt_s * v_mid, length)
            if length - s < 1e-3:
                s = length
            s_k[k] = s
            v_k[k + 1] = min(v_ref, sqrt(two_a * max(length - s, 0.0)))
        out = np.empty((steps, 4))
        out[:, :3] = self.pose_at(np.array(s_k))
        out[:, 3] = v_k[1:]
        return out


class ProgressTracker:
    """Arc-length progress of one vehicle along its path, updated from measured positions.

    Projection is searched in a window around the previous progress (behind by ``back_m``, ahead
    by what the vehicle can drive since the last update), so a path that passes near itself
    cannot make the progress jump. The result depends only on the sequence of positions: every
    agent that sees the same states computes the same progress.
    """

    def __init__(self, path: ReferencePath, max_speed_mps: float, back_m: float = 0.1):
        self.path = path
        self.max_speed_mps = max_speed_mps
        self.back_m = back_m
        self.s: float | None = None
        self.t_s: float | None = None

    def update(self, xy: np.ndarray, t_s: float) -> float:
        if self.s is None or self.t_s is None:
            self.s = self.path.project(np.asarray(xy), 0.0, 0.3)
        else:
            ahead = self.max_speed_mps * max(t_s - self.t_s, 0.0) + 0.05
            self.s = self.path.project(np.asarray(xy), self.s - self.back_m, self.s + ahead)
        self.t_s = t_s
        return self.s

    @property
    def xy(self) -> np.ndarray:
        """The position (2,) [m] on the path at the progress (the start before the first update): the last path point
        at that arc length (the progress always is a path point's), which is exactly what :meth:`ReferencePath.xy_at`
        interpolates there, without its cost."""
        s = self.s or 0.0
        j = bisect.bisect_right(self.path.arc_lengths, s) - 1
        if j < 0 or self.path.arc_lengths[j] != s:
            return np.array(self.path.xy_at(s))
        return self.path.points[j, :2]


@dataclass(frozen=True)
class Scenario:
    """Start and goal poses of every vehicle (ids follow the list order) and the area [m]."""

    area_m: tuple[float, float]
    starts: tuple[Pose, ...]
    goals: tuple[Pose, ...]
    approach_m: float = 0.0
    seed: int | None = None
    source: str = "formation"

    @property
    def n(self) -> int:
        return len(self.starts)

    def paths(self, cfg: Config) -> list[ReferencePath]:
        """Reference path of each vehicle: Dubins start -> (goal - approach along yaw), then straight."""
        return [_make_path(s, g, self.approach_m, cfg, self.area_m) for s, g in zip(self.starts, self.goals)]

    def to_dict(self) -> dict[str, Any]:
        return {"area_m": list(self.area_m), "approach_m": self.approach_m, "seed": self.seed, "source": self.source,
                "vehicles": [{"start": list(s), "goal": list(g)} for s, g in zip(self.starts, self.goals)]}

    @staticmethod
    def from_dict(d: dict[str, Any]) -> Scenario:
        return Scenario(area_m=tuple(d["area_m"]), starts=tuple(tuple(v["start"]) for v in d["vehicles"]),
                        goals=tuple(tuple(v["goal"]) for v in d["vehicles"]), approach_m=float(d.get("approach_m", 0.0)),
                        seed=d.get("seed"), source=d.get("source", "file"))


def _make_path(start: Pose, goal: Pose, approach_m: float, cfg: Config,
               area_m: tuple[float, float] | None = None, word: int = 0) -> ReferencePath:
    """The reference path start -> goal: the ``word``-th shortest Dubins path to the point ``approach_m``
    before the goal, then straight into it."""
    sc = cfg.scenario
    pre_goal = (goal[0] - approach_m * math.cos(goal[2]), goal[1] - approach_m * math.sin(goal[2]), goal[2])
    pts = dubins.sample(dubins.all_paths(start, pre_goal, sc.turning_radius_m)[word], 0.01)
    if approach_m > 0:
        n = max(2, math.ceil(approach_m / 0.01) + 1)
        t = np.linspace(0.0, approach_m, n)[1:]
        straight = np.stack([pre_goal[0] + t * math.cos(goal[2]), pre_goal[1] + t * math.sin(goal[2]),
                             np.full_like(t, pts[-1, 2]), pts[-1, 3] + t], axis=1)
        pts = np.vstack([pts, straight])
    return ReferencePath(pts, sc.reference_speed_mps, sc.reference_deceleration_mps2, area_m)


def formation_goals(n: int, cfg: Config) -> list[Pose]:
    """Goals side by side near the top, facing +y; more rows below if one row would be too tight."""
    sc = cfg.scenario
    width = sc.area_m[0] - 2 * sc.goal_margin_m
    min_spacing = cfg.controller.safety_distance_m + cfg.controller.safety_margin_m + 0.03
    per_row = max(1, int(width / min_spacing) + 1)
    rows = math.ceil(n / per_row)
    goals: list[Pose] = []
    left = n
    spacing = 0.0
    for r in range(rows):
        m = math.ceil(left / (rows - r))
        if r == 0:
            # one row: at most goal_spacing_m apart; more rows: the whole width, for room to pass and park
            spacing = (min(sc.goal_spacing_m, width / (m - 1)) if rows == 1 else width / (m - 0.5)) if m > 1 else 0.0
            x0 = sc.area_m[0] / 2 - spacing * (m - 1 + (0.5 if rows > 1 else 0.0)) / 2
        # rows below the first are shifted by half a spacing, so that a vehicle bound for a row above
        # drives through a gap instead of through a goal of the rows below
        shift = spacing / 2 if r % 2 else 0.0
        goals += [(x0 + shift + spacing * k, sc.goal_y_m - 0.5 * r, math.pi / 2) for k in range(m)]
        left -= m
    return goals


def assign_goals(starts: list[Pose], goals: list[Pose]) -> list[Pose]:
    """Goal per start: the starts nearest the formation take its far (top) row, left to right by x.

    The vehicles with the shortest way take the row that the others must pass, so they tend to be
    parked before the others arrive below them; within a row, the x order avoids crossings.
    """
    n = len(starts)
    rows = sorted({g[1] for g in goals}, reverse=True)
    by_height = sorted(range(n), key=lambda k: (-starts[k][1], starts[k][0]))
    assigned: list[Pose] = [goals[0]] * n
    taken = 0
    for y in rows:
        row_goals = sorted((g for g in goals if g[1] == y), key=lambda g: g[0])
        group = sorted(by_height[taken:taken + len(row_goals)], key=lambda k: starts[k][0])
        for vi, g in zip(group, row_goals):
            assigned[vi] = g
        taken += len(row_goals)
    return assigned


def _paths_by_length(start: Pose, goal: Pose, cfg: Config, area_m: tuple[float, float]) -> Iterator[ReferencePath]:
    """Every Dubins reference path start -> goal (with the final approach, ``scenario.approach_m``), shortest first."""
    sc = cfg.scenario
    pre_goal = (goal[0] - sc.approach_m * math.cos(goal[2]), goal[1] - sc.approach_m * math.sin(goal[2]), goal[2])
    for word in range(len(dubins.all_paths(start, pre_goal, sc.turning_radius_m))):
        yield _make_path(start, goal, sc.approach_m, cfg, area_m, word)


def _inside(points: np.ndarray, area: tuple[float, float], margin: float) -> bool:
    return bool((points[:, 0] >= margin).all() and (points[:, 0] <= area[0] - margin).all()
                and (points[:, 1] >= margin).all() and (points[:, 1] <= area[1] - margin).all())


def formation(n: int, seed: int, cfg: Config) -> Scenario:
    """Seeded random formation scenario with n vehicles; raises ConfigError if it cannot be drawn."""
    if n < 1:
        raise ConfigError(f"--vehicles: expected at least 1 vehicle, got {n}")
    sc = cfg.scenario
    goals = formation_goals(n, cfg)
    if min(g[1] for g in goals) - sc.approach_m <= sc.start_band_top_m:
        raise ConfigError(f"{n} vehicles: the formation rows reach into the start band (y < {sc.start_band_top_m} m)")
    rng = np.random.default_rng(seed)
    lo = np.array([sc.start_margin_m, sc.start_margin_m])
    hi = np.array([sc.area_m[0] - sc.start_margin_m, sc.start_band_top_m])
    if (hi <= lo).any():
        raise ConfigError("scenario: the start band is empty (check area_m, start_margin_m, start_band_top_m)")

    def draw(existing: list[Pose]) -> Pose:
        for _ in range(10000):
            xy = rng.uniform(lo, hi)
            if all(math.hypot(xy[0] - p[0], xy[1] - p[1]) >= sc.min_start_separation_m for p in existing):
                return (float(xy[0]), float(xy[1]), float(rng.uniform(-math.pi, math.pi)))
        raise ConfigError(f"{n} vehicles do not fit into the start band with separation {sc.min_start_separation_m} m")

    starts: list[Pose] = []
    for _ in range(n):
        starts.append(draw(starts))
    for _attempt in range(2000):
        assigned = assign_goals(starts, goals)
        bad = [k for k in range(n) if not _inside(_make_path(starts[k], assigned[k], sc.approach_m, cfg).points,
                                                      sc.area_m, sc.path_margin_m)]
        if not bad:
            return Scenario(area_m=tuple(sc.area_m), starts=tuple(starts), goals=tuple(assigned),
                            approach_m=sc.approach_m, seed=seed, source="formation")
        k = bad[0]
        others = starts[:k] + starts[k + 1:]
        starts[k] = draw(others)
    raise ConfigError(f"could not draw {n} start poses whose reference paths stay inside the area")


def _pose(value: Any, where: str) -> Pose:
    if not isinstance(value, list) or len(value) != 3 or not all(
            isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in value):
        raise ConfigError(f"{where}: expected [x_m, y_m, yaw_rad] (three numbers), got {value!r}")
    return (float(value[0]), float(value[1]), float(value[2]))


def load_scenario(path: str | Path, cfg: Config) -> Scenario:
    """Read a scenario TOML file (``area`` optional, ``[[vehicles]]`` with ``start`` and ``goal``)."""
    p = Path(path)
    data = read_toml(p, "scenario file")
    unknown = set(data) - {"area", "vehicles"}
    if unknown:
        raise ConfigError(f"scenario file {p}: unknown key(s) {', '.join(sorted(unknown))}; expected area, vehicles")
    area = data.get("area", list(cfg.scenario.area_m))
    if (not isinstance(area, list) or len(area) != 2 or not all(isinstance(a, (int, float)) and not isinstance(a, bool)
                                                              and math.isfinite(a) and a > 0 for a in area)):
        raise ConfigError(f"scenario file {p}: area: expected [width_m, height_m] (two positive numbers), got {area!r}")
    vehicles = data.get("vehicles")
    if not isinstance(vehicles, list) or not vehicles:
        raise ConfigError(f"scenario file {p}: expected at least one [[vehicles]] table with start and goal")
    starts, goals = [], []
    for k, v in enumerate(vehicles):
        where = f"scenario file {p}: vehicles[{k}]"
        if not isinstance(v, dict) or set(v) != {"start", "goal"}:
            raise ConfigError(f"{where}: expected exactly the keys start and goal")
        starts.append(_pose(v["start"], f"{where}.start"))
        goals.append(_pose(v["goal"], f"{where}.goal"))
    area_t = (float(area[0]), float(area[1]))
    for k, (s, g) in enumerate(zip(starts, goals)):
        for name, pose in (("start", s), ("goal", g)):
            if not (0 <= pose[0] <= area_t[0] and 0 <= pose[1] <= area_t[1]):
                raise ConfigError(f"scenario file {p}: vehicles[{k}].{name} ({pose[0]}, {pose[1]}) lies outside the "
                                  f"area [0, {area_t[0]}] x [0, {area_t[1]}]")
    d_safe = cfg.controller.safety_distance_m
    for name, poses in (("start", starts), ("goal", goals)):
        for a in range(len(poses)):
            for b in range(a + 1, len(poses)):
                dist = math.hypot(poses[a][0] - poses[b][0], poses[a][1] - poses[b][1])
                if dist < d_safe:
                    raise ConfigError(f"scenario file {p}: vehicles[{a}] and vehicles[{b}] {name} poses are {dist:.3f} m "
                                      f"apart, closer than the safety distance {d_safe} m")
    scenario = Scenario(area_m=area_t, starts=tuple(starts), goals=tuple(goals), approach_m=0.0, seed=None,
                        source=str(p))
    for k, path in enumerate(scenario.paths(cfg)):
        if not _inside(path.points, area_t, 0.0):
            out = path.points[np.argmax(np.maximum.reduce([-path.points[:, 0], path.points[:, 0] - area_t[0],
                                                           -path.points[:, 1], path.points[:, 1] - area_t[1]]))]
            raise ConfigError(f"scenario file {p}: vehicles[{k}]'s reference path (Dubins, turning radius "
                              f"{cfg.scenario.turning_radius_m} m) leaves the area [0, {area_t[0]}] x [0, {area_t[1]}] "
                              f"at ({out[0]:.3f}, {out[1]:.3f}); move the start or goal inward or turn it")
    return scenario


class FleetReferences:
    """Progress trackers for every vehicle of a scenario; the references every controller uses.

    With ``replan`` (the controllers', not the metrics'): a vehicle that has stood still at the end of
    its path but outside the goal tolerance for ``scenario.replan_after_s`` gets a new reference path
    from where it stands to its goal (the shortest Dubins path, with the final approach, that stays
    inside the area): resting beside the goal is a local minimum of the tracking cost that forward driving cannot
    leave otherwise; so does a vehicle farther than ``scenario.replan_off_path_m`` from its path at its
    progress. A vehicle whose goal is a side of a gap that another has yet to pass waits for it (:meth:`_yield`).
    All of it depends only on the states seen, so every agent derives the same.
    """

    def __init__(self, paths: list[ReferencePath], max_speed_mps: float, replan: Config | None = None):
        self.paths = list(paths)
        self.trackers = [ProgressTracker(p, max_speed_mps) for p in paths]
        self.max_speed_mps = max_speed_mps
        self.replan = replan
        self._still_since: list[float | None] = [None] * len(paths)
        self.replans = 0
        # vehicle -> the vehicles it waits for (they must pass through a gap beside its goal), and where its
        # reference stops meanwhile (:meth:`_yield`)
        self.waits_for: dict[int, tuple[int, ...]] = {}
        self.stop_s: dict[int, float] = {}
        self._moved_at: dict[int, float] = {}  # vehicle -> when its progress last grew by 5 cm ...
        self._moved_from: dict[int, float] = {}  # ... and from where
        self._near_cache: dict[int, tuple[ReferencePath, np.ndarray]] = {}  # vehicle -> (its path, :meth:`_gaps_ahead`)
        # (waiting, waited for) -> (their paths, the points computed from, residue -> :meth:`_last_near`)
        self._pair_cache: dict[tuple[int, int], tuple[ReferencePath, ReferencePath, int, int, dict[int, np.ndarray]]] = {}
        if replan is not None and replan.scenario.start_head_on_m > 0:
            self._untangle_starts()

    def _untangle_starts(self) -> None:
        """In id order, a vehicle whose path's first ``scenario.start_head_on_m`` meet the first stretch of a smaller id's
        path head-on (closer than ``start_head_on_clearance_m``, more than 120 degrees apart, at points both reach within
        ``start_head_on_lag_m`` of each other) takes the shortest of its other Dubins paths (inside the area, at most
        ``start_head_on_detour_m`` longer) that meet the fewest, if that is fewer. Two forward-only vehicles that start
        turning towards each other on nearly the same circle stop nose to nose, and neither can leave (docs/results.md
        §27). Only from the paths' starts: where the references are built."""
        sc = self.replan.scenario  # type: ignore[union-attr]

        def first(path: ReferencePath) -> np.ndarray:
            return path.points[:bisect.bisect_right(path.arc_lengths, sc.start_head_on_m):4]

        def tangles(a: np.ndarray, before: list[np.ndarray]) -> int:  # how many of the paths before it a meets head-on
            count = 0
            for b in before:
                meet = closer_than(a[:, :2], b[:, :2], sc.start_head_on_clearance_m)
                meet &= np.cos(np.subtract.outer(a[:, 2], b[:, 2])) < -0.5
                meet &= np.abs(np.subtract.outer(a[:, 3], b[:, 3])) < sc.start_head_on_lag_m
                count += bool(meet.any())
            return count

        chosen: list[np.ndarray] = []
        for j, tr in enumerate(self.trackers):
            path = tr.path
            worst = tangles(first(path), chosen)
            if worst:
                area = path.area_m or sc.area_m
                start, goal = tuple(path.points[0, :3]), tuple(path.points[-1, :3])
                others = _paths_by_length(start, goal, self.replan, area)  # type: ignore[arg-type]
                for other in itertools.islice(others, 1, None):  # the shortest is its path
                    if other.length_m > tr.path.length_m + sc.start_head_on_detour_m:
                        break  # the words come shortest first
                    count = tangles(first(other), chosen) if _inside(other.points, area, sc.path_margin_m) else worst
                    if count < worst:
                        path, worst = other, count
                    if not worst:
                        break
                if path is not tr.path:
                    self.paths[j], self.trackers[j] = path, ProgressTracker(path, self.max_speed_mps)
            chosen.append(first(path))

    def update(self, states: np.ndarray, t_s: float) -> np.ndarray:
        """Update every tracker from states (N, >=2); returns the progress (N,) [m]."""
        progress = np.array([tr.update(states[j, :2], t_s) for j, tr in enumerate(self.trackers)])
        if self.replan is not None and states.shape[1] >= 4:
            for j in range(len(self.trackers)):
                if self._replan_one(j, states[j], t_s):
                    progress[j] = self.trackers[j].update(states[j, :2], t_s)
            sc = self.replan.scenario
            self._yield(sc.yield_clearance_m, sc.yield_patience_s, t_s)
        return progress

    def _yield(self, clearance_m: float, patience_s: float, t_s: float) -> None:
        """Who waits for whom, and where (``waits_for``, ``stop_s``).

        A vehicle parked at its goal cannot back out of the way, and two parked vehicles closer than twice
        ``clearance_m`` close the gap between them (the rows of a dense formation). So vehicle j waits for q
        while the rest of q's path (from q's progress on) passes through such a gap beside j's goal (within
        ``clearance_m`` of j's goal and of another one): j's reference stops 5 cm before the stretch of its
        path up to its goal that comes that close to the rest of q's path, and moves on as q drives on. (One parked
        vehicle on q's way does not stop q: the OCP plans around it.) Of two vehicles that would wait for each
        other the larger id waits; a cycle of waits is cut at its smallest id (who then waits for nobody in it);
        nobody waits for a vehicle whose progress did not grow by 5 cm for ``patience_s`` (it is stuck
        elsewhere). The result depends only on the progress, so every agent derives the same."""
        self.waits_for, self.stop_s = {}, {}
        n = len(self.trackers)
        if clearance_m <= 0 or n < 2:
            return
        for q, tr in enumerate(self.trackers):  # a vehicle that makes no progress is not waited for
            if q not in self._moved_at or (tr.s or 0.0) >= self._moved_from[q] + 0.05:
                self._moved_at[q], self._moved_from[q] = t_s, tr.s or 0.0
        at = [bisect.bisect_left(tr.path.arc_lengths, (tr.s or 0.0) - 1e-9) for tr in self.trackers]  # progress' point
        blocks = np.zeros((n, n), dtype=bool)  # blocks[j, q]: j's goal is a side of a gap that q has yet to pass
        for q in range(n):
            gaps = self._gaps_ahead(q, clearance_m)
            if at[q] < gaps.shape[1] and t_s - self._moved_at.get(q, t_s) <= patience_s:
                blocks[:, q] = gaps[:, at[q]]
        ids = np.arange(n)
        wait = blocks & ~(blocks.T & (ids[:, None] < ids[None]))
        edges = {j: set(np.flatnonzero(wait[j]).tolist()) for j in range(n) if wait[j].any()}
        _cut_cycles(edges)
        back_m = 0.05
        for j, qs in sorted(edges.items()):
            if not qs:
                continue
            tr = self.trackers[j]
            s_j = tr.s or 0.0
            ahead = tr.path.points[at[j]:]  # j's path from its progress on
            near = np.zeros(len(ahead), dtype=bool)
            for q in qs:  # within the clearance of every 4th point of q's path from q's progress on
                near |= self._last_near(j, q, clearance_m, at[j], at[q]) >= at[q]
            # the stretch up to the goal that is near the rest of the others' paths: j stops just before it, so that
            # where it waits does not narrow their way (where it drives before is ordinary traffic, which the OCP
            # resolves)
            clear = np.flatnonzero(~near)
            stop = float(ahead[clear[-1] + 1, 3]) if len(clear) and clear[-1] + 1 < len(ahead) else s_j
            self.waits_for[j] = tuple(sorted(qs))
            self.stop_s[j] = max(s_j, stop - back_m)

    def _last_near(self, j: int, q: int, clearance_m: float, from_j: int, from_q: int) -> np.ndarray:
        """(K_j - from_j,) int: for each point i >= from_j of j's path, the last point k = from_q (mod 4), k >= from_q,
        of q's path within ``clearance_m`` of it (-1: none): point i is near every 4th point of q's path from point
        from_q on exactly when its entry is >= from_q. Each of the four residues is computed when first asked for (so
        no step pays for more than one), and kept while both paths stay and neither progress point goes back behind
        where it was computed from (progress grows, but for its small look back)."""
        pj, pq = self.trackers[j].path, self.trackers[q].path
        cached = self._pair_cache.get((j, q))
        if cached is None or cached[0] is not pj or cached[1] is not pq or from_j < cached[2] or from_q < cached[3]:
            cached = self._pair_cache[(j, q)] = (pj, pq, from_j, from_q, {})
        _, _, j0, q0, last = cached
        r = from_q % 4
        if r not in last:
            k0 = q0 + (r - q0) % 4  # the first point k >= q0 with k = r (mod 4)
            a, b = pj.points[j0:, :2], pq.points[k0::4, :2]
            column = np.full(len(a), -1, dtype=np.int64)
            rows = max(1, 8192 // max(len(b), 1))  # blocks of rows: temporaries that fresh pages need not back
            for i in range(0, len(a) if len(b) else 0, rows):
                near = closer_than(a[i:i + rows], b, clearance_m)
                at_end = len(b) - 1 - np.argmax(near[:, ::-1], axis=1)  # the last point within the clearance
                column[i:i + rows] = np.where(near.any(axis=1), k0 + 4 * at_end, -1)
            last[r] = column
        return last[r][from_j - j0:]

    def _gaps_ahead(self, q: int, clearance_m: float) -> np.ndarray:
        """(N, K) bool: [j, i] whether one of every 4th point of vehicle q's path from point i on lies in a gap
        beside j's goal (within ``clearance_m`` of j's goal, never q's own, and of another goal), kept until q's path
        changes: what :meth:`_yield` asks of the rest of q's path, looked up."""
        path = self.trackers[q].path
        cached = self._near_cache.get(q)
        if cached is None or cached[0] is not path:
            goals = np.array([tr.path.points[-1, :2] for tr in self.trackers])
            near = np.hypot(*(path.points[None, :, :2] - goals[:, None]).transpose(2, 0, 1)) < clearance_m
            near[q] = False
            in_gap = near & (near.sum(axis=0) >= 2)
            ahead = np.zeros_like(in_gap)
            for r in range(4):  # from i on, every 4th: or-accumulated backwards over each residue class
                ahead[:, r::4] = np.logical_or.accumulate(in_gap[:, r::4][:, ::-1], axis=1)[:, ::-1]
            cached = self._near_cache[q] = (path, ahead)
        return cached[1]

    def _rested_beside_goal(self, j: int, state: np.ndarray, t_s: float) -> bool:
        """Vehicle j has stood at the end of its path, outside the goal tolerance, for ``scenario.replan_after_s``."""
        sc = self.replan.scenario  # type: ignore[union-attr]
        tr = self.trackers[j]
        goal = tr.path.points[-1, :3]
        off = math.hypot(state[0] - goal[0], state[1] - goal[1]) > sc.goal_tolerance_m or \
            abs(math.remainder(state[2] - goal[2], 2 * math.pi)) > sc.goal_tolerance_rad
        resting = (tr.s or 0.0) >= tr.path.length_m - 0.05 and abs(state[3]) < 0.01
        if not (off and resting):
            self._still_since[j] = None
            return False
        if self._still_since[j] is None:
            self._still_since[j] = t_s
        return sc.replan_after_s > 0 and t_s - self._still_since[j] >= sc.replan_after_s

    def _replan_one(self, j: int, state: np.ndarray, t_s: float) -> bool:
        sc = self.replan.scenario  # type: ignore[union-attr]
        tr = self.trackers[j]
        goal = tr.path.points[-1, :3]
        lost = sc.replan_off_path_m > 0 and \
            math.hypot(*(state[:2] - tr.xy)) > sc.replan_off_path_m
        if not lost and not self._rested_beside_goal(j, state, t_s):
            return False
        self._still_since[j] = None
        area = tr.path.area_m or sc.area_m
        here = (float(state[0]), float(state[1]), float(state[2]))
        inside = (p for p in _paths_by_length(here, tuple(goal), self.replan, area)  # type: ignore[arg-type]
                  if _inside(p.points, area, sc.path_margin_m))
        path = next(inside, None)  # the shortest that stays inside the area
        if path is None:
            return False
        self.trackers[j] = ProgressTracker(path, self.max_speed_mps)
        self.replans += 1
        return True

    def digest(self) -> int:
        """A 63-bit digest (> 0) of everything the next :meth:`update` starts from: each vehicle's path, progress and
        time of the last update, the timers and who waits for whom. Two agents with the same digest that see the same
        state list derive the same references (an agent that missed a state list can derive other ones from then
        on)."""
        h = hashlib.blake2b(digest_size=8)
        for j, tr in enumerate(self.trackers):
            h.update(tr.path.digest)
            h.update(np.array([_nan(tr.s), _nan(tr.t_s), _nan(self._still_since[j]), _nan(self._moved_at.get(j)),
                               _nan(self._moved_from.get(j)), _nan(self.stop_s.get(j))], dtype=float).tobytes())
            h.update(np.array(self.waits_for.get(j, ()), dtype=np.int64).tobytes() + b"|")
        return int.from_bytes(h.digest(), "little") >> 1 | 1

    def trajectory(self, j: int, steps: int, dt_s: float) -> np.ndarray:
        """Reference (steps, 4) [x, y, yaw, v] of vehicle j from its current progress (stopping where it
        waits for another vehicle, if it does)."""
        tr = self.trackers[j]
        return tr.path.trajectory(tr.s or 0.0, steps, dt_s, self.stop_s.get(j))


def _nan(x: float | None) -> float:
    return math.nan if x is None else float(x)


def _cut_cycles(edges: dict[int, set[int]]) -> None:
    """Remove waits until none is part of a cycle: while a cycle exists, its smallest vertex stops waiting for the
    next one on it. Deterministic (the same edges give the same result)."""
    while True:
        cycle = _find_cycle(edges)
        if cycle is None:
            return
        k = cycle.index(min(cycle))
        edges[cycle[k]].discard(cycle[(k + 1) % len(cycle)])


def _find_cycle(edges: dict[int, set[int]]) -> list[int] | None:
    """A cycle of the directed graph (vertices in order), or None; vertices and successors visited in id order."""
    state: dict[int, int] = {}  # 1: on the stack, 2: done
    for root in sorted(edges):
        if state.get(root):
            continue
        stack, path = [(root, iter(sorted(edges.get(root, ()))))], [root]
        state[root] = 1
        while stack:
            v, it = stack[-1]
            w = next(it, None)
            if w is None:
                state[v] = 2
                stack.pop()
                path.pop()
            elif state.get(w) == 1:
                return path[path.index(w):]
            elif not state.get(w):
                state[w] = 1
                stack.append((w, iter(sorted(edges.get(w, ())))))
                path.append(w)
    return None
