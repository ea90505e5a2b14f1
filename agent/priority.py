"""Priority order for the priority fallback: a greedy colouring of the coupling graph, the same in every agent.

Every agent derives the graph from the same state list, so every agent derives the same colours.
Vehicles are coloured in id order, each with the smallest colour none of its lower-id neighbours
has; coupled vehicles never share a colour, so for every coupled pair one of the two has the
higher priority (the smaller colour). With at most D neighbours a vehicle gets a colour <= D:
a chain of agents waiting for each other's plans is at most D + 1 long, whatever N.
"""

from __future__ import annotations

from common.graph import CouplingGraph


def priority_levels(graph: CouplingGraph) -> list[int]:
    """Colour (priority level, 0 = highest) of every vehicle of the graph."""
    levels: list[int] = []
    for j in range(graph.n):
        taken = {levels[q] for q in graph.neighbours(j) if q < j}
        levels.append(next(c for c in range(len(taken) + 1) if c not in taken))
    return levels


def higher_neighbours(graph: CouplingGraph, levels: list[int], i: int) -> tuple[int, ...]:
    """i's neighbours of higher priority (whose committed plans i must avoid)."""
    return tuple(q for q in graph.neighbours(i) if levels[q] < levels[i])
