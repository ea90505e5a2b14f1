"""Per-run credentials and the router's access-control list, checked on a real Zenoh router."""

import json
import os
import stat
import threading
import time

import pytest

from common.access import OPERATOR, acl_rules, dictionary_file, make_credentials, read_credential
from common.errors import ConfigError, ScdmpcError
from common.keys import Keys
from common.nodes import CENTRAL, controller_nodes
from common.transport import endpoint, free_tcp_port, open_session, session_config


def test_credentials_are_private_files_one_per_process(tmp_path):
    creds = make_credentials(tmp_path, controller_nodes("scdmpc", 3))
    assert set(creds) == {"lab", OPERATOR, "agent-0", "agent-1", "agent-2"}
    folder = tmp_path / "credentials"
    assert stat.S_IMODE(folder.stat().st_mode) == 0o700
    for f in folder.iterdir():
        assert stat.S_IMODE(f.stat().st_mode) == 0o600, f
    assert len({c.password for c in creds.values()}) == 5  # random, none shared
    assert read_credential(tmp_path, "agent-1") == creds["agent-1"]
    lines = dictionary_file(tmp_path).read_text().splitlines()
    assert sorted(lines) == sorted(f"{c.user}:{c.password}" for c in creds.values())
    os.chmod(folder / "agent-1.json", 0o644)
    with pytest.raises(ConfigError, match="readable by others"):
        read_credential(tmp_path, "agent-1")
    with pytest.raises(ConfigError, match="agent-7.json"):
        read_credential(tmp_path, "agent-7")


def test_the_acl_names_every_controller_and_denies_by_default():
    keys = Keys("r1")
    acl = acl_rules(keys, controller_nodes("scdmpc", 2))
    assert acl["enabled"] and acl["default_permission"] == "deny"
    assert {u for s in acl["subjects"] for u in s["usernames"]} == {"agent-0", "agent-1", OPERATOR}
    central = acl_rules(keys, [CENTRAL])
    puts = [r for r in central["rules"] if r["id"] == "central_put"][0]
    assert keys.all_commands() in puts["key_exprs"]


class _Router:
    """The lab's router of a two-agent run, with one subscriber that sees everything arriving."""

    def __init__(self, tmp_path):
        self.keys = Keys("acl")
        self.creds = make_credentials(tmp_path, controller_nodes("scdmpc", 3))
        self.ep = endpoint(free_tcp_port())
        self.cfg = session_config("router", listen=[self.ep], credential=self.creds["lab"],
                                  users=dictionary_file(tmp_path), acl=acl_rules(self.keys, controller_nodes("scdmpc", 3)))
        self.got: list[tuple[str, bytes]] = []
        self.lock = threading.Lock()

    def on_sample(self, sample) -> None:
        with self.lock:
            self.got.append((str(sample.key_expr), sample.payload.to_bytes()))

    def client(self, user: str | None, password: str | None = None):
        cred = self.creds[user] if user and password is None else None
        cfg = session_config("client", connect=[self.ep], credential=cred)
        if password is not None:
            cfg.insert_json5("transport/auth/usrpwd", json.dumps({"user": user, "password": password}))
        cfg.insert_json5("connect/timeout_ms", "1500")
        return cfg


def _wait(pred, timeout_s=3.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(0.02)
    return pred()


def test_a_client_without_valid_credentials_cannot_connect(tmp_path):
    r = _Router(tmp_path)
    with open_session(r.cfg):
        for user, password in ((None, None), ("agent-1", "wrong"), ("intruder", "x")):
            with pytest.raises(ScdmpcError, match="cannot open a Zenoh session"):
                with open_session(r.client(user, password)):
                    pass
        with open_session(r.client("agent-1")):  # the real credential works
            pass


def test_an_agent_speaks_only_for_itself_and_hears_only_its_own_keys(tmp_path):
    r = _Router(tmp_path)
    k = r.keys
    with open_session(r.cfg) as lab:
        subs = [lab.declare_subscriber(f"{k.prefix}/**", r.on_sample)]
        with open_session(r.client("agent-1")) as a1, open_session(r.client("agent-2")) as a2:
            heard: list[str] = []
            a1.declare_subscriber(k.state(1), lambda s: heard.append(str(s.key_expr)))
            a1.declare_subscriber(k.link(2, 1), lambda s: heard.append(str(s.key_expr)))
            spy = []  # agent 2 tries to listen to agent 1's state and links (its own puts it hears locally)
            a2.declare_subscriber(k.state(1), lambda s: spy.append(s.payload.to_bytes()))
            a2.declare_subscriber(k.link(0, 1), lambda s: spy.append(s.payload.to_bytes()))
            time.sleep(0.3)
            forged = [k.egress(1), k.command(1), k.metrics(1), k.state(1), k.link(2, 1), k.control(), k.netem(),
                      k.progress(), k.truth(), k.step_record()]
            for key in forged:
                a2.put(key, b"forged")
            for key in (k.egress(2), k.command(2), k.metrics(2)):
                a2.put(key, b"own")
            lab.put(k.state(1), b"state")
            lab.put(k.link(2, 1), b"link")
            lab.put(k.link(0, 1), b"link")
            assert _wait(lambda: len(r.got) >= 6 and len(heard) >= 2)
            time.sleep(0.3)
        for s in subs:
            s.undeclare()
    from_agent2 = [key for key, data in r.got if data in (b"forged", b"own")]
    assert sorted(from_agent2) == sorted([k.egress(2), k.command(2), k.metrics(2)])  # no forged key arrived
    assert sorted(heard) == sorted([k.state(1), k.link(2, 1)])
    assert b"state" not in spy and b"link" not in spy


def test_in_direct_mode_an_agent_sends_on_its_own_links_only(tmp_path):
    r = _Router(tmp_path)
    k = r.keys
    r.cfg = session_config("router", listen=[r.ep], credential=r.creds["lab"], users=dictionary_file(tmp_path),
                           acl=acl_rules(k, controller_nodes("scdmpc", 3), direct=True))
    with open_session(r.cfg) as lab:
        sub = lab.declare_subscriber(k.all_links(), r.on_sample)
        with open_session(r.client("agent-1")) as a1, open_session(r.client("agent-2")) as a2:
            a2.put(k.link(1, 0), b"forged")
            a2.put(k.link(2, 0), b"own")
            a1.put(k.link(1, 0), b"own")
            assert _wait(lambda: len(r.got) >= 2)
            time.sleep(0.2)
        sub.undeclare()
    assert sorted(r.got) == sorted([(k.link(2, 0), b"own"), (k.link(1, 0), b"own")])


def test_the_operator_may_stop_the_run_and_an_agent_may_not(tmp_path):
    r = _Router(tmp_path)
    k = r.keys
    with open_session(r.cfg) as lab:
        sub = lab.declare_subscriber(k.control(), r.on_sample)
        with open_session(r.client("agent-0")) as a0, open_session(r.client(OPERATOR)) as op:
            a0.put(k.control(), b"stop")
            op.put(k.control(), b"start")
            assert _wait(lambda: r.got)
            time.sleep(0.2)
        sub.undeclare()
    assert r.got == [(k.control(), b"start")]
