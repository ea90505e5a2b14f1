"""The one place that sets up matplotlib (headless Agg backend) and writes figures."""

from __future__ import annotations

from pathlib import Path
from typing import Any


def pyplot() -> Any:
    """matplotlib.pyplot on the Agg backend (no display needed); imported on first use only."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def save(fig: Any, path: Path, dpi: int = 100) -> Path:
    """Lay out, write and close a figure; returns its path."""
    import matplotlib.pyplot as plt

    fig.tight_layout()
    fig.savefig(path, dpi=dpi)
    plt.close(fig)
    return path


def draw_scenario(ax: Any, scenario: Any, paths: list[Any], length_m: float, width_m: float) -> None:
    """Starts (filled footprints), goals (outlines) and reference paths (dashed) of a scenario on ``ax``."""
    import numpy as np
    from matplotlib.patches import Polygon

    from common.geometry import footprint_corners

    plt = pyplot()
    colors = plt.cm.tab20(np.linspace(0, 1, max(scenario.n, 2)))
    for j, (start, goal, path) in enumerate(zip(scenario.starts, scenario.goals, paths)):
        ax.plot(path.points[:, 0], path.points[:, 1], ls="--", lw=0.8, color=colors[j])
        ax.add_patch(Polygon(footprint_corners(*start, length_m, width_m), closed=True, fc=colors[j], ec="k", lw=0.5))
        ax.add_patch(Polygon(footprint_corners(*goal, length_m, width_m), closed=True, fill=False, ec=colors[j], lw=1.0))
        ax.annotate(str(j), start[:2], fontsize=7, ha="center", va="center")
    ax.set_xlim(0, scenario.area_m[0])
    ax.set_ylim(0, scenario.area_m[1])
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
