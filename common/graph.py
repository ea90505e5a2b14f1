"""The coupling graph (DESIGN.md §3.6): symmetric, deterministic, distance based, bounded degree.

Every agent computes the graph from the same broadcast vehicle states, so all agents derive the
same graph without talking about it. Candidate pairs are the pairs closer than ``radius_m``; they
are taken nearest first (ties broken by the ids) and kept while both ends have fewer than
``max_degree`` neighbours. The result is symmetric by construction and a pure function of the
positions.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass
from functools import cached_property

import numpy as np


@dataclass(frozen=True)
class CouplingGraph:
    """Undirected graph over vehicle indices 0..n-1; ``edges`` holds pairs (i, j) with i < j."""

    n: int
    edges: frozenset[tuple[int, int]]

    @cached_property
    def _adjacency(self) -> tuple[tuple[int, ...], ...]:
        adj: list[list[int]] = [[] for _ in range(self.n)]
        for i, j in self.edges:
            adj[i].append(j)
            adj[j].append(i)
        return tuple(tuple(sorted(a)) for a in adj)

    def neighbours(self, i: int) -> tuple[int, ...]:
        return self._adjacency[i]

    def subgraph_nodes(self, i: int) -> tuple[int, ...]:
        """V_i: agent i and its neighbours, sorted."""
        return tuple(sorted((i, *self._adjacency[i])))

    def subgraph_edges(self, i: int) -> tuple[tuple[int, int], ...]:
        """E_i: every coupling edge among V_i, sorted."""
        nodes = set(self.subgraph_nodes(i))
        return tuple(sorted(e for e in self.edges if e[0] in nodes and e[1] in nodes))

    def component(self, i: int) -> tuple[int, ...]:
        """The connected component that contains i, sorted."""
        return tuple(sorted(self._distances(i)))

    def _distances(self, i: int) -> dict[int, int]:
        dist = {i: 0}
        queue = deque([i])
        while queue:
            a = queue.popleft()
            for b in self._adjacency[a]:
                if b not in dist:
                    dist[b] = dist[a] + 1
                    queue.append(b)
        return dist

    def component_diameter(self, i: int) -> int:
        """Largest hop distance between two members of i's component (0 for an isolated vertex)."""
        return max(max(self._distances(a).values()) for a in self.component(i))


def coupling_graph(positions: np.ndarray, radius_m: float, max_degree: int,
                   active: np.ndarray | None = None) -> CouplingGraph:
    """Graph over positions (N, 2): nearest-first pairs within radius_m, each degree <= max_degree.

    Vehicles with ``active`` False (no agent controls them) get no edges.
    """
    positions = np.asarray(positions, dtype=float)
    n = len(positions)
    live = np.ones(n, dtype=bool) if active is None else np.asarray(active, dtype=bool)
    candidates = []
    for i in range(n):
        for j in range(i + 1, n):
            if not (live[i] and live[j]):
                continue
            d = float(np.hypot(*(positions[i] - positions[j])))
            if d < radius_m:
                candidates.append((d, i, j))
    candidates.sort()
    degree = [0] * n
    edges = set()
    for _, i, j in candidates:
        if degree[i] < max_degree and degree[j] < max_degree:
            edges.add((i, j))
            degree[i] += 1
            degree[j] += 1
    return CouplingGraph(n, frozenset(edges))


def complete_graph(n: int) -> CouplingGraph:
    """Every vehicle coupled to every other (used by tests and the CMPC comparison)."""
    return CouplingGraph(n, frozenset((i, j) for i in range(n) for j in range(i + 1, n)))
