"""Zenoh session set-up: the one place that builds session configs (DESIGN.md §4; Zenoh notes).

Multicast and gossip scouting are off, endpoints are explicit loopback TCP, shared memory is off
(a shared-memory transfer would bypass the emulated fabric), and every session is closed on every
exit path by :func:`open_session` used as a context manager.
"""

from __future__ import annotations

import contextlib
import json
import queue
import socket
import struct
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import zenoh

from common.access import Credential
from common.errors import ScdmpcError

STAMP = struct.Struct("<q")  # attachment: send time [ns, wall clock]


def session_config(mode: str, listen: list[str] | None = None, connect: list[str] | None = None,
                   credential: Credential | None = None, users: Path | None = None, acl: dict[str, Any] | None = None,
                   lease_s: float | None = None) -> zenoh.Config:
    """Config for a ``router``, ``peer`` or ``client`` session on explicit endpoints.

    ``credential``: the user name and password this session presents (:mod:`common.access`); ``users``: the
    user:password dictionary a router authenticates clients against; ``acl``: its access-control list;
    ``lease_s``: the lease after which a silent peer (a dead process, a host whose link is down) is lost.
    """
    cfg = zenoh.Config()
    cfg.insert_json5("mode", json.dumps(mode))
    cfg.insert_json5("scouting/multicast/enabled", "false")
    cfg.insert_json5("scouting/gossip/enabled", "false")
    cfg.insert_json5("transport/shared_memory/enabled", "false")
    cfg.insert_json5("listen/endpoints", json.dumps(listen or []))
    cfg.insert_json5("connect/endpoints", json.dumps(connect or []))
    if mode == "client":
        # keep retrying while the router comes up instead of failing at once
        cfg.insert_json5("connect/timeout_ms", "10000")
    if credential is not None or users is not None:
        auth: dict[str, str] = credential.to_dict() if credential is not None else {}
        if users is not None:
            auth["dictionary_file"] = str(users)
        cfg.insert_json5("transport/auth/usrpwd", json.dumps(auth))
    if acl is not None:
        cfg.insert_json5("access_control", json.dumps(acl))
    if lease_s is not None:
        cfg.insert_json5("transport/link/tx/lease", str(int(lease_s * 1000)))
    return cfg


@contextlib.contextmanager
def open_session(cfg: zenoh.Config) -> Iterator[zenoh.Session]:
    """Open a session and close it on every exit path (an open session can hang the interpreter); a session
    that cannot be opened (a bad or taken endpoint) is a one-line :class:`ScdmpcError`."""
    try:
        session = zenoh.open(cfg)
    except zenoh.ZError as exc:
        where = ", ".join(f"{k} {v}" for k, v in (("listen", cfg.get_json("listen/endpoints")),
                                                   ("connect", cfg.get_json("connect/endpoints"))) if v != "[]")
        raise ScdmpcError(f"cannot open a Zenoh session ({where}): {str(exc).split(' at /')[0]}") from None
    try:
        yield session
    finally:
        with contextlib.suppress(Exception):
            session.close()


def free_tcp_port(address: str = "127.0.0.1") -> int:
    """A currently free TCP port on ``address`` of this machine (for parallel runs and tests)."""
    with socket.socket(socket.AF_INET6 if ":" in address else socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((address, 0))
        return int(s.getsockname()[1])


def endpoint(port: int, address: str = "127.0.0.1") -> str:
    return f"tcp/[{address}]:{port}" if ":" in address else f"tcp/{address}:{port}"


def stamp_now() -> bytes:
    return STAMP.pack(time.time_ns())


def read_stamp(sample: Any) -> int | None:
    """The send time carried in a sample's attachment, or None."""
    att = sample.attachment
    if att is None:
        return None
    raw = att.to_bytes()
    if len(raw) != STAMP.size:
        return None
    return int(STAMP.unpack(raw)[0])


def reliable_publisher(session: zenoh.Session, key: str) -> zenoh.Publisher:
    """A publisher that sends at once (express), reliably, and blocks rather than drops when congested."""
    return session.declare_publisher(key, express=True, congestion_control=zenoh.CongestionControl.BLOCK,
                                     reliability=zenoh.Reliability.RELIABLE)


def viewer_publisher(session: zenoh.Session, key: str) -> Any:
    """A publisher for viewers (the live view): it drops rather than waits when a subscriber is slow, so no
    viewer can stall the publishing process."""
    return session.declare_publisher(key, express=True, congestion_control=zenoh.CongestionControl.DROP)


def reliable_put(session: zenoh.Session, key: str, payload: bytes) -> None:
    session.put(key, payload, express=True, congestion_control=zenoh.CongestionControl.BLOCK)


class Inbox:
    """The bounded queue that Zenoh callbacks fill (never blocking, never calling Zenoh); one thread drains it.

    Each item is (kind, key, payload bytes, send stamp or None, receive time [ns], sample kind). Bounded
    in count and in bytes: a sample that does not fit is dropped and counted in :attr:`overflows`; one
    larger than ``max_message_bytes`` is dropped unread and counted in :attr:`oversized`.
    """

    def __init__(self, capacity: int, max_bytes: int = 64 << 20, max_message_bytes: int = 1 << 20):
        self._queue: queue.Queue = queue.Queue(maxsize=capacity)
        self.max_bytes, self.max_message_bytes = max_bytes, max_message_bytes
        self.overflows = 0
        self.oversized = 0
        self._bytes = 0
        self._lock = threading.Lock()

    @staticmethod
    def for_config(capacity: int, lab: Any) -> Inbox:
        """An inbox of ``capacity`` samples with the byte limits of the ``[lab]`` config."""
        return Inbox(capacity, int(lab.inbox_max_mb * 1e6), int(lab.max_message_kb * 1e3))

    def handler(self, kind: str) -> Any:
        """A Zenoh callback that files samples under ``kind``."""
        return lambda sample: self.put(kind, sample)

    def put(self, kind: str, sample: Any) -> None:
        size = len(sample.payload)
        if size > self.max_message_bytes:
            self.oversized += 1
            return
        with self._lock:
            if self._bytes + size > self.max_bytes:
                self.overflows += 1
                return
            self._bytes += size
        try:
            self._queue.put_nowait((kind, str(sample.key_expr), sample.payload.to_bytes(), read_stamp(sample),
                                    time.time_ns(), str(sample.kind)))
        except queue.Full:
            with self._lock:
                self._bytes -= size
            self.overflows += 1

    def get(self, timeout_s: float) -> tuple | None:
        """The next item, or None after ``timeout_s``."""
        try:
            item = self._queue.get(timeout=max(timeout_s, 0.0))
        except queue.Empty:
            return None
        with self._lock:
            self._bytes -= len(item[2])
        return item
