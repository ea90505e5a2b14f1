"""Vehicle footprint (rectangle centred at the CG position), collision test and distances."""

from __future__ import annotations

import numpy as np


def footprint_corners(x: float, y: float, yaw: float, length_m: float, width_m: float) -> np.ndarray:
    """Corners (4, 2) of the footprint rectangle centred at (x, y), rotated by yaw."""
    c, s = np.cos(yaw), np.sin(yaw)
    hl, hw = length_m / 2, width_m / 2
    local = np.array([[hl, hw], [-hl, hw], [-hl, -hw], [hl, -hw]])
    rot = np.array([[c, -s], [s, c]])
    return local @ rot.T + np.array([x, y])


def rectangles_overlap(a: np.ndarray, b: np.ndarray) -> bool:
    """Separating-axis test for two convex quadrilaterals given as corners (4, 2); touching counts as no overlap."""
    for poly in (a, b):
        for k in range(4):
            edge = poly[(k + 1) % 4] - poly[k]
            axis = np.array([-edge[1], edge[0]])
            pa, pb = a @ axis, b @ axis
            if pa.max() <= pb.min() or pb.max() <= pa.min():
                return False
    return True


def pairwise_distances(xy: np.ndarray) -> np.ndarray:
    """Centre distances (N, N) of positions xy (N, 2)."""
    d = xy[:, None, :] - xy[None, :, :]
    return np.sqrt((d**2).sum(-1))


def colliding_pairs(poses: np.ndarray, length_m: float, width_m: float, offset_m: float = 0.0) -> list[tuple[int, int]]:
    """Index pairs (i < j) whose footprints overlap; poses (N, >=3) as [x, y, yaw, ...]; each footprint's centre
    lies offset_m ahead of its pose."""
    n = len(poses)
    if offset_m:
        poses = np.array(poses[:, :3], dtype=float)
        poses[:, 0] += offset_m * np.cos(poses[:, 2])
        poses[:, 1] += offset_m * np.sin(poses[:, 2])
    if n < 2:
        return []
    dist = pairwise_distances(poses[:, :2])
    reach = np.hypot(length_m, width_m) + 2 * abs(offset_m)  # farther apart than the sum of the half diagonals: no overlap
    pairs = []
    for i in range(n):
        for j in range(i + 1, n):
            if dist[i, j] < reach:
                a = footprint_corners(*poses[i, :3], length_m, width_m)
                b = footprint_corners(*poses[j, :3], length_m, width_m)
                if rectangles_overlap(a, b):
                    pairs.append((i, j))
    return pairs


def polyline_lengths(xy: np.ndarray) -> np.ndarray:
    """The lengths (M,) [m] of polylines xy (M, K, 2)."""
    step = np.diff(xy, axis=1)
    return np.hypot(step[..., 0], step[..., 1]).sum(axis=1)


def min_distance_between_samples(a: np.ndarray, b: np.ndarray) -> float:
    """Smallest distance of two points moving linearly between matching samples a (T, 2), b (T, 2).

    Catches the corner cutting that sample-wise checks miss: two vehicles crossing at 1 m/s
    relative speed can be 0.25 m apart at two samples 0.2 s apart and 0.23 m apart in between.
    """
    return float(min_distances_between_samples(np.asarray(a)[None], np.asarray(b)[None])[0])


def min_distances_between_samples(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """:func:`min_distance_between_samples` of P pairs at once: a, b (P, T, 2) -> (P,)."""
    r0 = a[:, :-1] - b[:, :-1]
    dr = (a[:, 1:] - b[:, 1:]) - r0
    denom = (dr * dr).sum(axis=2)
    t = np.where(denom > 1e-15, np.clip(-(r0 * dr).sum(axis=2) / np.where(denom > 1e-15, denom, 1.0), 0.0, 1.0), 0.0)
    closest = r0 + t[..., None] * dr
    return np.sqrt((closest * closest).sum(axis=2)).min(axis=1)


def closer_than(a: np.ndarray, b: np.ndarray, limit_m: float) -> np.ndarray:
    """(len(a), len(b)) bool: ``np.hypot(a_i - b_k) < limit_m`` for points a (K, 2) and b (L, 2), exactly, at a fraction
    of its cost: from the squared distances, with ``np.hypot`` only where they are too close to the limit to tell."""
    dx, dy = np.subtract.outer(a[:, 0], b[:, 0]), np.subtract.outer(a[:, 1], b[:, 1])
    squared, limit2 = dx * dx + dy * dy, limit_m * limit_m
    near = squared < limit2
    unsure = np.abs(squared - limit2) <= 1e-9 * limit2 + 1e-300  # rounding is ~1e-16 of it: a wide band
    if unsure.any():
        near[unsure] = np.hypot(dx[unsure], dy[unsure]) < limit_m
    return near
