"""The agent shell subscribes to its current neighbours' links only, and follows graph changes."""

import time

from agent.process import AgentShell
from common.config import build_config
from common.keys import Keys
from common.nodes import Node
from common.runspec import RunSpec
from common.scenario import formation
from common.transport import endpoint, free_tcp_port, open_session, session_config


def _matching(pub, expected: bool, timeout_s: float = 5.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pub.matching_status.matching == expected:
            return True
        time.sleep(0.005)
    return False


def test_subscriptions_follow_the_neighbour_set(tmp_path):
    cfg = build_config({}, [])
    port = free_tcp_port()
    spec = RunSpec("subtest", endpoint(port), "scdmpc", cfg, formation(4, 1, cfg), tmp_path)
    keys = Keys(spec.run_id)
    with open_session(session_config("router", listen=[endpoint(port)])) as router:
        pubs = {q: router.declare_publisher(keys.link(q, 0)) for q in (1, 2, 3)}
        shell = AgentShell(spec, Node.agent(0))
        with open_session(session_config("client", connect=[spec.endpoint])) as client:
            shell.session = client
            shell._subscribe({1, 2})
            assert _matching(pubs[1], True) and _matching(pubs[2], True)
            assert _matching(pubs[3], False, 0.3)
            shell._subscribe({3})
            assert _matching(pubs[3], True) and _matching(pubs[1], False) and _matching(pubs[2], False)
            assert set(shell.link_subs) == {3}
            # never a wildcard: every declared key is one link to this agent
            assert all(sub.key_expr == keys.link(q, 0) for q, sub in shell.link_subs.items())
            shell._subscribe(set())
            assert _matching(pubs[3], False)
