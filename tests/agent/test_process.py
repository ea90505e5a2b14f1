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


def _realtime_shell(tmp_path, n: int, overrides=()):
    cfg = build_config({}, ["lab.clock=realtime", *overrides])
    return AgentShell(RunSpec("gate", endpoint(7447), "scdmpc", cfg, formation(n, 1, cfg), tmp_path), Node.agent(0))


def test_a_real_time_agent_on_a_crowded_machine_starts_led_and_one_with_room_solves_alike(tmp_path, monkeypatch):
    import os
    monkeypatch.setattr(os, "sched_getaffinity", lambda _pid: {0, 1}, raising=False)
    crowded = _realtime_shell(tmp_path, 8)._alike_gate()  # 4 agents a core: more than committed_alike_agents_per_core
    assert not crowded.ready and crowded.hold == crowded.holdoff_steps
    assert _realtime_shell(tmp_path, 4)._alike_gate().ready  # 2 a core
    assert _realtime_shell(tmp_path, 8, ["controller.committed_alike_agents_per_core=4"])._alike_gate().ready
    assert _realtime_shell(tmp_path, 8, ["lab.time_scale=2"])._alike_gate().ready  # twice the wall time a step


def test_a_slow_real_time_step_makes_the_next_commits_say_the_agent_has_no_time_to_solve_alike(tmp_path):
    from agent.committed import AlikeGate, CommittedAgent

    shell = _realtime_shell(tmp_path, 2)
    shell.core = CommittedAgent(0, shell.spec.scenario.paths(shell.cfg), shell.cfg, None)
    shell.alike_gate = AlikeGate(0.6, 3)
    shell._observe_time(0, 10 * shell.period_ns)  # the untimed first step does not count
    assert shell.core.alike_ready
    shell._observe_time(5, int(0.5 * shell.period_ns))
    assert shell.core.alike_ready
    shell._observe_time(6, int(0.7 * shell.period_ns))
    assert not shell.core.alike_ready
    for step in (7, 8):
        shell._observe_time(step, 0)
        assert not shell.core.alike_ready
    shell._observe_time(9, 0)
    assert shell.core.alike_ready
