"""Who may connect to a run's router and what each may do: per-run credentials and the access-control list.

The launcher makes one user name and random password per process of a run (:func:`make_credentials`):
``lab`` (the router), ``operator`` (the launcher and the tools: ``scdmpc netem``, benches, tests),
``agent-<i>`` and ``central``. They are files with owner-only permissions in ``DIR/credentials/``
(``<user>.json``, and ``dictionary``, the router's user:password list); the launcher hands each
child its own on standard input, never on a command line. The router (the lab's session)
authenticates every client with Zenoh user/password authentication and applies :func:`acl_rules`,
which deny by default and allow:

* agent i: put on its own keys (``P/agent/<i>/{plan,command,metrics,startup,part}``; in direct mode the links out
  of it, ``P/eth/<i>/*``), its liveliness token; subscribe to its state list (``P/wifi/<i>/state``), its events of
  the simulated time line (``P/timeline/<i>/event``), the links into it (``P/eth/*/<i>``) and the agents' and the
  lab's liveliness;
* central: put every vehicle's command (``P/agent/*/command``) and its own metrics, startup and parts; its state
  list and its events;
* operator: put ``P/lab/control`` and query ``P/lab/netem``; subscribe to anything of the run.

The lab's own session is the router: what it publishes is not subject to the list. A client
with no or wrong credentials cannot open a session at all.
"""

from __future__ import annotations

import json
import os
import secrets
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from common.errors import ConfigError
from common.files import write_atomic
from common.keys import Keys
from common.nodes import CENTRAL, LAB, Node

CREDENTIALS_DIR = "credentials"
DICTIONARY = "dictionary"
OPERATOR = "operator"


@dataclass(frozen=True)
class Credential:
    """A Zenoh user name and password."""

    user: str
    password: str

    def to_dict(self) -> dict[str, str]:
        return {"user": self.user, "password": self.password}

    @staticmethod
    def from_dict(d: Any, where: str) -> Credential:
        if not isinstance(d, dict) or not all(isinstance(d.get(k), str) and d.get(k) for k in ("user", "password")):
            raise ConfigError(f"{where}: expected a JSON object with a user and a password")
        return Credential(d["user"], d["password"])


def user_of(node: Node) -> str:
    """The user name of a node: ``agent-<i>``, ``central``, ``lab``."""
    return f"agent-{node.vehicle}" if node.is_agent else node.kind.value


def make_credentials(run_dir: Path, nodes: list[Node]) -> dict[str, Credential]:
    """New random credentials for the lab, the operator and ``nodes``, written to ``run_dir/credentials``
    (a folder of mode 0700, files 0600); returns them by user name."""
    folder = Path(run_dir) / CREDENTIALS_DIR
    folder.mkdir(mode=0o700, parents=True, exist_ok=True)
    os.chmod(folder, 0o700)
    creds = {u: Credential(u, secrets.token_urlsafe(24)) for u in [user_of(LAB), OPERATOR, *map(user_of, nodes)]}
    for c in creds.values():
        write_atomic(folder / f"{c.user}.json", json.dumps(c.to_dict()) + "\n", private=True)
    write_atomic(folder / DICTIONARY, "".join(f"{c.user}:{c.password}\n" for c in creds.values()), private=True)
    return creds


def dictionary_file(run_dir: Path) -> Path:
    return Path(run_dir) / CREDENTIALS_DIR / DICTIONARY


def read_credential(run_dir: Path, user: str) -> Credential:
    """The credential of ``user`` in a run folder; a one-line error if it is missing or readable by others."""
    path = Path(run_dir) / CREDENTIALS_DIR / f"{user}.json"
    try:
        mode = path.stat().st_mode
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError(f"credential {path}: {exc.strerror}; the run's access control needs it "
                          f"(or the run was made with lab.access_control=false)") from None
    if mode & 0o077:
        raise ConfigError(f"credential {path}: readable by others (mode {mode & 0o777:o}); expected 600")
    try:
        return Credential.from_dict(json.loads(text), str(path))
    except ValueError:
        raise ConfigError(f"credential {path}: not JSON") from None


def _rule(rule_id: str, messages: list[str], keys: list[str], flows: tuple[str, ...] = ("ingress",)) -> dict[str, Any]:
    return {"id": rule_id, "messages": messages, "flows": list(flows), "permission": "allow", "key_exprs": keys}


def acl_rules(keys: Keys, nodes: list[Node], direct: bool = False) -> dict[str, Any]:
    """The router's ``access_control`` config for a run with controller ``nodes`` (deny by default); ``direct``: the
    agents send to each other on the links' keys (``lab.network = direct``)."""
    p = keys.prefix
    rules: list[dict[str, Any]] = []
    subjects: list[dict[str, Any]] = []
    policies: list[dict[str, Any]] = []

    def grant(user: str, put: list[str], sub: list[str], token: list[str], query: tuple[str, ...] = ()) -> None:
        rid = user.replace("-", "_")
        mine = [
            _rule(f"{rid}_put", ["put", "delete"], put),
            # who subscribes to what (declarations, no data): a publisher sends only where a subscriber is known,
            # and the lab subscribes with wildcards (P/agent/*/plan) that no narrower rule would let through
            _rule(f"{rid}_interest", ["declare_subscriber"], [f"{p}/**"], ("egress",)),
            _rule(f"{rid}_sub", ["declare_subscriber"], sub),
            _rule(f"{rid}_deliver", ["put", "delete"], sub, ("egress",)),
            _rule(f"{rid}_alive_sub", ["declare_liveliness_subscriber", "liveliness_query"], [f"{p}/alive/**"]),
            _rule(f"{rid}_alive_deliver", ["liveliness_token", "reply"], [f"{p}/alive/**"], ("egress",)),
        ]
        if token:
            mine.append(_rule(f"{rid}_token", ["liveliness_token"], token))
        if query:
            mine.append(_rule(f"{rid}_query", ["query"], list(query)))  # the operator's netem requests
            mine.append(_rule(f"{rid}_reply", ["reply"], list(query), ("egress",)))
        rules.extend(mine)
        subjects.append({"id": f"{rid}_subject", "usernames": [user]})
        policies.append({"rules": [r["id"] for r in mine], "subjects": [f"{rid}_subject"]})

    for node in nodes:
        if node == CENTRAL:
            grant(user_of(node), [keys.all_commands(), keys.metrics(node), keys.startup(node), keys.part(node)],
                  [keys.state(node), keys.event(node)], [keys.agent_alive(node)])
        else:
            put = [keys.egress(node), keys.command(node.vehicle), keys.metrics(node), keys.startup(node), keys.part(node)]
            grant(user_of(node), put + ([f"{p}/eth/{node.name}/*"] if direct else []),
                  [keys.state(node), keys.event(node), f"{p}/eth/*/{node.name}"], [keys.agent_alive(node)])
    grant(OPERATOR, [keys.control()], [f"{p}/**"], [], (keys.netem(),))
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects, "policies": policies}
