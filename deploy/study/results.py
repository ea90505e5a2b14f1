"""Results of an experiment: ``results.csv``, ``table.md`` and the figures.

results.csv has one row per run of the grid. Columns: ``run_id, status, exit_status, wall_s``, the
run parameters (``controller, vehicles, seed`` and the network axes, empty when not set), then
every key of the run's ``summary.json`` (nested dictionaries flattened with dots, lists as JSON).
``status`` is ``reached`` (formation reached, no collision), ``not_reached`` (the run ended
otherwise; its summary is there), ``failed`` (no summary: see its ``run.log``) or ``missing``
(not run yet).
"""

from __future__ import annotations

import csv
import io
import json
import math
from collections import defaultdict
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np

from common.files import write_atomic
from deploy.plotting import pyplot, save

FIXED_COLUMNS = ("run_id", "status", "exit_status", "wall_s", "controller", "vehicles", "seed", "eth_delay_ms",
                 "eth_jitter_ms", "wifi_delay_ms", "wifi_jitter_ms", "loss")


def flatten(d: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in d.items():
        name = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(flatten(v, name + "."))
        elif isinstance(v, list):
            out[name] = json.dumps(v, separators=(",", ":"))
        else:
            out[name] = v
    return out


def collect(out: Path, grid: list[Any]) -> list[dict[str, Any]]:
    """One row per run of the grid (RunParams), finished or not."""
    rows = []
    for run in grid:
        run_dir = out / "runs" / run.run_id
        row: dict[str, Any] = {"run_id": run.run_id, **asdict(run)}
        status_file = run_dir / "exit_status"
        code, wall = (None, None)
        if status_file.is_file():
            parts = status_file.read_text().split()
            code, wall = int(parts[0]), float(parts[1])
        row["exit_status"], row["wall_s"] = code, wall
        summary_file = run_dir / "summary.json"
        if summary_file.is_file():
            summary = json.loads(summary_file.read_text())
            # memory series and per-process lists are long and belong to the run directory
            summary = {k: v for k, v in summary.items() if k not in ("memory_mb", "processes")}
            row.update(flatten(summary))
            row["status"] = "reached" if summary.get("reached_formation") and summary.get("collisions") == 0 else "not_reached"
        else:
            row["status"] = "failed" if code is not None else "missing"
        rows.append(row)
    return rows


def columns(rows: list[dict[str, Any]]) -> list[str]:
    cols = list(FIXED_COLUMNS)
    for r in rows:
        cols += [k for k in r if k not in cols]
    return cols


def write_csv(path: Path, rows: list[dict[str, Any]]) -> None:
    cols = columns(rows)
    buf = io.StringIO(newline="")
    w = csv.DictWriter(buf, fieldnames=cols, extrasaction="ignore")
    w.writeheader()
    for r in rows:
        w.writerow({k: "" if r.get(k) is None else r.get(k) for k in cols})
    write_atomic(path, buf.getvalue())


def _floats(rows: list[dict[str, Any]], key: str) -> list[float]:
    """The values of ``key`` in the rows that have one."""
    return [float(r[key]) for r in rows if r.get(key) not in (None, "")]


def _setting(r: dict[str, Any]) -> tuple:
    return tuple(r.get(a) for a in FIXED_COLUMNS[7:])


def _net_label(setting: tuple) -> str:
    names = ("eth", "eth jitter", "wifi", "wifi jitter", "loss")
    parts = [f"{n} {v:g}{'' if n == 'loss' else ' ms'}" for n, v in zip(names, setting) if v is not None]
    return ", ".join(parts) or "-"


def _ms(values: list[float]) -> str:
    if not values:
        return "-"
    a = np.array(values, dtype=float)
    return f"{a.mean():.3g} ± {a.std(ddof=1) if len(a) > 1 else 0.0:.2g}"


def groups(rows: list[dict[str, Any]]) -> dict[tuple, list[dict[str, Any]]]:
    """Finished runs by (network setting, controller, vehicles)."""
    out: dict[tuple, list[dict[str, Any]]] = defaultdict(list)
    for r in rows:
        if r["status"] in ("reached", "not_reached"):
            out[(_setting(r), r["controller"], r["vehicles"])].append(r)
    return dict(sorted(out.items(), key=lambda kv: (tuple(-1 if v is None else v for v in kv[0][0]), kv[0][2], kv[0][1])))


def table_md(rows: list[dict[str, Any]], spec: Any) -> str:
    total = len(rows)
    finished = sum(r["status"] in ("reached", "not_reached") for r in rows)
    lines = [f"# Experiment results ({spec.runtime} runtime)", "",
             f"{finished} of {total} runs finished; {sum(r['status'] == 'failed' for r in rows)} failed, "
             f"{sum(r['status'] == 'missing' for r in rows)} not run. Values: mean ± sample standard deviation over seeds; "
             "max computation time: mean over seeds of each run's maximum, and the largest of all.", "",
             "| network | controller | N | runs | reached | collisions | min dist [m] | path dev [m] | speed dev [m/s] "
             "| max comp mean [ms] | max comp max [ms] | p50 comp [ms] | deadline misses | fallbacks |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    g = groups(rows)
    for (setting, controller, n), rs in g.items():
        def col(k: str, rs: list[dict[str, Any]] = rs) -> list[float]:
            return _floats(rs, k)
        mind = col("min_distance_m")
        lines.append(
            f"| {_net_label(setting)} | {controller} | {n} | {len(rs)} | {sum(r['status'] == 'reached' for r in rs)} "
            f"| {int(sum(col('collisions')))} | {min(mind) if mind else float('nan'):.3f} | {_ms(col('path_deviation_m'))} "
            f"| {_ms(col('speed_deviation_mps'))} | {_ms(col('max_computation_time_ms'))} "
            f"| {max(col('max_computation_time_ms'), default=float('nan')):.1f} | {_ms(col('p50_computation_time_ms'))} "
            f"| {int(sum(col('deadline_misses')))} | {int(sum(col('fallbacks')))} |")
    ratio = ratios(rows)
    if ratio:
        lines += ["", "SCDMPC / CMPC, ratio of the means over the seeds both finished (paired by seed):", "",
                  "| network | N | seeds | path dev | speed dev | max comp (CMPC / SCDMPC) |", "|---|---|---|---|---|---|"]
        for (setting, n), r in ratio.items():
            lines.append(f"| {_net_label(setting)} | {n} | {r['seeds']} | {r['path']:.3f} | {r['speed']:.3f} "
                         f"| {r['comp']:.2f} |")
    return "\n".join(lines) + "\n"


def ratios(rows: list[dict[str, Any]]) -> dict[tuple, dict[str, float]]:
    """SCDMPC/CMPC deviation ratios and CMPC/SCDMPC max computation ratio per (setting, N), paired by seed."""
    by: dict[tuple, dict[str, dict[int, dict]]] = defaultdict(lambda: defaultdict(dict))
    for r in rows:
        if r["status"] in ("reached", "not_reached"):
            by[(_setting(r), r["vehicles"])][r["controller"]][r["seed"]] = r
    out = {}
    for key in sorted(by, key=lambda k: (tuple(-1 if v is None else v for v in k[0]), k[1])):
        c, s = by[key].get("cmpc", {}), by[key].get("scdmpc", {})
        seeds = sorted(set(c) & set(s))
        if not seeds:
            continue

        def mean(d: dict, k: str, seeds: list[int] = seeds) -> float:
            return float(np.mean([float(d[x][k]) for x in seeds]))
        out[key] = {"seeds": len(seeds), "path": mean(s, "path_deviation_m") / mean(c, "path_deviation_m"),
                    "speed": mean(s, "speed_deviation_mps") / mean(c, "speed_deviation_mps"),
                    "comp": mean(c, "max_computation_time_ms") / mean(s, "max_computation_time_ms")}
    return out


COLORS = {"cmpc": "tab:red", "scdmpc": "tab:blue"}


def figures(out: Path, rows: list[dict[str, Any]]) -> list[Path]:
    """Fig. 2 / Fig. 3 analogues per network setting, and delay-sweep figures if the grid has a sweep."""
    plt = pyplot()
    written: list[Path] = []
    g = groups(rows)
    settings = sorted({k[0] for k in g}, key=lambda s: tuple(-1 if v is None else v for v in s))

    def series(setting: tuple, controller: str, key: str, agg: str = "mean") -> tuple[list[int], list[float], list[float]]:
        ns, ms, ss = [], [], []
        for (st, c, n), rs in g.items():
            if st != setting or c != controller:
                continue
            vals = np.array(_floats(rs, key))
            if not len(vals):
                continue
            ns.append(n)
            ms.append(float(vals.max() if agg == "max" else vals.mean()))
            ss.append(float(vals.std()) if agg == "mean" else 0.0)
        return ns, ms, ss

    vehicle_counts = {k[2] for k in g}
    for idx, setting in enumerate(settings if len(vehicle_counts) > 1 else []):  # vs N needs several N
        suffix = "" if len(settings) == 1 else f"_{idx}"
        title = "" if len(settings) == 1 else f" ({_net_label(setting)})"
        fig, axes = plt.subplots(1, 2, figsize=(10, 4))
        for ax, key, label in ((axes[0], "path_deviation_m", "avg. cumulative path deviation [m]"),
                               (axes[1], "speed_deviation_mps", "avg. cumulative speed deviation [m/s]")):
            for c in ("cmpc", "scdmpc"):
                ns, ms, ss = series(setting, c, key)
                if ns:
                    ax.errorbar(ns, ms, yerr=ss, marker="o", capsize=3, color=COLORS[c], label=c.upper())
            ax.set_xlabel("vehicles N")
            ax.set_ylabel(label)
            ax.grid(alpha=0.3)
            ax.legend()
        fig.suptitle(f"Deviations vs number of vehicles (mean ± std over seeds){title}")
        written.append(save(fig, out / f"fig_deviation{suffix}.png", dpi=110))

        fig, ax = plt.subplots(figsize=(6, 4))
        for c in ("cmpc", "scdmpc"):
            ns, ms, _ = series(setting, c, "max_computation_time_ms", "max")
            if ns:
                ax.plot(ns, ms, marker="o", color=COLORS[c], label=f"{c.upper()} max over seeds")
            ns, ms, _ = series(setting, c, "max_computation_time_ms", "mean")
            if ns:
                ax.plot(ns, ms, marker="s", ls="--", color=COLORS[c], alpha=0.6, label=f"{c.upper()} mean of run maxima")
        ax.set_yscale("log")
        ax.set_xlabel("vehicles N")
        ax.set_ylabel("max computation time per step [ms]")
        ax.grid(alpha=0.3, which="both")
        ax.legend(fontsize=8)
        ax.set_title(f"Maximum computation time{title}")
        written.append(save(fig, out / f"fig_computation{suffix}.png", dpi=110))

    return written + sweep_figures(out, rows)


def sweep_figures(out: Path, rows: list[dict[str, Any]]) -> list[Path]:
    """The delay-sweep figures, if the grid has a sweep: one per loss probability (the lines of different losses in
    one figure would be averaged together)."""
    written = []
    losses = sorted({float(r.get("loss") or 0.0) for r in rows})
    for loss in losses:
        sweep = delay_sweep([r for r in rows if float(r.get("loss") or 0.0) == loss])
        if sweep:
            name = "fig_delay_sweep.png" if len(losses) == 1 else f"fig_delay_sweep_loss{loss:g}.png"
            written.append(sweep_figure(out, sweep, name, "" if len(losses) == 1 else f", loss {loss:g}"))
    return written


def delay_sweep(rows: list[dict[str, Any]]) -> dict[tuple, dict[float, dict[str, float]]] | None:
    """(controller, N, wifi delay) -> eth delay -> aggregated figures, if the grid varies a delay."""
    done = [r for r in rows if r["status"] in ("reached", "not_reached")]
    eth = {r.get("eth_delay_ms") for r in done}
    wifi = {r.get("wifi_delay_ms") for r in done}
    if len(eth) < 2 and len(wifi) < 2:
        return None
    out: dict[tuple, dict[float, list[dict]]] = defaultdict(lambda: defaultdict(list))
    for r in done:
        out[(r["controller"], r["vehicles"], r.get("wifi_delay_ms") or 0.0)][r.get("eth_delay_ms") or 0.0].append(r)
    agg: dict[tuple, dict[float, dict[str, float]]] = {}
    for key, by_eth in out.items():
        agg[key] = {}
        for e, rs in sorted(by_eth.items()):
            def vals(k: str, rs: list[dict] = rs) -> list[float]:
                return _floats(rs, k)
            agg[key][e] = {"path": float(np.mean(vals("path_deviation_m") or [math.nan])),
                           "min_distance": float(min(vals("min_distance_m") or [math.nan])),
                           "deadline_misses": float(np.mean(vals("deadline_misses") or [math.nan])),
                           "fallbacks": float(np.mean(vals("fallbacks") or [math.nan])),
                           "collisions": float(sum(vals("collisions"))),
                           "reached": float(np.mean([r["status"] == "reached" for r in rs]))}
    return agg


def sweep_figure(out: Path, sweep: dict, name: str = "fig_delay_sweep.png", title: str = "") -> Path:
    plt = pyplot()
    fig, axes = plt.subplots(2, 2, figsize=(11, 8))
    panels = (("path", "avg. cumulative path deviation [m]"), ("min_distance", "minimum distance [m] (min over seeds)"),
              ("deadline_misses", "deadline misses per run"), ("fallbacks", "fallbacks per run"))
    styles = ["-", "--", ":", "-."]
    wifis = sorted({k[2] for k in sweep})
    for ax, (key, label) in zip(axes.flat, panels):
        for (c, n, w), by_eth in sorted(sweep.items()):
            xs = sorted(by_eth)
            ax.plot(xs, [by_eth[x][key] for x in xs], marker="o", color=COLORS.get(c, "k"),
                    ls=styles[wifis.index(w) % len(styles)], label=f"{c.upper()} N={n} wifi {w:g} ms")
        if key == "min_distance":
            ax.axhline(0.25, color="k", lw=0.8, ls=":")
        ax.set_xlabel("Ethernet delay [ms]")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    axes[0, 0].legend(fontsize=7)
    fig.suptitle(f"Delay sweep (mean over seeds; line style: WiFi delay{title})")
    return save(fig, out / name, dpi=110)


def write_outputs(out: Path, rows: list[dict[str, Any]], spec: Any, with_figures: bool = True) -> None:
    write_csv(out / "results.csv", rows)
    text = table_md(rows, spec)
    if with_figures and any(r["status"] in ("reached", "not_reached") for r in rows):
        paths = figures(out, rows)
        text += "\n" + "\n".join(f"![{p.stem}]({p.name})" for p in paths) + "\n"
    write_atomic(out / "table.md", text)
