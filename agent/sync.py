"""Synchronization of predictions (paper Alg. 2) with normalized weights: two rules.

Agent i holds a copy x_{i->j} of the plan of every j in V_i. For a fixed vehicle j the holders are
V_j, and agent i averages over the holders it can hear, S_ij = V_i ∩ V_j::

    x_{i->j} <- sum_{q in S_ij} a^j_{iq} x_{q->j}

The paper writes the coefficients as 1/w_{q->j}. We normalize them with the Metropolis rule on the
holder graph of j (nodes V_j, edges the coupling edges among them)::

    a^j_{iq} = 1 / (1 + max(d^j_i, d^j_q))   for q != i,   d^j_i = |S_ij| - 1
    a^j_{ii} = 1 - sum_{q != i} a^j_{iq}

The matrix (a^j) is symmetric and doubly stochastic, and the holder graph is connected (it
contains the star around j), so the iteration converges to the *arithmetic mean* of the holders'
initial copies: every prediction counts once, whatever the degrees. Each update is a convex
combination, so the spread of the copies of j never grows, even when some holders have stopped
(frozen copies lie inside the convex hull): that is what makes the distributed termination safe
(copies that were within tol of the owner's copy when it flagged stay within 2 tol of each other).

**Owner rule (default, ``controller.sync_rule = "owner"``).** Every holder of a copy of j is j's
neighbour, so vehicle j's own agent hears *all* copies of j. After the first message round j
averages them with uniform weights 1/|V_j| (the exact arithmetic mean) and sends it; after the
second round every other holder adopts j's copy (weight 1 on q = j, 0 elsewhere). These are
normalized weights of the same update form, chosen per round; the result is the arithmetic mean
the Metropolis iteration converges to, reached exactly (bit for bit) after two message rounds
instead of geometrically (measured: mean 14 rounds per step at 8 vehicles with Metropolis and
tolerance 5e-4), and no termination test is needed, which matters when every round costs a
network latency. Metropolis (with the flag-based distributed termination) stays available.

Angles: every copy of vehicle j starts from the same measured yaw and the OCP keeps yaw
continuous (never wrapped), so copies are averaged as real numbers; this is the circular mean
whenever the copies differ by less than pi, which :func:`unwrap_like` enforces for safety.
"""

from __future__ import annotations

import numpy as np

from common.graph import CouplingGraph
from common.model import YAW


def holders_heard(graph: CouplingGraph, i: int, j: int) -> tuple[int, ...]:
    """S_ij = V_i ∩ V_j: the holders of a copy of j whose copies agent i receives (i included)."""
    return tuple(sorted(set(graph.subgraph_nodes(i)) & set(graph.subgraph_nodes(j))))


def metropolis_weights(graph: CouplingGraph, i: int, j: int) -> dict[int, float]:
    """Coefficients a^j_{iq} for q in S_ij; they are positive and sum to 1."""
    s_ij = holders_heard(graph, i, j)
    d_i = len(s_ij) - 1
    weights = {}
    for q in s_ij:
        if q != i:
            d_q = len(holders_heard(graph, q, j)) - 1
            weights[q] = 1.0 / (1.0 + max(d_i, d_q))
    weights[i] = 1.0 - sum(weights.values())
    return weights


def owner_weights(graph: CouplingGraph, i: int, j: int, new_round: int) -> dict[int, float]:
    """Coefficients of the owner rule for agent i's copy of j in the update to round ``new_round``."""
    if i == j:
        if new_round == 1:
            holders = graph.subgraph_nodes(j)  # S_jj = V_j: the owner hears every copy
            return {q: 1.0 / len(holders) for q in holders}
        return {i: 1.0}  # the owner keeps the mean
    if new_round == 1:
        return {i: 1.0}  # wait for the owner's mean
    return {j: 1.0}  # adopt the owner's copy


def unwrap_like(copy: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """copy (..., 5) with its yaw shifted by multiples of 2 pi to lie within pi of reference's yaw."""
    out = np.array(copy, dtype=float)
    out[..., YAW] -= 2 * np.pi * np.round((out[..., YAW] - reference[..., YAW]) / (2 * np.pi))
    return out


def average(copies: dict[int, np.ndarray], weights: dict[int, float], own: int) -> np.ndarray:
    """Weighted average of the copies (each (T, 5)), angles made continuous with the own copy."""
    ref = copies[own]
    return sum(w * unwrap_like(copies[q], ref) for q, w in weights.items())


def spread(copies: list[np.ndarray]) -> float:
    """Largest absolute difference of any entry between any copy and the first one."""
    first = copies[0]
    return max((float(np.abs(unwrap_like(c, first) - first).max()) for c in copies[1:]), default=0.0)
