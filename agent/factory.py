"""The one factory of controllers: :func:`make_controller` builds an SCDMPC agent or the central CMPC."""

from __future__ import annotations

from collections.abc import Callable

from agent.cmpc import CentralController
from agent.committed import CommittedAgent
from agent.controller import Controller
from agent.ocp import SolveLog
from agent.protocol import ScdmpcAgent, SolverBank
from common.config import Config
from common.nodes import CENTRAL, Node
from common.scenario import ReferencePath


def make_controller(kind: str, node: Node, paths: list[ReferencePath], cfg: Config, solvers: object | None = None,
                    solve_log: SolveLog | None = None,
                    on_built: Callable[[int, int], None] | None = None) -> Controller:
    """The controller ``kind`` (``scdmpc`` or ``cmpc``) for ``node`` (SCDMPC: the ``controller.variant``
    agent, :class:`agent.committed.CommittedAgent` or :class:`agent.protocol.ScdmpcAgent`); solvers: a shared
    :class:`agent.protocol.SolverBank` (SCDMPC; built and pre-built here if None); ``on_built(done, total)`` after
    each solver built here (start-up progress)."""
    if kind == "cmpc":
        if node != CENTRAL:
            raise ValueError(f"the CMPC controller runs as the central node, not {node}")
        central = CentralController(paths, cfg, solve_log)
        if on_built is not None:
            on_built(1, 1)
        return central
    if kind != "scdmpc":
        raise ValueError(f"unknown controller {kind!r}: expected scdmpc or cmpc")
    if not node.is_agent:
        raise ValueError(f"an SCDMPC controller runs as an agent node, not {node}")
    if solvers is None:
        solvers = SolverBank.for_fleet(cfg, len(paths), solve_log, on_built)
    if cfg.controller.variant == "committed":
        return CommittedAgent(node.vehicle, paths, cfg, solvers)  # type: ignore[arg-type]
    return ScdmpcAgent(node.vehicle, paths, cfg, solvers)  # type: ignore[arg-type]
