"""The lab's shell of the simulated time line: the fleet in the simulated clock with modelled timing.

With ``sim.timing`` modelled (:func:`common.config.fleet_modelled`: ``auto`` as soon as a link has a delay, jitter
or loss) the lab runs the same :class:`~lab_sim.timeline.Timeline` as ``scdmpc sim``, and the agents' processes
run its activations. In simulated-time order, the lab sends the controller of each an
:class:`~common.messages.ActivationEvent` on ``P/timeline/<node>/event``; the controller runs it
(:func:`agent.controller.activate`), sends what it produced on its usual keys (protocol messages, commands,
metrics) and then an :class:`~common.messages.ActivationPart` per part; once the last part and everything it counts
have arrived, the time line charges the parts and sends their messages on. The messages' delays and losses, the
computation times (modelled from the solver work) and the deadlines are all on the simulated clock, so the fleet
makes the same decisions as ``scdmpc sim`` with the same settings, on any machine (tested). Activations that cannot
affect each other (:meth:`~lab_sim.timeline.Timeline.concurrent`: of different controllers, each due before
anything the others send can arrive) run at the same time, each in its agent's process. Wall time only
bounds how long the lab waits for an answer (twice ``lab.step_timeout_s``; then the activation counts as one that
did nothing).

The log records every delivery and drop of the time line on the same channels as the wall-clock fabric, stamped on
the simulated clock: the wall-clock time at which the run started plus the simulated time (``log_time`` the
arrival, ``publish_time`` the send), so the delays in the log are the modelled ones; and every activation event
(``P/timeline/<node>/event``), the controllers' exact inputs, which ``scdmpc rerun`` replays.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import numpy as np

from common import codec
from common.activation import Activation, Answer, Part
from common.errors import CodecError
from common.messages import ActivationEvent, ActivationPart
from common.nodes import LAB, Node
from lab_sim.core import Dropped

_WHAT = ("messages", "commands", "metrics", "parts")


class ModelledShell:
    """Runs the lab's time line with the controllers in their own processes (see the module docstring)."""

    def __init__(self, lab: Any):
        self.lab = lab
        self.timeline = lab.timeline
        self.pending: dict[Node, dict[str, list[Any]]] = {}  # what each controller sent for its current activation
        self.seq = 0
        self.base_ns = 0  # the wall-clock time of simulated time 0
        self.unanswered = 0  # activations whose answer did not come within the wait

    def take(self, node: Node, what: str, item: Any) -> None:
        """A checked message of ``node``'s (``what``: messages, commands, metrics or parts), for its activation."""
        self.pending.setdefault(node, {w: [] for w in _WHAT})[what].append(item)

    def on_part(self, key: str, payload: bytes, sent: int, recv: int) -> None:
        node = self.lab.keys.node_of(key)
        try:
            part = codec.decode(payload, ActivationPart)
        except CodecError as exc:
            return self.lab.malformed(key, str(exc), payload, sent, recv)
        if node is None or self.lab.core.node_of(node) is None or part.sender != node.wire:
            return self.lab.malformed(key, f"a part of {part.sender} on the key of {node}", payload, sent, recv)
        self.take(node, "parts", part)

    # -- the clock -------------------------------------------------------------------------------------
    def run(self) -> None:
        """Every step on the simulated time line: events and the plant's sub-steps interleaved, as in-process."""
        from lab_sim.clock import finish_step, record_truth

        lab, core, tl = self.lab, self.lab.core, self.timeline
        self.base_ns = time.time_ns()
        for step in range(core.n_steps):
            states_msg = core.begin_step(step)
            t0 = states_msg.sim_time_ns
            record_truth(lab, self.base_ns + t0)
            substates = tl.period(states_msg, self._drain)
            if substates is None:
                return
            if finish_step(lab, substates, bool(core.missing(step)), step_compute_ms=tl.step_compute_ms.pop(step, 0.0),
                           log_ns=self.base_ns + t0 + core.dt_ns):
                return

    def _drain(self, next_activation: Callable[[], Activation | None], until_ns: int | None = None) -> bool:
        """Run activations until there is none due (up to ``until_ns``: with those that may run at the same time,
        :meth:`Timeline.concurrent`, one per controller); False on a stop."""
        while (act := next_activation()) is not None:
            self.perform([act, *(self.timeline.concurrent(act, until_ns) if until_ns is not None else ())])
            if self.lab.stop_requested:
                return False
        self._record()
        self.lab.housekeeping()
        return not self.lab.stop_requested

    def perform(self, acts: list[Activation]) -> None:
        """Have each activation's controller run it (all at once: each of another controller) and hand the parts to
        the time line in order (a lost controller does nothing)."""
        lab, tl = self.lab, self.timeline
        sent: list[int | None] = []
        for act in acts:
            sent.append(self._send(act) if act.node in lab.core.expected() else None)
        answers = [self._answer(act.node, seq) if seq is not None else [] for act, seq in zip(acts, sent)]
        for act, parts in zip(acts, answers):
            for m in tl.finish(act, parts):
                at = self.base_ns + act.start_ns
                lab.recorder.write(lab.keys.metrics(act.node), codec.encode(m), link="sim", src=act.node.path,
                                   dst="lab", publish_ns=at, log_ns=at)
        self._record()

    def _send(self, act: Activation) -> int:
        """Send ``act`` to its controller (and record it: the controller's input, for scdmpc rerun); its number."""
        lab = self.lab
        self.seq += 1
        ev = ActivationEvent(sender=LAB.wire, step=lab.core.step, seq=self.seq, kind=act.kind, start_ns=act.start_ns,
                             deadline_ns=-1 if act.deadline_ns is None else act.deadline_ns,
                             payload=np.frombuffer(act.payload, dtype=np.uint8))
        payload, at = codec.encode(ev), self.base_ns + act.start_ns
        lab.pub(lab.keys.event(act.node)).put(payload)
        lab.recorder.write(lab.keys.event(act.node), payload, link="sim", src="lab", dst=act.node.path, publish_ns=at,
                           log_ns=at)
        return self.seq

    def _answer(self, node: Node, seq: int) -> list[Part]:
        """Wait for the parts of activation ``seq`` and what they count; none if ``node`` is lost or stays silent."""
        lab = self.lab
        limit = time.monotonic() + 2 * lab.cfg.lab.step_timeout_s
        while (parts := self._assemble(node, seq)) is None:
            if lab.stop_requested or node not in lab.core.expected():
                return []
            if time.monotonic() > limit:
                self.unanswered += 1
                lab.say(f"{node.name}: no answer to its activation {seq} within {2 * lab.cfg.lab.step_timeout_s:g} s; "
                        "going on as if it did nothing")
                return []
            item = lab.inbox.get(0.05)
            if item is None:
                lab.housekeeping()
            else:
                lab._handle(*item)
        return parts

    def _assemble(self, node: Node, seq: int) -> list[Part] | None:
        """The parts of activation ``seq`` once its last part and everything the parts count have arrived, else None."""
        box = self.pending.get(node)
        if box is None:
            return None
        for p in [p for p in box["parts"] if p.seq != seq]:  # the late answer to an activation given up: dropped, with
            for w in ("messages", "commands", "metrics"):  # what it counts (sent before it)
                _take(box[w], getattr(p, w))
        box["parts"] = [p for p in box["parts"] if p.seq == seq]
        got: list[ActivationPart] = sorted(box["parts"], key=lambda p: p.part)
        if not got or not got[-1].last or [p.part for p in got] != list(range(len(got))):
            return None  # a part is still on its way
        if got[0].empty:
            box["parts"].clear()
            return []
        for what in ("messages", "commands", "metrics"):
            if len(box[what]) < sum(getattr(p, what) for p in got):
                return None
        out = []
        for p in got:
            messages, commands, metrics = (_take(box[w], getattr(p, w)) for w in ("messages", "commands", "metrics"))
            out.append(Part(messages, p.effort, Answer(tuple(commands), metrics[0]) if metrics else None,
                            None if p.begins_step < 0 else p.begins_step))
        box["parts"].clear()
        return out

    def _record(self) -> None:
        """Record the time line's deliveries and drops so far, on the simulated clock."""
        lab, log = self.lab, self.timeline.log
        for ev, at in log:
            link, kind = ("dropped", ev.cause) if isinstance(ev, Dropped) else (ev.kind, None)
            lab.recorder.write(lab._topic(ev), ev.payload, link=link, kind=kind, src=ev.src.path, dst=lab._dst_label(ev),
                               publish_ns=self.base_ns + ev.sent_ns, log_ns=self.base_ns + at)
        log.clear()


def _take(items: list[Any], n: int) -> list[Any]:
    taken = items[:n]
    del items[:n]
    return taken
