"""The Foxglove layout of the view (:mod:`deploy.foxglove.view` topics), generic or sized to a fleet.

``layout(None)`` is the generic layout shipped as ``deploy/foxglove/scdmpc-layout.json`` (plots of
maxima, right for any fleet size); ``layout(n)`` adds one series per vehicle to the deviation
plots and one per agent to the computation plot (``scdmpc export`` writes it next to the view
file). Panel titles are under ``foxglovePanelTitle``, where Foxglove reads them.
"""

from __future__ import annotations

from typing import Any

from deploy.foxglove.view import AGENTS, METRICS, SCENE_COPIES, SCENE_MAP, SCENE_PLANS, SCENE_VEHICLES


def _plot(title: str, paths: list[tuple[str, str]]) -> dict[str, Any]:
    return {"foxglovePanelTitle": title,
            "paths": [{"value": value, "label": label, "enabled": True, "timestampMethod": "receiveTime"}
                      for value, label in paths],
            "showXAxisLabels": True, "showYAxisLabels": True, "showLegend": True, "legendDisplay": "floating",
            "showPlotValuesInLegend": False, "isSynced": True, "xAxisVal": "timestamp", "sidebarDimension": 240}


def layout(n: int | None = None, area_m: tuple[float, float] = (4.0, 4.0), cmpc: bool = False) -> dict[str, Any]:
    """The layout (see the module docstring); n: vehicles (None: generic), cmpc: a central controller."""
    w, h = area_m
    scene = {
        "foxglovePanelTitle": "lab (top view)", "followTf": "lab", "followMode": "follow-none",
        "cameraState": {"distance": 1.7 * max(w, h), "perspective": False, "phi": 0.0, "thetaOffset": 0.0,
                        "targetOffset": [w / 2, h / 2, 0.0], "target": [0, 0, 0], "targetOrientation": [0, 0, 0, 1],
                        "fovy": 45, "near": 0.01, "far": 100},
        "scene": {"enableStats": False, "backgroundColor": "#1e1e24"},
        "transforms": {}, "imageMode": {},
        "topics": {t: {"visible": True} for t in (SCENE_MAP, SCENE_PLANS, SCENE_COPIES, SCENE_VEHICLES)},
        "layers": {"grid": {"visible": True, "layerId": "foxglove.Grid", "frameId": "lab", "size": max(w, h),
                            "divisions": int(2 * max(w, h)), "lineWidth": 1, "color": "#ffffff40",
                            "position": [w / 2, h / 2, 0], "rotation": [0, 0, 0], "order": 1}},
    }
    vehicles = range(n) if n is not None else range(0)
    agents = [] if cmpc else list(vehicles)  # a central controller is the slowest one
    compute = [(f"{METRICS}.max_computation_time_ms", "slowest")]
    compute += [(f"{AGENTS}.agents[:]{{id=={i}}}.computation_time_ms", f"agent {i}") for i in agents]
    panels = {
        "3D!scene": scene,
        "Plot!computation": _plot("computation time per step [ms]", compute),
        "Plot!pathdev": _plot("path deviation [m]", [(f"{METRICS}.max_path_deviation_m", "max")]
                              + [(f"{METRICS}.path_deviation_m[{j}]", f"vehicle {j}") for j in vehicles]),
        "Plot!speeddev": _plot("speed deviation [m/s]", [(f"{METRICS}.max_speed_deviation_mps", "max")]
                               + [(f"{METRICS}.speed_deviation_mps[{j}]", f"vehicle {j}") for j in vehicles]),
        "Plot!sync": _plot("rounds, outer iterations, fallbacks, deadline misses",
                           [(f"{METRICS}.sync_rounds", "sync rounds"), (f"{METRICS}.outer_iterations", "outer iterations"),
                            (f"{METRICS}.fallbacks", "fallbacks (cumulative)"),
                            (f"{METRICS}.deadline_misses", "deadline misses (cumulative)")]),
        "Plot!distance": _plot("distance [m]", [(f"{METRICS}.step_min_distance_m", "closest pair this step"),
                                                (f"{METRICS}.min_distance_m", "minimum so far")]),
    }
    return {
        "configById": panels, "globalVariables": {}, "userNodes": {}, "playbackConfig": {"speed": 1},
        "layout": {"direction": "row", "splitPercentage": 55, "first": "3D!scene",
                   "second": {"direction": "column",
                              "first": {"direction": "column", "first": "Plot!computation", "second": "Plot!pathdev"},
                              "second": {"direction": "column",
                                         "first": {"direction": "column", "first": "Plot!speeddev", "second": "Plot!distance"},
                                         "second": "Plot!sync"}}},
    }
