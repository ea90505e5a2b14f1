"""The Foxglove view of a run: ``scdmpc export`` (a viewer-ready MCAP file) and the live view.

Both are the same pure core (:class:`deploy.foxglove.view.FleetView`: step records, agent metrics
and protocol messages in, viewing messages on simulated time out) with a different sink: an
indexed MCAP file (:mod:`deploy.foxglove.export`) or the Foxglove SDK's WebSocket server
(:mod:`deploy.foxglove.live`). The 3D scene uses the official ``foxglove.SceneUpdate`` protobuf
schema and message classes of the ``foxglove-sdk`` package (the optional extra ``foxglove``); the
project's own channels are JSON with full JSON Schemas.
"""

from __future__ import annotations

from typing import Any

from common.errors import ConfigError


def sdk() -> Any:
    """The ``foxglove`` package, or a one-line error saying how to install it."""
    try:
        import foxglove
    except ImportError:
        raise ConfigError("the Foxglove view needs the optional extra: pip install -e '.[foxglove]' "
                          "(the foxglove-sdk package)") from None
    return foxglove
