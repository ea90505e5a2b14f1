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


def colliding_pairs(poses: np.ndarray, length_m: float, width_m: float) -> list[tuple[int, int]]:
    """Index pairs (i < j) whose footprints overlap; poses (N, >=3) as [x, y, yaw, ...]."""
    n = len(poses)
    if n < 2:
        return []
    dist = pairwise_distances(poses[:, :2])
    reach = np.hypot(length_m, width_m)  # farther apart than the sum of the half diagonals: no overlap
    pairs = []
    for i in range(n):
        for j in range(i + 1, n):
            if dist[i, j] < reach:
                a = footprint_corners(*poses[i, :3], length_m, width_m)
                b = footprint_corners(*poses[j, :3], length_m, width_m)
                if rectangles_overlap(a, b):
                    pairs.append((i, j))
    return pairs
