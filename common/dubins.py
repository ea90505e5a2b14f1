"""Dubins paths: shortest curvature-bounded paths between two poses (forward driving only).

A path is three segments of the words LSL, RSR, LSR, RSL, RLR, LRL (L/R: arc of radius
``radius_m`` turning left/right, S: straight). :func:`shortest_path` tries all six and returns the
shortest; :func:`sample` turns it into points spaced at most ``step_m`` apart.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

_TWO_PI = 2 * math.pi


def _mod2pi(a: float) -> float:
    return a - _TWO_PI * math.floor(a / _TWO_PI)


@dataclass(frozen=True)
class DubinsPath:
    """Start pose (x, y, yaw), the word, segment lengths (normalized by the radius) and radius [m]."""

    start: tuple[float, float, float]
    word: str
    segments: tuple[float, float, float]
    radius_m: float

    @property
    def length_m(self) -> float:
        return sum(self.segments) * self.radius_m


def _words(alpha: float, beta: float, d: float) -> dict[str, tuple[float, float, float] | None]:
    sa, sb, ca, cb = math.sin(alpha), math.sin(beta), math.cos(alpha), math.cos(beta)
    cab = math.cos(alpha - beta)
    out: dict[str, tuple[float, float, float] | None] = {}
    # LSL
    p2 = 2 + d * d - 2 * cab + 2 * d * (sa - sb)
    if p2 >= 0:
        tmp = math.atan2(cb - ca, d + sa - sb)
        out["LSL"] = (_mod2pi(tmp - alpha), math.sqrt(p2), _mod2pi(beta - tmp))
    # RSR
    p2 = 2 + d * d - 2 * cab + 2 * d * (sb - sa)
    if p2 >= 0:
        tmp = math.atan2(ca - cb, d - sa + sb)
        out["RSR"] = (_mod2pi(alpha - tmp), math.sqrt(p2), _mod2pi(tmp - beta))
    # LSR
    p2 = -2 + d * d + 2 * cab + 2 * d * (sa + sb)
    if p2 >= 0:
        p = math.sqrt(p2)
        tmp = math.atan2(-ca - cb, d + sa + sb) - math.atan2(-2.0, p)
        out["LSR"] = (_mod2pi(tmp - alpha), p, _mod2pi(tmp - _mod2pi(beta)))
    # RSL
    p2 = d * d - 2 + 2 * cab - 2 * d * (sa + sb)
    if p2 >= 0:
        p = math.sqrt(p2)
        tmp = math.atan2(ca + cb, d - sa - sb) - math.atan2(2.0, p)
        out["RSL"] = (_mod2pi(alpha - tmp), p, _mod2pi(beta - tmp))
    # RLR
    tmp = (6.0 - d * d + 2 * cab + 2 * d * (sa - sb)) / 8.0
    if abs(tmp) <= 1:
        p = _mod2pi(_TWO_PI - math.acos(tmp))
        t = _mod2pi(alpha - math.atan2(ca - cb, d - sa + sb) + p / 2.0)
        out["RLR"] = (t, p, _mod2pi(alpha - beta - t + p))
    # LRL
    tmp = (6.0 - d * d + 2 * cab + 2 * d * (sb - sa)) / 8.0
    if abs(tmp) <= 1:
        p = _mod2pi(_TWO_PI - math.acos(tmp))
        t = _mod2pi(-alpha - math.atan2(ca - cb, d + sa - sb) + p / 2.0)
        out["LRL"] = (t, p, _mod2pi(_mod2pi(beta) - alpha - t + p))
    return out


def all_paths(start: tuple[float, float, float], goal: tuple[float, float, float], radius_m: float) -> list[DubinsPath]:
    """Every feasible Dubins word from start to goal, shortest first."""
    dx, dy = goal[0] - start[0], goal[1] - start[1]
    d = math.hypot(dx, dy) / radius_m
    theta = _mod2pi(math.atan2(dy, dx)) if d > 1e-12 else 0.0
    alpha, beta = _mod2pi(start[2] - theta), _mod2pi(goal[2] - theta)
    paths = [DubinsPath(tuple(start), w, seg, radius_m) for w, seg in _words(alpha, beta, d).items() if seg]
    return sorted(paths, key=lambda p: p.length_m)


def shortest_path(start: tuple[float, float, float], goal: tuple[float, float, float], radius_m: float) -> DubinsPath:
    """The shortest Dubins path from start (x, y, yaw) to goal (x, y, yaw) with turning radius radius_m."""
    return all_paths(start, goal, radius_m)[0]


def sample(path: DubinsPath, step_m: float = 0.01) -> np.ndarray:
    """Points (K, 4) as [x, y, yaw, s] along the path, spaced at most step_m, ends included."""
    r = path.radius_m
    x, y, yaw = path.start
    pts = [(x, y, yaw, 0.0)]
    s_total = 0.0
    for kind, seg in zip(path.word, path.segments):
        length = seg * r
        n = max(1, math.ceil(length / step_m))
        x0, y0, yaw0 = x, y, yaw
        for k in range(1, n + 1):
            s = length * k / n
            if kind == "S":
                x, y, yaw = x0 + s * math.cos(yaw0), y0 + s * math.sin(yaw0), yaw0
            else:
                sign = 1.0 if kind == "L" else -1.0
                yaw = yaw0 + sign * s / r
                x = x0 + sign * r * (math.sin(yaw) - math.sin(yaw0))
                y = y0 - sign * r * (math.cos(yaw) - math.cos(yaw0))
            pts.append((x, y, yaw, s_total + s))
        s_total += length
    return np.array(pts)
