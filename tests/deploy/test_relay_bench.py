"""The relay benchmark's floor: a bare relay that forwards what the lab would, no sooner than the delay."""

from __future__ import annotations

import threading
import time

from common.keys import Keys
from common.transport import (
    endpoint,
    free_tcp_port,
    open_session,
    read_stamp,
    reliable_publisher,
    session_config,
    stamp_now,
)
from deploy.study.relay_bench import FAN_OUT, bare_relay


def test_the_bare_relay_forwards_each_message_to_its_receivers_after_the_delay():
    n, delay_ns, run_id = 5, 30_000_000, "floortest"
    listen, keys = endpoint(free_tcp_port()), Keys(run_id)
    ready, stop = threading.Event(), threading.Event()
    relay = threading.Thread(target=bare_relay, args=(listen, run_id, n, delay_ns, ready, stop), daemon=True)
    relay.start()
    got: list[tuple[str, int, bytes]] = []
    lock = threading.Lock()
    try:
        assert ready.wait(30)
        with open_session(session_config("client", connect=[listen])) as s:
            def on_link(sample) -> None:
                with lock:
                    got.append((str(sample.key_expr), time.time_ns() - read_stamp(sample), sample.payload.to_bytes()))

            sub = s.declare_subscriber(keys.all_links(), on_link)
            pub = reliable_publisher(s, keys.egress(3))
            time.sleep(0.5)
            pub.put(b"plans of agent 3", attachment=stamp_now())
            deadline = time.monotonic() + 10
            while time.monotonic() < deadline:
                with lock:
                    if len(got) >= FAN_OUT:
                        break
                time.sleep(0.01)
            time.sleep(0.2)  # nothing more comes
            sub.undeclare()
    finally:
        stop.set()
        relay.join(10)
    assert not relay.is_alive()
    assert sorted(k for k, _, _ in got) == sorted(keys.link(3, j) for j in (4, 0, 1))
    assert all(p == b"plans of agent 3" and waited >= delay_ns for _, waited, p in got)
