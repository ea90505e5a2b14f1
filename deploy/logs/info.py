"""``scdmpc info LOG``: what a run's MCAP log holds, in the style of ``mcap info`` / ``ros2 bag info``."""

from __future__ import annotations

import argparse
import json
import sys
from collections import defaultdict
from datetime import UTC, datetime
from pathlib import Path

from deploy.logs.reader import LogError, LogInfo, chunk_index, iter_log


def _stamp(ns: int) -> str:
    return datetime.fromtimestamp(ns / 1e9, tz=UTC).strftime("%Y-%m-%d %H:%M:%S.%f")[:-3] + " UTC"


def describe_log(path: Path) -> str:
    info = LogInfo(path)
    counts: dict[tuple[str, str, str], int] = defaultdict(int)
    links: dict[str, int] = defaultdict(int)
    start, end = None, None
    for m in iter_log(path, decode=False, info=info):  # streamed: a log of hours does not fit in memory
        counts[(m.topic, m.encoding, m.link)] += 1
        links[m.link] += 1
        start = m.log_ns if start is None else min(start, m.log_ns)
        end = m.log_ns if end is None else max(end, m.log_ns)
    lines = [f"log:        {path}"]
    if info.truncated:
        lines.append("state:      TRUNCATED (the writer did not finish; read up to the last complete chunk; "
                     "`scdmpc repair` makes it a complete indexed log)")
    index = chunk_index(path)
    if index is not None:
        lines.append(f"index:      {index[0]} chunks ({', '.join(sorted(index[1]))}), chunk and message indexes")
    elif not info.truncated:
        lines.append("index:      none (seeking readers and Foxglove read it whole; `scdmpc repair` indexes it)")
    if start is None or end is None:
        lines.append("messages:   0")
        return "\n".join(lines)
    lines += [f"messages:   {info.messages}", f"start:      {_stamp(start)}", f"end:        {_stamp(end)}",
              f"duration:   {(end - start) / 1e9:.3f} s"]
    run = info.metadata.get("scdmpc.run", {})
    if run:
        scenario = json.loads(run.get("scenario", "{}"))
        lines += [f"run:        {run.get('run_id', '?')}, controller {run.get('controller', '?')}, clock "
                  f"{run.get('clock', '?')} (time scale {run.get('time_scale', '?')}), recorder schema "
                  f"{run.get('recorder_schema', '?')}",
                  f"scenario:   {len(scenario.get('vehicles', []))} vehicles, seed {scenario.get('seed')}, "
                  f"area {scenario.get('area_m')}, source {scenario.get('source')}"]
        network = json.loads(run.get("config", "{}")).get("network", {})
        if network:
            lines.append(f"network:    wifi {network.get('wifi')}, eth {network.get('eth')}, "
                         f"{len(network.get('links', {}))} per-link override(s)")
    lines.append("links:      " + ", ".join(f"{k} {v}" for k, v in sorted(links.items())))
    lines.append(f"channels:   {len(counts)}")
    width = max(len(t) for t, _, _ in counts)
    for (topic, enc, link), n in sorted(counts.items()):
        lines.append(f"  {topic:<{width}}  {n:>8} msgs  {enc:<8} link={link}")
    return "\n".join(lines)


def cmd_info(args: argparse.Namespace) -> int:
    try:
        print(describe_log(args.log))
    except LogError as exc:
        print(f"scdmpc info: error: {exc}", file=sys.stderr)
        return 2
    return 0
