"""``scdmpc report LOG --out DIR``: the run's summary and figures, from its MCAP log alone.

The lab logs, per control step, a :class:`common.messages.StepRecord` (the states at the step's
start, the plant's sub-step states, the plans in force, which agents' metrics counted, whether the
step missed its deadline) next to every message it delivered or dropped. The report feeds those to
the same :class:`common.metrics.RunMetrics` the lab used, rebuilds the network statistics from
the send and delivery stamps of the recorded messages, applies the recorded netem changes, and so
recomputes every key the lab wrote into the run's summary. Keys that only the launcher knows
(``processes``, ``exit_statuses``, ``memory_mb``, ``startup_s``, ``process_failures``: operating-system facts about
the processes; ``agent_losses``, ``hosts_lost``: the lab's liveliness events, when and where; ``stopped_early``: who stopped the
run; ``foreign_messages``: messages of other processes on the lab's own keys) are not in the log and
are listed as such.

A truncated log (the lab was killed) gives a partial summary of the steps it holds, marked
``log_truncated``; a log without step records (older recorder) or with messages of a newer schema
is refused or reported with what is missing, never with a traceback.
"""

from __future__ import annotations

import argparse
import base64
import html
import json
import math
import sys
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from common.config import fleet_timing
from common.errors import ConfigError
from common.files import write_atomic, write_json_atomic
from common.messages import AgentMetrics, StepRecord
from common.metrics import RunMetrics
from common.nodes import Node
from deploy.logs.reader import LogError, RunLog, open_run_log
from deploy.plotting import pyplot, save
from lab_sim.core import lab_summary
from lab_sim.network import NetStats, NetworkModel, eth_link, wifi_link
from lab_sim.recorder import RECORDER_SCHEMA_VERSION

LAUNCHER_KEYS = ("processes", "process_failures", "exit_statuses", "memory_mb", "startup_s", "agent_losses", "hosts_lost",
                 "stopped_early", "foreign_messages")


@dataclass
class Recomputed:
    summary: dict[str, Any]
    metrics: RunMetrics
    records: list[StepRecord]
    agent_metrics: dict[int, dict[Node, AgentMetrics]]  # step -> sender -> metrics that counted
    link_delays_ms: dict[str, list[float]]
    notes: list[str]


def recompute(log: RunLog) -> Recomputed:
    """Replay the lab's bookkeeping over the log; see the module docstring."""
    cfg, keys = log.cfg, log.keys
    metrics = RunMetrics(cfg, log.scenario, log.scenario.paths(cfg), log.controller)
    stats = NetStats()
    network = NetworkModel(cfg.network)
    pending: dict[int, dict[int, AgentMetrics]] = defaultdict(dict)
    counted: dict[int, dict[Node, AgentMetrics]] = {}
    records: list[StepRecord] = []
    link_delays: dict[str, list[float]] = defaultdict(list)
    step_topic = keys.step_record()
    notes = list(log.notes)
    for m in log.messages:
        link = m.link
        _account_network(m, keys, stats, link_delays)
        if m.topic == keys.netem() and m.encoding == "json":
            change = m.json()
            try:
                network.update(str(change["target"]), dict(change["settings"]))
            except (KeyError, TypeError, ConfigError) as exc:
                notes.append(f"a recorded netem change could not be applied: {exc}")
        if isinstance(m.message, AgentMetrics) and link == "sim":
            pending[m.message.step][m.message.sender] = m.message
        elif isinstance(m.message, StepRecord) and m.topic == step_topic:
            rec = m.message
            used = [pending[rec.step][s] for s in rec.counted if s in pending[rec.step]]
            if len(used) != len(rec.counted):
                missing = sorted(set(rec.counted) - set(pending[rec.step]))
                notes.append(f"step {rec.step}: the metrics of {missing} counted in the run but are not in the log")
            metrics.record(rec, used)
            counted[rec.step] = {Node.from_wire(u.sender): u for u in used}
            pending.pop(rec.step, None)
            records.append(rec)
    if not records:
        raise LogError(f"{log.path}: the log holds no step records (recorder schema {RECORDER_SCHEMA_VERSION} writes "
                       f"one per step on {step_topic}); was it cut before the first step ended?")
    stats.dropped["inbox_full"] = records[-1].inbox_full
    stats.dropped["oversized"] = records[-1].oversized
    summary = lab_summary(metrics, log.scenario.seed, clock=log.clock, time_scale=log.time_scale,
                          lost=[Node.from_wire(x) for x in records[-1].lost], stats=stats, network=network.cfg,
                          recorded_messages=len(log.messages), timing=fleet_timing(log.cfg))
    if log.truncated:
        summary["log_truncated"] = True
        notes.append(f"summary of steps 0..{records[-1].step} (the last complete step record); recorded_messages "
                     f"counts the messages up to the cut")
    return Recomputed(summary, metrics, records, counted, dict(link_delays), notes)


def _account_network(m: Any, keys: Any, stats: NetStats, link_delays: dict[str, list[float]]) -> None:
    """A recorded message in the network statistics, as the lab counted it: delays per link, drops, malformed."""
    if m.link in ("eth", "wifi"):
        delay_ms = (m.log_ns - m.publish_ns) / 1e6
        stats.delay(m.link, delay_ms)
        if m.link == "eth":
            stats.relayed += 1
            ends = keys.link_ends(m.topic)
            name = eth_link(*ends) if ends else m.topic
        else:
            name = _wifi_link_of(m.metadata)
        link_delays[name].append(delay_ms)
    elif m.link == "dropped":
        kind = m.metadata.get("kind", "?")
        if kind == "malformed":
            stats.count_malformed(m.topic)
        else:
            stats.dropped[kind] = stats.dropped.get(kind, 0) + 1


def _wifi_link_of(meta: dict[str, str]) -> str:
    """The emulated WiFi link a recorded message took: the receiving agent's for a state list, the
    vehicle's for a command (``src``/``dst`` labels as written by the lab)."""
    end = meta.get("dst", "") if meta.get("src") == "lab" else meta.get("dst", "").replace("vehicle/", "agent/")
    node = Node.parse(end.split("/")[-1])
    return wifi_link(node) if node is not None else f"wifi:{end}"


def compare(ours: dict[str, Any], theirs: dict[str, Any], rel: float = 1e-9) -> list[str]:
    """Differences between two summaries (launcher-only keys ignored); empty when equal within round-off."""
    out = []

    def walk(a: Any, b: Any, where: str) -> None:
        if isinstance(a, dict) and isinstance(b, dict):
            for k in sorted(set(a) | set(b)):
                if not where and k in LAUNCHER_KEYS:
                    continue
                if k not in a or k not in b:
                    out.append(f"{where}{k}: only in {'the run' if k in b else 'the report'}")
                else:
                    walk(a[k], b[k], f"{where}{k}.")
        elif isinstance(a, float) or isinstance(b, float):
            if a is None or b is None or not math.isclose(float(a), float(b), rel_tol=rel, abs_tol=1e-12):
                out.append(f"{where[:-1]}: report {a!r}, run {b!r}")
        elif a != b:
            out.append(f"{where[:-1]}: report {a!r}, run {b!r}")

    walk(ours, theirs, "")
    return out


# -- figures --------------------------------------------------------------------------------------------
def _instants(text: str | None, records: list[StepRecord], dt_s: float) -> list[int]:
    """Step indices into records at the requested times [s] (default: start, 1/3, 2/3, end)."""
    if not text:
        n = len(records)
        return sorted({0, n // 3, 2 * n // 3, n - 1})
    out = []
    for part in text.split(","):
        try:
            t = float(part)
        except ValueError:
            raise ConfigError(f"--instants: expected times in seconds like 0,4,8, got {part!r}") from None
        out.append(min(range(len(records)), key=lambda k: abs(records[k].step * dt_s - t)))
    return sorted(set(out))


@dataclass
class _FigureContext:
    """What every figure of a report draws from."""

    plt: Any
    r: Recomputed
    log: RunLog
    cfg: Any
    dt: float
    n: int
    colors: Any
    t: np.ndarray  # (K,) simulated time of each recorded step [s]
    states: np.ndarray  # (K, N, 5) states at each recorded step's start
    out: Path
    instants: str | None = None


def draw_figures(r: Recomputed, log: RunLog, out: Path, instants: str | None = None) -> list[tuple[Path, str]]:
    """Every figure of the report (PNG files in ``out``), with its caption."""
    plt = pyplot()
    dt = log.cfg.controller.dt_s
    ctx = _FigureContext(plt, r, log, log.cfg, dt, log.scenario.n, plt.cm.tab20(np.linspace(0, 1, max(log.scenario.n, 2))),
                         np.array([rec.step * dt for rec in r.records]), np.array([rec.states for rec in r.records]),
                         out, instants)
    figures = [_fig_trajectories(ctx), _fig_deviation(ctx), _fig_computation(ctx), _fig_synchronization(ctx)]
    if r.link_delays_ms:
        figures.append(_fig_delays(ctx))
    return figures


def _fig_trajectories(ctx: _FigureContext) -> tuple[Path, str]:
    """x-y trajectories over the reference paths, footprints at the chosen instants."""
    from matplotlib.patches import Polygon

    from common.geometry import footprint_corners

    plt, r, log, cfg, dt, n, colors = ctx.plt, ctx.r, ctx.log, ctx.cfg, ctx.dt, ctx.n, ctx.colors
    states, out, instants = ctx.states, ctx.out, ctx.instants
    fig, ax = plt.subplots(figsize=(7, 7))
    for j, path in enumerate(log.scenario.paths(cfg)):
        ax.plot(path.points[:, 0], path.points[:, 1], ls="--", lw=0.8, color=colors[j], alpha=0.6)
        ax.plot(states[:, j, 0], states[:, j, 1], lw=1.5, color=colors[j], label=str(j))
    picks = _instants(instants, r.records, dt)
    for k in picks:
        for j in range(n):
            corners = footprint_corners(*states[k, j, :3], cfg.vehicle.length_m, cfg.vehicle.width_m)
            alpha = 0.25 + 0.6 * (k == picks[-1])
            ax.add_patch(Polygon(corners, closed=True, fc=colors[j], ec="k", lw=0.5, alpha=alpha))
        ax.annotate(f"t={r.records[k].step * dt:.1f} s", states[k, 0, :2], fontsize=7)
    goals = np.array(log.scenario.goals)
    ax.plot(goals[:, 0], goals[:, 1], "k+", ms=8, label="goals")
    ax.set_xlim(0, log.scenario.area_m[0])
    ax.set_ylim(0, log.scenario.area_m[1])
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title(f"Trajectories (solid) over reference paths (dashed); footprints at t = "
                 f"{', '.join(f'{r.records[k].step * dt:.1f}' for k in picks)} s", fontsize=9)
    ax.legend(fontsize=6, ncol=2, loc="lower right")
    return (save(fig, out / "trajectories.png"), "x-y trajectories over the reference paths")


def _fig_deviation(ctx: _FigureContext) -> tuple[Path, str]:
    """Path and speed deviation per vehicle over time."""
    plt, r, n, colors, t, out = ctx.plt, ctx.r, ctx.n, ctx.colors, ctx.t, ctx.out
    per = r.metrics.per_step
    fig, axes = plt.subplots(2, 1, figsize=(9, 6), sharex=True)
    pd = np.array([p["path_dev_m"] for p in per])
    sd = np.array([p["speed_dev_mps"] for p in per])
    for j in range(n):
        axes[0].plot(t, pd[:, j], color=colors[j], label=str(j))
        axes[1].plot(t, sd[:, j], color=colors[j])
    axes[0].set_ylabel("path deviation [m]")
    axes[1].set_ylabel("speed deviation [m/s]")
    axes[1].set_xlabel("simulated time [s]")
    axes[0].legend(fontsize=6, ncol=8)
    for a in axes:
        a.grid(alpha=0.3)
    fig.suptitle("Deviation from the reference per vehicle")
    return (save(fig, out / "deviation.png"), "path and speed deviation over time")


def _fig_computation(ctx: _FigureContext) -> tuple[Path, str]:
    """Computation time per agent and step."""
    plt, r, log, cfg, dt, colors, out = ctx.plt, ctx.r, ctx.log, ctx.cfg, ctx.dt, ctx.colors, ctx.out
    fig, ax = plt.subplots(figsize=(9, 4))
    senders = sorted({s for step in r.agent_metrics.values() for s in step})
    for s in senders:
        ts = [k * dt for k, step in sorted(r.agent_metrics.items()) if s in step]
        vs = [step[s].computation_time_ns * 1e-6 for _k, step in sorted(r.agent_metrics.items()) if s in step]
        ax.plot(ts, vs, lw=0.9, color=colors[s.vehicle] if s.is_agent else "k", label=str(s))
    deadline = cfg.controller.dt_s * cfg.controller.deadline_fraction * 1e3
    if log.clock == "realtime":
        ax.axhline(deadline * log.time_scale, color="r", ls=":", label="deadline")
    ax.set_xlabel("simulated time [s]")
    ax.set_ylabel("computation time [ms]")
    ax.set_title(f"Computation time per agent and step ({log.clock} clock)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=6, ncol=6)
    return (save(fig, out / "computation.png"), "computation time per agent per step")


def _fig_synchronization(ctx: _FigureContext) -> tuple[Path, str]:
    """Synchronization rounds, outer iterations and inconsistency per step."""
    plt, r, t, out = ctx.plt, ctx.r, ctx.t, ctx.out
    per = r.metrics.per_step
    fig, axes = plt.subplots(3, 1, figsize=(9, 7), sharex=True)
    axes[0].step(t, [p["sync_rounds"] for p in per], where="post")
    axes[0].set_ylabel("sync rounds (max)")
    axes[1].step(t, [p["outer"] for p in per], where="post", color="tab:orange")
    axes[1].set_ylabel("outer iterations (max)")
    axes[2].plot(t, [p["inconsistency_m"] for p in per], color="tab:green")
    axes[2].set_ylabel("prediction inconsistency [m]")
    axes[2].set_xlabel("simulated time [s]")
    for a in axes:
        a.grid(alpha=0.3)
    fig.suptitle("Synchronization per step")
    return (save(fig, out / "synchronization.png"),
                    "synchronization rounds, outer iterations and prediction inconsistency per step")


def _fig_delays(ctx: _FigureContext) -> tuple[Path, str]:
    """Measured one-way delay per link."""
    plt, r, out = ctx.plt, ctx.r, ctx.out
    names = sorted(r.link_delays_ms, key=lambda s: (s.split(":")[0], [int(x) for x in s.split(":")[1].replace("->", " ").split()
                                                                     if x.isdigit()]))
    fig, ax = plt.subplots(figsize=(9, max(3, 0.22 * len(names) + 1)))
    ax.boxplot([r.link_delays_ms[k] for k in names], orientation="horizontal", tick_labels=names, showfliers=True,
               flierprops={"markersize": 2})
    ax.set_xlabel("measured one-way delay (delivery - send) [ms]")
    ax.set_title("Measured delay per link")
    ax.tick_params(axis="y", labelsize=6)
    ax.grid(alpha=0.3, axis="x")
    return (save(fig, out / "delays.png"), "measured delay per link")




def write_html(out: Path, log: RunLog, r: Recomputed, figures: list[tuple[Path, str]], diffs: list[str] | None) -> Path:
    rows = "".join(f"<tr><td>{html.escape(k)}</td><td>{html.escape(json.dumps(v))}</td></tr>"
                   for k, v in r.summary.items() if not isinstance(v, dict))
    notes = "".join(f"<li>{html.escape(n)}</li>" for n in r.notes) or "<li>none</li>"
    if diffs is None:
        check = "<p>No summary.json of the run next to the log: nothing to compare with.</p>"
    elif diffs:
        check = "<p><b>Differs from the run's summary.json:</b></p><ul>" + "".join(
            f"<li>{html.escape(d)}</li>" for d in diffs) + "</ul>"
    else:
        check = "<p>Equal to the run's own summary.json (every key the lab writes, within float round-off).</p>"
    imgs = "".join(f"<h2>{html.escape(caption)}</h2><img src='data:image/png;base64,"
                   f"{base64.b64encode(p.read_bytes()).decode()}' style='max-width:100%'>" for p, caption in figures)
    page = (f"<!doctype html><html><head><meta charset='utf-8'><title>scdmpc report {html.escape(log.keys.run_id)}</title>"
            "<style>body{font-family:sans-serif;max-width:1000px;margin:auto}td{padding:2px 8px;border-bottom:1px solid #ddd}"
            "</style></head><body>"
            f"<h1>Run {html.escape(log.keys.run_id)}: {html.escape(log.controller)}, {log.scenario.n} vehicles, "
            f"seed {log.scenario.seed}, clock {html.escape(log.clock)}</h1><p>Log: {html.escape(str(log.path))}</p>"
            f"{check}<h2>Notes</h2><ul>{notes}</ul><h2>Summary</h2><table>{rows}</table>{imgs}</body></html>")
    return write_atomic(out / "report.html", page)


def cmd_report(args: argparse.Namespace) -> int:
    try:
        log = open_run_log(args.log)
        result = recompute(log)
    except LogError as exc:
        print(f"scdmpc report: error: {exc}", file=sys.stderr)
        return 2
    against = args.compare if args.compare is not None else args.log.parent / "summary.json"
    diffs = None
    if against.is_file():
        try:
            diffs = compare(result.summary, json.loads(against.read_text()))
        except json.JSONDecodeError as exc:
            print(f"scdmpc report: error: {against} is not JSON ({exc})", file=sys.stderr)
            return 2
    elif args.compare is not None:
        print(f"scdmpc report: error: --compare {against} does not exist", file=sys.stderr)
        return 2
    args.out.mkdir(parents=True, exist_ok=True)
    write_json_atomic(args.out / "summary.json", result.summary)
    figures = [] if args.no_figures else draw_figures(result, log, args.out, args.instants)
    page = write_html(args.out, log, result, figures, diffs)
    for note in result.notes:
        print(f"note: {note}", file=sys.stderr)
    print(f"{len(result.records)} steps, {len(log.messages)} messages; summary: {args.out / 'summary.json'}; page: {page}")
    if diffs is None:
        print(f"no run summary to compare with (looked for {against})")
    elif diffs:
        print(f"DIFFERS from {against} in {len(diffs)} key(s):")
        for d in diffs[:20]:
            print(f"  {d}")
        return 1
    else:
        print(f"equal to {against} (launcher-only keys {', '.join(LAUNCHER_KEYS)} are not in the log)")
    return 0


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("log", type=Path, help="a run.mcap file")
    p.add_argument("--out", type=Path, required=True, help="output directory: summary.json, PNG figures, report.html")
    p.add_argument("--compare", type=Path, default=None,
                   help="summary.json to compare with (default: the one next to the log, if any)")
    p.add_argument("--instants", default=None, metavar="T1,T2,...",
                   help="simulated times [s] of the footprints in trajectories.png (default: start, 1/3, 2/3, end)")
    p.add_argument("--no-figures", action="store_true", help="summary.json and report.html only")
