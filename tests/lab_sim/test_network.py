"""The link model: settings resolution, reproducible per-link streams, delay and loss statistics, updates."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from common.config import LinkSettings, build_config
from common.errors import ConfigError
from common.nodes import CENTRAL, Node
from lab_sim.network import DelayHistogram, NetworkModel, eth_link, wifi_link


def _model(*overrides):
    return NetworkModel(build_config({}, list(overrides)).network)


def test_link_names_accept_nodes_and_vehicle_ids():
    assert wifi_link(3) == wifi_link(Node.agent(3)) == "wifi:3"
    assert wifi_link(CENTRAL) == "wifi:0"
    assert eth_link(Node.agent(1), 2) == "eth:1->2"


def test_settings_resolve_per_link_then_by_kind():
    m = _model("network.eth.delay_ms=5", "network.links.eth:0->1.delay_ms=50", "network.wifi.loss=0.1")
    assert m.settings("eth:0->1").delay_ms == 50.0
    assert m.settings("eth:1->0").delay_ms == 5.0
    assert m.settings("wifi:4") == LinkSettings(0.0, 0.0, 0.1)


def test_draws_are_reproducible_per_seed_and_independent_per_link():
    a, b = _model("network.eth.jitter_ms=3"), _model("network.eth.jitter_ms=3")
    seq_a = [a.draw("eth:0->1") for _ in range(50)]
    b.draw("eth:1->0")  # another link's stream does not shift this one's
    assert [b.draw("eth:0->1") for _ in range(50)] == seq_a
    other_seed = _model("network.eth.jitter_ms=3", "network.seed=7")
    assert [other_seed.draw("eth:0->1") for _ in range(50)] != seq_a


def test_delay_statistics_match_the_settings_and_never_go_negative():
    m = _model("network.eth.delay_ms=10", "network.eth.jitter_ms=2", "network.wifi.delay_ms=1", "network.wifi.jitter_ms=5")
    d = np.array([m.draw("eth:0->1") for _ in range(20000)]) / 1e6
    assert d.mean() == pytest.approx(10.0, abs=0.1) and d.std() == pytest.approx(2.0, abs=0.1)
    w = np.array([m.draw("wifi:0") for _ in range(5000)]) / 1e6
    assert w.min() == 0.0  # clipped at zero, never negative


def test_loss_rate_is_the_configured_probability():
    m = _model("network.eth.loss=0.3")
    lost = sum(m.draw("eth:0->1") is None for _ in range(10000))
    assert 2800 < lost < 3200  # binomial: 3000 +- 4.4 sigma


def test_update_changes_a_kind_or_one_link_and_rejects_bad_input():
    m = _model("network.links.eth:0->1.delay_ms=50")
    assert "eth:1->0" in m.update("eth:1->0", {"delay_ms": 7})
    assert m.settings("eth:1->0").delay_ms == 7.0 and m.settings("eth:0->1").delay_ms == 50.0
    m.update("eth", {"delay_ms": 2})  # every Ethernet link: per-link overrides of the kind go
    assert m.settings("eth:0->1").delay_ms == 2.0 and m.overrides == {}
    with pytest.raises(ConfigError, match="expected wifi, eth"):
        m.update("bogus", {"delay_ms": 1})
    with pytest.raises(ConfigError, match="probability"):
        m.update("wifi", {"loss": 2})
    with pytest.raises(ConfigError, match="non-negative"):
        m.update("wifi", {"delay_ms": -1})


@given(st.lists(st.floats(0.0, 1500.0), min_size=1, max_size=300), st.sampled_from([50, 99]))
@settings(max_examples=40, deadline=None)
def test_histogram_percentiles_within_a_bin_of_the_exact_ones(values, q):
    h = DelayHistogram()
    for v in values:
        h.add(v)
    exact = float(np.percentile(values, q, method="inverted_cdf"))
    assert abs(h.percentile(q) - exact) <= DelayHistogram.BIN_MS
    assert h.summary()["count"] == len(values)
    assert h.summary()["mean"] == pytest.approx(float(np.mean(values)))


def test_netem_refuses_ethernet_changes_in_direct_mode():
    from lab_sim.netem import NetemService

    class Session:
        def declare_queryable(self, key, handler):
            return None

    network = NetworkModel(build_config({}, []).network)
    direct = NetemService(Session(), "k", network, emulated_eth=False)
    with pytest.raises(ConfigError, match="direct mode"):
        direct.answer({"target": "eth:0->1", "delay_ms": 5}, 0)
    reply, change = direct.answer({"target": "wifi", "delay_ms": 5}, 0)
    assert reply["ok"] and change["settings"] == {"delay_ms": 5}
