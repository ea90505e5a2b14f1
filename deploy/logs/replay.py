"""``scdmpc replay LOG``: republish a recorded run on Zenoh, at the recorded timing.

Every message the lab delivered in the run (link ``eth``, ``wifi`` or ``sim``: state lists, relayed
protocol messages, commands, metrics, ground truth, step records) and the JSON channels (the netem
changes; a topic outside the run prefix, like an older log's ``/viz/scene``, becomes
``<prefix>/viz/scene``) are put again on their original keys, or with the
run prefix ``scdmpc/<run id>`` replaced by ``--prefix``, in log order, each at its recorded
delivery time relative to the first one, divided by ``--rate``. Dropped messages are not
replayed (nobody received them). The send stamp attachment keeps the recorded delay: it is set
to the replay time of delivery minus the recorded delay / rate.

The replay hosts its own Zenoh router (``--listen``, default a free loopback port, printed) or
joins one (``--connect``). Control: the key ``<prefix>/replay/control`` takes ``pause``,
``resume``, ``toggle`` and ``stop``; on a terminal, Enter toggles pause; SIGUSR1 toggles pause;
Ctrl-C / SIGTERM stop cleanly (the session is closed on every path).

The pure part, :class:`ReplaySchedule`, says which message is due when and is tested without a
network; the shell, :func:`run_replay`, sleeps and publishes.
"""

from __future__ import annotations

import argparse
import fnmatch
import queue
import select
import signal
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from common.errors import ConfigError
from common.files import write_json_atomic
from common.keys import replay_control
from common.transport import STAMP, endpoint, free_tcp_port, open_session, reliable_publisher, session_config
from deploy.logs.reader import LogError, LogMessage, open_run_log

REPLAYED_LINKS = ("eth", "wifi", "sim")


@dataclass
class Item:
    key: str
    payload: bytes
    offset_ns: int  # recorded delivery time relative to the first replayed message
    delay_ns: int  # recorded delivery - send


@dataclass
class ReplaySchedule:
    """The messages to replay, with their recorded offsets (pure; no clock, no network)."""

    items: list[Item]
    duration_ns: int
    skipped: dict[str, int] = field(default_factory=dict)

    @staticmethod
    def build(messages: list[LogMessage], run_prefix: str, prefix: str | None, topics: list[str] | None,
              start_offset_s: float = 0.0) -> ReplaySchedule:
        """Select and order the messages; ``topics``: glob patterns on the original keys (``*`` matches ``/`` too)."""
        chosen: list[tuple[int, str, bytes, int]] = []
        skipped: dict[str, int] = {}
        if not messages:
            return ReplaySchedule([], 0, skipped)
        t_first = min(m.log_ns for m in messages)
        start_ns = t_first + int(round(start_offset_s * 1e9))
        for m in messages:
            if m.link not in REPLAYED_LINKS:
                skipped[m.link or "?"] = skipped.get(m.link or "?", 0) + 1
                continue
            key = m.topic if not m.topic.startswith("/") else f"{run_prefix}{m.topic}"
            if topics and not any(fnmatch.fnmatchcase(key, p) for p in topics):
                continue
            if m.log_ns < start_ns:
                continue
            if prefix is not None and (key == run_prefix or key.startswith(run_prefix + "/")):
                key = prefix + key[len(run_prefix):]
            chosen.append((m.log_ns, key, m.data, max(m.log_ns - m.publish_ns, 0)))
        chosen.sort(key=lambda c: c[0])
        if not chosen:
            return ReplaySchedule([], 0, skipped)
        t0 = chosen[0][0]
        items = [Item(key, data, t - t0, delay) for t, key, data, delay in chosen]
        return ReplaySchedule(items, items[-1].offset_ns, skipped)


class Controller:
    """Pause / resume / stop state shared by the control inputs and the publishing loop."""

    def __init__(self, paused: bool):
        self.lock = threading.Lock()
        self.paused = paused
        self.stop = False
        self.paused_since = time.monotonic_ns() if paused else None
        self.paused_total_ns = 0
        self.events: queue.Queue = queue.Queue()

    def command(self, what: str) -> None:
        with self.lock:
            now = time.monotonic_ns()
            if what == "toggle":
                what = "resume" if self.paused else "pause"
            if what == "pause" and not self.paused:
                self.paused, self.paused_since = True, now
            elif what == "resume" and self.paused:
                self.paused_total_ns += now - (self.paused_since or now)
                self.paused, self.paused_since = False, None
            elif what == "stop":
                self.stop = True
            else:
                return
        self.events.put(what)


def _sleep_until(target_ns: int, ctl: Controller) -> bool:
    """Sleep until monotonic time target_ns (shifted by pauses); False if stopped."""
    while True:
        if ctl.stop:
            return False
        with ctl.lock:
            paused, shift = ctl.paused, ctl.paused_total_ns
        if paused:
            time.sleep(0.01)
            continue
        left = target_ns + shift - time.monotonic_ns()
        if left <= 0:
            return True
        # coarse sleep, then a short spin: time.sleep overshoots by ~0.1 ms
        time.sleep(min(left - 300_000, 20_000_000) / 1e9 if left > 400_000 else 0)


def run_replay(schedule: ReplaySchedule, session: Any, rate: float, loop: bool, ctl: Controller,
               say: Any = print) -> dict[str, Any]:
    """Publish the schedule; returns timing statistics (lateness of each put vs its schedule)."""
    publishers: dict[str, Any] = {}
    late_ns: list[int] = []
    sent = 0
    passes = 0
    while True:
        passes += 1
        t0 = time.monotonic_ns()
        shift0 = ctl.paused_total_ns
        for item in schedule.items:
            due = t0 + int(item.offset_ns / rate)
            if not _sleep_until(due, ctl):
                return _stats(late_ns, sent, passes, stopped=True)
            pub = publishers.get(item.key)
            if pub is None:
                pub = publishers[item.key] = reliable_publisher(session, item.key)
            pub.put(item.payload, attachment=STAMP.pack(time.time_ns() - int(item.delay_ns / rate)))
            late_ns.append(time.monotonic_ns() - (due + ctl.paused_total_ns - shift0))
            sent += 1
        if not loop:
            break
        say(f"replay: end of log after {sent} messages; looping")
    return _stats(late_ns, sent, passes, stopped=False)


def _stats(late_ns: list[int], sent: int, passes: int, stopped: bool) -> dict[str, Any]:
    a = np.array(late_ns, dtype=float) / 1e6 if late_ns else np.zeros(1)
    return {"messages": sent, "passes": passes, "stopped": stopped, "lateness_ms_p50": float(np.percentile(a, 50)),
            "lateness_ms_p99": float(np.percentile(a, 99)), "lateness_ms_max": float(a.max())}


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("log", type=Path, help="a run.mcap file")
    p.add_argument("--rate", type=float, default=1.0, help="playback speed factor (default 1; 10 = ten times faster)")
    p.add_argument("--topics", default=None, metavar="GLOB,...",
                   help="replay only keys matching one of these glob patterns, e.g. '*/lab/truth,*/wifi/*/state'")
    p.add_argument("--prefix", default=None, help="replace the run prefix scdmpc/<run id> by this key prefix")
    p.add_argument("--start-offset", type=float, default=0.0, metavar="S", help="skip the first S seconds of the log")
    p.add_argument("--loop", action="store_true", help="start again at the end, until stopped")
    p.add_argument("--start-paused", action="store_true",
                   help="wait for resume (Enter, SIGUSR1, or `resume` on <prefix>/replay/control) before the first message")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--listen", default=None, metavar="ENDPOINT",
                   help="host a Zenoh router here (default: tcp/127.0.0.1:<free port>, printed)")
    g.add_argument("--connect", default=None, metavar="ENDPOINT", help="join the Zenoh router at this endpoint instead")
    p.add_argument("--stats", type=Path, default=None, help="write timing statistics (JSON) here at the end")


def _validate(args: argparse.Namespace) -> None:
    if not (args.rate > 0 and args.rate < 1e6):
        raise ConfigError(f"--rate: expected a positive factor, got {args.rate}")
    if args.start_offset < 0:
        raise ConfigError(f"--start-offset: expected seconds >= 0, got {args.start_offset}")
    for ep in (args.listen, args.connect):
        if ep is not None and not ep.startswith("tcp/127.0.0.1:"):
            raise ConfigError(f"endpoint {ep!r}: expected tcp/127.0.0.1:PORT (loopback only)")
    if args.prefix is not None and (not args.prefix or args.prefix.endswith("/") or "*" in args.prefix):
        raise ConfigError(f"--prefix {args.prefix!r}: expected a key prefix like replay/run1 (no wildcard, no trailing /)")


def cmd_replay(args: argparse.Namespace) -> int:
    _validate(args)
    try:
        log = open_run_log(args.log)
    except LogError as exc:
        print(f"scdmpc replay: error: {exc}", file=sys.stderr)
        return 2
    run_prefix = log.keys.prefix
    topics = [t.strip() for t in args.topics.split(",") if t.strip()] if args.topics else None
    schedule = ReplaySchedule.build(log.messages, run_prefix, args.prefix, topics, args.start_offset)
    for note in log.notes:
        print(f"note: {note}", file=sys.stderr)
    if not schedule.items:
        print("scdmpc replay: error: no message matches (check --topics and --start-offset)", file=sys.stderr)
        return 2
    prefix = args.prefix or run_prefix
    control_key = replay_control(prefix)
    if args.connect:
        cfg = session_config("client", connect=[args.connect])
        where = args.connect
    else:
        where = args.listen or endpoint(free_tcp_port())
        cfg = session_config("router", listen=[where])
    ctl = Controller(paused=args.start_paused)
    previous = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    signal.signal(signal.SIGINT, lambda *_: ctl.command("stop"))
    signal.signal(signal.SIGTERM, lambda *_: ctl.command("stop"))
    if hasattr(signal, "SIGUSR1"):
        signal.signal(signal.SIGUSR1, lambda *_: ctl.command("toggle"))
    stdin_thread = None
    if sys.stdin is not None and sys.stdin.isatty():
        def read_keys() -> None:
            while not ctl.stop:
                ready, _, _ = select.select([sys.stdin], [], [], 0.2)
                if ready and sys.stdin.readline() is not None:
                    ctl.command("toggle")
        stdin_thread = threading.Thread(target=read_keys, daemon=True)
        stdin_thread.start()
    try:
        with open_session(cfg) as session:
            sub = session.declare_subscriber(
                control_key, lambda s: ctl.command(s.payload.to_bytes().decode(errors="replace").strip()))
            print(f"replay: ready on {where}: {len(schedule.items)} messages, {schedule.duration_ns / 1e9:.3f} s of log "
                  f"at rate {args.rate:g} (keys under {prefix}/); control: {control_key}"
                  + (" - PAUSED, send resume" if args.start_paused else ""), flush=True)
            stats = run_replay(schedule, session, args.rate, args.loop, ctl,
                               say=lambda t: print(t, file=sys.stderr, flush=True))
            sub.undeclare()
    finally:
        ctl.stop = True
        for s, h in previous.items():
            signal.signal(s, h)
    print(f"replay: {'stopped' if stats['stopped'] else 'done'}: {stats['messages']} messages published, "
          f"lateness p50 {stats['lateness_ms_p50']:.3f} ms, p99 {stats['lateness_ms_p99']:.3f} ms", flush=True)
    if args.stats:
        write_json_atomic(args.stats, {**stats, "rate": args.rate, "log_duration_s": schedule.duration_ns / 1e9})
    return 0
