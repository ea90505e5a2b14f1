"""``scdmpc bench relay``: the lab's Ethernet fabric at the message rate of an N-vehicle fleet, beside a floor.

For each N the bench plays every agent from one client session: it publishes plausible plan messages (4
vehicles x horizon x 5 floats, a sub-graph of 4, so 3 deliveries each) on the agents' egress keys at the rate
a closed-loop fleet of N produces (protocol messages per agent and step, measured on the in-process sim's
first 4 s), and times each delivery at its receiver on the link keys. Two relays are loaded the same way:

* ``lab``: the lab process of a real run (``lab_sim``: checks, delay emulation, recording), kept at step 0;
* ``floor``: a bare Python relay in a process of its own: the same Zenoh router set-up and one thread that
  re-puts the received bytes on the same link keys after the same delay, without decoding, checking or
  recording. What it adds is what any Python relay on this machine adds; the lab's excess over it is the lab's.

Reported per relay: added latency at the receiver (arrival - send - configured delay; p50, p99, max), the
relay process's CPU share, and the machine's CPU time stolen by the hypervisor during the load (the noise
that no relay design removes). For the lab also ``lab_p99_ms``: the same added latency at the moment the lab
handed the message to Zenoh, from the recorded log (its ``log_time``), so the receiver's own part is apart.
"""

from __future__ import annotations

import argparse
import heapq
import multiprocessing
import os
import queue
import secrets
import shutil
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from common.codec import encode
from common.config import Config, load_config
from common.errors import ConfigError
from common.families import family_scenario
from common.keys import Keys
from common.messages import PlanMessage
from common.runspec import RunSpec
from common.transport import (
    STAMP,
    endpoint,
    free_tcp_port,
    open_session,
    read_stamp,
    reliable_publisher,
    reliable_put,
    session_config,
    stamp_now,
)
from deploy import inprocess
from deploy.fleet.launch import Fleet
from deploy.logs.reader import iter_log

FAN_OUT = 3  # receivers of each message: the next three agents (a sub-graph of 4)


def _receivers(i: int, n: int) -> list[int]:
    return [(i + k) % n for k in range(1, FAN_OUT + 1)]


def messages_per_agent_step(n: int, config: Path | None = None, overrides: tuple[str, ...] | list[str] = ()) -> float:
    """Protocol messages one agent sends per step in closed loop (measured on the in-process sim, the formation family:
    up to 20 vehicles)."""
    short = load_config(config, [*overrides, "sim.duration_s=4"])
    out = inprocess.simulate(family_scenario("formation", n, 1, short), short, "scdmpc")
    return out.messages / out.summary["steps"] / n


def _payloads(n: int, cfg: Config) -> list[bytes]:
    """Agent i's message: plausible plans (inside the area, within the vehicles' limits: the lab checks every
    message) of step 0, where the lab stays."""
    out = []
    for i in range(n):
        ids = np.array(sorted({i, *_receivers(i, n)}), dtype=np.int64)
        plans = np.random.default_rng(i).uniform([1.0, 1.0, -3.0, 0.0, -0.5], [3.0, 3.0, 3.0, 0.8, 0.5],
                                                 size=(len(ids), cfg.controller.horizon_steps + 1, 5))
        out.append(encode(PlanMessage(sender=i, step=0, outer=0, round=0, phase=0, vehicle_ids=ids, plans=plans)))
    return out


def _cpu_seconds(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _machine_ticks() -> tuple[int, int]:
    """(all, stolen) CPU time of the machine so far [clock ticks], from /proc/stat."""
    values = [int(v) for v in Path("/proc/stat").read_text().split("\n", 1)[0].split()[1:]]
    return sum(values), values[7] if len(values) > 7 else 0


def _load(session: Any, keys: Keys, n: int, payloads: list[bytes], rate: float, seconds: float, delay_ns: float,
          relay_pid: int) -> dict[str, Any]:
    """Publish at ``rate`` for ``seconds`` and time every delivery; the relay's CPU and the machine's steal."""
    added: list[float] = []
    lock = threading.Lock()

    def on_link(sample: Any) -> None:
        sent = read_stamp(sample)
        if sent is not None:
            with lock:
                added.append((time.time_ns() - sent - delay_ns) / 1e6)

    sub = session.declare_subscriber(keys.all_links(), on_link)
    pubs = [reliable_publisher(session, keys.egress(i)) for i in range(n)]
    time.sleep(0.5)
    cpu0, t0, ticks0 = _cpu_seconds(relay_pid), time.monotonic(), _machine_ticks()
    period, sent, start = 1.0 / rate, 0, time.monotonic()
    while time.monotonic() - start < seconds:
        pubs[sent % n].put(payloads[sent % n], attachment=stamp_now())
        sent += 1
        pause = start + sent * period - time.monotonic()
        if pause > 0:
            time.sleep(pause)
    time.sleep(0.5)
    cpu1, t1, ticks1 = _cpu_seconds(relay_pid), time.monotonic(), _machine_ticks()
    sub.undeclare()
    with lock:
        arr = np.array(added)
    if arr.size == 0:
        raise ConfigError(f"bench relay: none of {sent} messages was delivered")
    return {"sent": sent, "delivered": int(arr.size), "added_p50_ms": round(float(np.percentile(arr, 50)), 3),
            "added_p99_ms": round(float(np.percentile(arr, 99)), 3), "added_max_ms": round(float(arr.max()), 3),
            "cpu_share": round((cpu1 - cpu0) / (t1 - t0), 3),
            "steal_share": round((ticks1[1] - ticks0[1]) / max(ticks1[0] - ticks0[0], 1), 4)}


def _lab_row(n: int, args: argparse.Namespace, cfg: Config, rate: float, payloads: list[bytes], work: Path) -> dict:
    """The lab process of a run without agents (the bench fakes their tokens), loaded; its log read back."""
    spec = RunSpec(f"bench{secrets.token_hex(3)}", endpoint(free_tcp_port()), "scdmpc", cfg,
                   family_scenario("formation", n, 1, cfg), work)
    spec.write(work / "run_spec.json")
    keys = Keys(spec.run_id)
    fleet = Fleet(spec, work, quiet=True)
    try:
        fleet.start_lab()
        with open_session(session_config("client", connect=[spec.endpoint])) as s:
            fleet.wait_alive(s, [keys.lab_alive()], 30, "lab")
            tokens = [s.liveliness().declare_token(keys.agent_alive(i)) for i in range(n)]
            reliable_put(s, keys.control(), b"start")
            row = _load(s, keys, n, payloads, rate, args.seconds, args.eth_delay * 1e6, fleet.procs["lab"].pid)
            for t in tokens:
                t.undeclare()
            reliable_put(s, keys.control(), b"stop")
    finally:
        fleet.shutdown()
    at_lab = [(m.log_ns - m.publish_ns) / 1e6 - args.eth_delay for m in iter_log(work / "run.mcap", decode=False)
              if m.link == "eth"]
    return {**row, "lab_p99_ms": round(float(np.percentile(at_lab, 99)), 3) if at_lab else None}


def bare_relay(listen: str, run_id: str, n: int, delay_ns: int, ready: Any, stop: Any) -> None:
    """The floor: receive on the egress keys, put the same bytes on the link keys after ``delay_ns``."""
    keys, inbox, due = Keys(run_id), queue.SimpleQueue(), []
    with open_session(session_config("router", listen=[listen])) as session:
        sub = session.declare_subscriber(keys.all_egress(), lambda smp: inbox.put(
            (str(smp.key_expr), smp.payload.to_bytes(), read_stamp(smp))))
        pubs = {(i, j): reliable_publisher(session, keys.link(i, j)) for i in range(n) for j in _receivers(i, n)}
        ready.set()
        seq = 0
        while not stop.is_set():
            now = time.time_ns()
            while due and due[0][0] <= now:
                _, _, link, payload, sent = heapq.heappop(due)
                pubs[link].put(payload, attachment=STAMP.pack(sent))
            try:
                key, payload, sent = inbox.get(timeout=min((due[0][0] - now) / 1e9, 0.05) if due else 0.05)
            except queue.Empty:
                continue
            i = keys.agent_of(key)
            for j in _receivers(i, n) if i is not None and sent is not None else ():
                seq += 1
                heapq.heappush(due, (sent + delay_ns, seq, (i, j), payload, sent))
        sub.undeclare()


def _floor_row(n: int, args: argparse.Namespace, rate: float, payloads: list[bytes]) -> dict:
    ctx = multiprocessing.get_context("spawn")
    ready, stop = ctx.Event(), ctx.Event()
    listen, run_id = endpoint(free_tcp_port()), f"floor{secrets.token_hex(3)}"
    proc = ctx.Process(target=bare_relay, args=(listen, run_id, n, int(args.eth_delay * 1e6), ready, stop), daemon=True)
    proc.start()
    try:
        if not ready.wait(30):
            raise ConfigError("bench relay: the bare relay did not come up within 30 s")
        with open_session(session_config("client", connect=[listen])) as s:
            return _load(s, Keys(run_id), n, payloads, rate, args.seconds, args.eth_delay * 1e6, proc.pid)
    finally:
        stop.set()
        proc.join(10)
        if proc.is_alive():
            proc.kill()
            proc.join()


def bench_relay(args: argparse.Namespace) -> list[dict]:
    """Per N: the lab and the floor, loaded the same way, one after the other (``--rounds`` times, interleaved)."""
    rows = []
    for n in args.vehicles or [16]:
        # one session plays every agent: without access control (which would refuse that); the lab is to stay at
        # step 0, where the step of the bench's messages is plausible (common/sanity.py)
        cfg = load_config(args.config, [*args.overrides, f"network.eth.delay_ms={args.eth_delay}", "network.eth.jitter_ms=0",
                                        "lab.access_control=false", "lab.step_timeout_s=600"])
        per_agent = messages_per_agent_step(n, args.config, args.overrides)
        rate, payloads = per_agent * n / cfg.controller.dt_s, _payloads(n, cfg)
        base = {"vehicles": n, "msgs_per_agent_step": round(per_agent, 3), "egress_per_s": round(rate, 1),
                "eth_delay_ms": args.eth_delay}
        for round_ in range(1, args.rounds + 1):
            work = Path(tempfile.mkdtemp(prefix="scdmpc-bench-relay-"))
            try:
                rows.append({**base, "relay": "lab", "round": round_, **_lab_row(n, args, cfg, rate, payloads, work)})
            except BaseException:
                print(f"bench relay: the lab's run folder is kept in {work}", file=sys.stderr)
                raise
            shutil.rmtree(work, ignore_errors=True)
            print(f"relay: {rows[-1]}", file=sys.stderr)
            rows.append({**base, "relay": "floor", "round": round_, **_floor_row(n, args, rate, payloads)})
            print(f"relay: {rows[-1]}", file=sys.stderr)
    return rows
