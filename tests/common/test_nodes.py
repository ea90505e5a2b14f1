"""Node identity: wire form round trip, key segments, and the keys built from nodes."""

import pytest
from hypothesis import given
from hypothesis import strategies as st

from common.keys import Keys
from common.nodes import CENTRAL, LAB, Node, controller_nodes


@given(st.integers(0, 10_000))
def test_an_agent_round_trips_through_its_wire_form_and_its_key_segment(i):
    node = Node.agent(i)
    assert Node.from_wire(node.wire) == node and Node.parse(node.name) == node
    keys = Keys("r1")
    assert keys.node_of(keys.metrics(node)) == node and keys.agent_of(keys.egress(node)) == i
    assert keys.metrics(node) == keys.metrics(i)


def test_central_and_lab_are_not_agents():
    assert Node.from_wire(-1) == CENTRAL and Node.from_wire("lab") == LAB
    assert CENTRAL.name == "central" and CENTRAL.path == "central" and Node.agent(2).path == "agent/2"
    assert not CENTRAL.is_agent and not LAB.is_agent
    keys = Keys("r1")
    assert keys.node_of(keys.agent_alive(CENTRAL)) == CENTRAL and keys.agent_of(keys.metrics(CENTRAL)) is None
    assert keys.node_of(f"{keys.prefix}/agent/lab/plan") is None  # the lab is never an agent key's node
    assert keys.state(CENTRAL) == f"{keys.prefix}/wifi/central/state"


@pytest.mark.parametrize("bad", [-2, "x", True, 1.5])
def test_bad_wire_senders_are_refused(bad):
    with pytest.raises(ValueError):
        Node.from_wire(bad)


def test_controller_nodes_of_a_run():
    assert controller_nodes("cmpc", 5) == [CENTRAL]
    assert controller_nodes("scdmpc", 3) == [Node.agent(0), Node.agent(1), Node.agent(2)]
