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
from dataclasses import replace
from typing import Any

import numpy as np

from common.config import LINK_NAME, LinkSettings, NetworkConfig
from common.errors import ConfigError


def wifi_link(i: int) -> str:
    return f"wifi:{i}"


def eth_link(src: int, dst: int) -> str:
    return f"eth:{src}->{dst}"


class NetworkModel:
    """Draws delivery delays for messages on named links; settings can change at run time."""

    def __init__(self, cfg: NetworkConfig):
        self.cfg = cfg
        self._overrides = dict(cfg.links)
        self._rngs: dict[str, np.random.Generator] = {}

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
