"""The lab's step clocks (wall-clock shell): when a step starts, when it ends, what ends it.

* ``simulated`` - publish step k's state list, wait until every live agent's command(s) and
  metrics for step k arrived, advance the plant by one period (reproducible; emulated delays cost
  wall time but change no decision). If nobody answers within twice ``lab.step_timeout_s`` (a
  message was lost on an emulated link), the step goes on without it, counted as a deadline miss.
  With modelled timing (``sim.timing``, :func:`common.config.fleet_modelled`: ``auto`` with any delay,
  jitter or loss) the lab runs the simulated time line instead (:mod:`lab_sim.modelled`): the delays,
  losses, computation times and deadlines decide, as in ``scdmpc sim``.
* ``realtime`` - wall-clock periods of dt x time_scale; the plant advances in its 50 Hz sub-steps
  as wall time passes and follows whatever command arrived; an answer that arrives after its
  period is a deadline miss. With ``lab.untimed_first_step`` the clock starts once every agent
  has answered step 0.

Both drive the same :class:`~lab_sim.core.LabCore`; :func:`finish_step` records the step.
"""

from __future__ import annotations

import json
import time
from typing import Any

import numpy as np

from common import codec
from common.transport import reliable_put

POLL_NS = 20_000_000


def run(lab: Any) -> None:
    """Wait for the launcher's start, then run the configured clock until the end or a stop."""
    wait_s = max(lab.cfg.lab.ready_timeout_s, 1.0) * 2
    deadline, waits = time.monotonic() + wait_s, 0
    while not lab.started.is_set() and not lab.stop_requested:
        if lab.start_waits != waits:  # the launcher says it is still bringing agents up
            deadline, waits = time.monotonic() + wait_s, lab.start_waits
        if time.monotonic() > deadline:
            lab.say("no start signal; giving up")
            return
        lab.pump(time.time_ns() + 50_000_000)
    if lab.stop_requested:
        return
    t0 = time.monotonic()
    try:
        if lab.modelled is not None:
            lab.modelled.run()
        elif lab.cfg.lab.clock == "simulated":
            run_simulated(lab)
        else:
            run_realtime(lab)
    finally:
        lab.stepping_s = time.monotonic() - t0


def record_truth(lab: Any, now: int) -> None:
    """Record the current step's true states (the state list with the plant's states), stamped ``now``."""
    lab.recorder.write(lab.keys.truth(), codec.encode(lab.core.truth), link="sim", src="lab", dst="recorder", publish_ns=now, log_ns=now)


def publish_states(lab: Any, step: int) -> None:
    """Begin ``step`` in the core and send its state list over the WiFi links (the recorder gets the true states)."""
    payload = codec.encode(lab.core.begin_step(step))
    now = time.time_ns()
    record_truth(lab, now)
    lab.schedule(lab.relay.state_list(lab.core.state_targets(), payload, now, lab.cfg.lab.wifi_copies), now)


def run_simulated(lab: Any) -> None:
    core = lab.core
    # an agent falls back after step_timeout_s; if its state list or command was lost on an emulated
    # link, nobody will answer: after twice that the step goes on without it (counted as a deadline miss)
    wait_s = 2 * lab.cfg.lab.step_timeout_s
    for step in range(core.n_steps):
        publish_states(lab, step)
        limit = time.monotonic() + wait_s
        late = False
        while not lab.stop_requested and not core.answered(step) and not core.all_gone:
            if time.monotonic() > limit:
                late = True
                lab.say(f"step {step}: no complete answer within {wait_s:g} s (a lost message?); going on")
                break
            lab.pump(time.time_ns() + POLL_NS)
        if lab.stop_requested or finish_step(lab, core.advance_plant(), late):
            return


def run_realtime(lab: Any) -> None:
    core, cfg = lab.core, lab.cfg
    period_wall = int(core.dt_ns * cfg.lab.time_scale)
    substeps = cfg.sim.plant_substeps
    t0 = time.time_ns() + 50_000_000
    lab.pump(t0)
    if cfg.lab.untimed_first_step:
        # the clock starts once every agent has answered step 0 (first solves from rest are the
        # slowest), like an experiment that starts when every controller is ready
        publish_states(lab, 0)
        limit = time.monotonic() + cfg.lab.ready_timeout_s
        while not lab.stop_requested and time.monotonic() < limit and not core.answered(0):
            lab.pump(time.time_ns() + POLL_NS)
        t0 = time.time_ns()
    lab.realtime_t0_ns = t0
    for step in range(core.n_steps):
        start = t0 + step * period_wall
        if step > 0 or not cfg.lab.untimed_first_step:
            publish_states(lab, step)
        substates: list[np.ndarray] = []
        for s in range(substeps):
            lab.pump(start + (s + 1) * (period_wall // substeps))
            if lab.stop_requested:
                return
            substates += core.advance_plant(1, s)
        if finish_step(lab, substates, bool(core.missing(step))):
            return


def finish_step(lab: Any, substates: list[np.ndarray], deadline_missed: bool, step_compute_ms: float | None = None,
                log_ns: int | None = None) -> bool:
    """Record the current step (log, viewers, progress), stamped ``log_ns`` (default: now); True when the run is
    over. step_compute_ms: the step's computation time (modelled timing; default: from the agents' metrics)."""
    core = lab.core
    done = core.finish_step(substates, deadline_missed, lab.inbox.overflows, step_compute_ms=step_compute_ms,
                            oversized=lab.inbox.oversized)
    record, now = done.record, time.time_ns() if log_ns is None else log_ns
    payload = codec.encode(record)
    lab.recorder.write(lab.keys.step_record(), payload, link="sim", src="lab", dst="recorder", publish_ns=now, log_ns=now)
    lab.viewer_pub.put(payload)  # for viewers (the live view); no agent subscribes
    lab.recorder.flush()
    progress = {"step": record.step + 1, "total": core.n_steps, "reached": done.reached,
                "lost": sorted(x.name for x in core.lost)}
    reliable_put(lab.session, lab.keys.progress(), json.dumps(progress).encode())
    return done.over
