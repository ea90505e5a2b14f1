"""Emulated links (pure): per-link delay, jitter and loss for the WiFi and Ethernet of the lab.

Link names: ``wifi:<i>`` (vehicle i <-> its compute node, both directions), ``eth:<q>-><j>``
(compute node q -> compute node j). Settings (:class:`common.config.NetworkConfig`) resolve as:
per-link override, else the default of the link kind. A message's delay is drawn from a normal
distribution with mean ``delay_ms`` and standard deviation ``jitter_ms``, clipped at 0; it is lost
with probability ``loss``. Messages of one link may overtake each other when the jitter is large,
as on a real jittery link. Every link has its own random stream, seeded from the run seed and the
link name, so a run's network is reproducible. Settings can change at run time
(:meth:`NetworkModel.update`).
"""

from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from common.config import LINK_NAME, LinkSettings, NetworkConfig
from common.errors import ConfigError
from common.nodes import Node


def wifi_link(node: Node | int) -> str:
    """The WiFi link of a vehicle's compute node; the central controller's state list uses ``wifi:0``'s settings."""
    return f"wifi:{_vehicle(node)}"


def eth_link(src: Node | int, dst: Node | int) -> str:
    return f"eth:{_vehicle(src)}->{_vehicle(dst)}"


def _vehicle(node: Node | int) -> int:
    if isinstance(node, Node):
        return node.vehicle if node.is_agent else 0
    return int(node)


class NetworkModel:
    """Draws delivery delays for messages on named links; settings can change at run time."""

    def __init__(self, cfg: NetworkConfig):
        self.cfg = cfg
        self._overrides = dict(cfg.links)
        self._rngs: dict[str, np.random.Generator] = {}

    @property
    def overrides(self) -> dict[str, LinkSettings]:
        """The per-link settings in force (from the config and from :meth:`update`)."""
        return dict(self._overrides)

    def settings(self, link: str) -> LinkSettings:
        if link in self._overrides:
            return self._overrides[link]
        return self.cfg.wifi if link.startswith("wifi") else self.cfg.eth

    def _rng(self, link: str) -> np.random.Generator:
        if link not in self._rngs:
            digest = hashlib.sha256(f"{self.cfg.seed}/{link}".encode()).digest()
            self._rngs[link] = np.random.default_rng(int.from_bytes(digest[:8], "little"))
        return self._rngs[link]

    def draw(self, link: str) -> int | None:
        """Delay [ns] for one message on the link, or None if the message is lost."""
        s = self.settings(link)
        rng = self._rng(link)
        if s.loss > 0 and rng.random() < s.loss:
            return None
        delay = s.delay_ms + (s.jitter_ms * rng.standard_normal() if s.jitter_ms > 0 else 0.0)
        return int(round(max(delay, 0.0) * 1e6))

    def update(self, target: str, settings: dict[str, Any]) -> str:
        """Change link settings: target ``wifi`` or ``eth`` (every link of the kind) or one link name.

        Returns a one-line description of the change; raises ConfigError for bad input.
        """
        if target in ("wifi", "eth"):
            base = getattr(self.cfg, target)
            new = LinkSettings.parse(settings, target, base)
            self.cfg = replace(self.cfg, **{target: new})
            self._overrides = {k: v for k, v in self._overrides.items() if not k.startswith(target)}
            return f"{target} (all links): {new}"
        if not LINK_NAME.match(target):
            raise ConfigError(f"link {target!r}: expected wifi, eth, wifi:<i> or eth:<q>-><j>")
        new = LinkSettings.parse(settings, target, self.settings(target))
        self._overrides[target] = new
        return f"{target}: {new}"


class DelayHistogram:
    """Fixed-memory delay statistics: count, mean, std and percentiles from 10 us bins up to 2 s."""

    BIN_MS = 0.01
    BINS = 200_000

    def __init__(self) -> None:
        self.counts = np.zeros(self.BINS + 1, dtype=np.int64)
        self.n = 0
        self.total = 0.0
        self.total_sq = 0.0

    def add(self, ms: float) -> None:
        self.counts[min(max(int(ms / self.BIN_MS), 0), self.BINS)] += 1
        self.n += 1
        self.total += ms
        self.total_sq += ms * ms

    def percentile(self, q: float) -> float | None:
        if not self.n:
            return None
        idx = int(np.searchsorted(np.cumsum(self.counts), q / 100 * self.n))
        return (idx + 0.5) * self.BIN_MS

    def summary(self) -> dict[str, float | int | None]:
        mean = self.total / self.n if self.n else None
        std = math.sqrt(max(self.total_sq / self.n - mean * mean, 0.0)) if self.n else None
        return {"count": self.n, "p50": self.percentile(50), "p99": self.percentile(99), "mean": mean, "std": std}


MALFORMED_KEYS = 32  # keys counted by name in messages_malformed
OTHER_KEYS = "(other keys)"


@dataclass
class NetStats:
    """Counters and measured delays (delivery - send) per link kind; fixed memory."""

    relayed: int = 0
    dropped: dict[str, int] = field(default_factory=lambda: {"eth": 0, "wifi": 0, "unmatched": 0, "inbox_full": 0,
                                                             "oversized": 0})
    malformed: dict[str, int] = field(default_factory=dict)  # per key, the first MALFORMED_KEYS keys; then OTHER_KEYS
    delays: dict[str, DelayHistogram] = field(default_factory=lambda: {"eth": DelayHistogram(), "wifi": DelayHistogram()})

    def count_malformed(self, key: str) -> int:
        """Count a malformed message on ``key`` (a key beyond the first MALFORMED_KEYS counts under OTHER_KEYS, so a
        flood of distinct keys cannot grow the table); returns the count of its entry."""
        entry = key if key in self.malformed or len(self.malformed) < MALFORMED_KEYS else OTHER_KEYS
        self.malformed[entry] = self.malformed.get(entry, 0) + 1
        return self.malformed[entry]

    def delay(self, kind: str, ms: float) -> None:
        self.delays[kind].add(ms)

    def summary(self) -> dict[str, Any]:
        out: dict[str, Any] = {"messages_relayed": self.relayed, "messages_dropped": dict(self.dropped),
                               "messages_malformed": dict(self.malformed)}
        for kind, hist in self.delays.items():
            out[f"{kind}_delay_ms"] = hist.summary()
        return out
