"""Roles on the bus, enforced by the router (issue 16, deliverable 1).

One table, :data:`ROLES`, says what each role may do on the key space of one namespace; from it
come the router's ``access_control`` block (default deny), the shipped
``deploy/zenoh/router-roles.json5`` and ``client-<role>.json5`` files, and what ``agv up --secure``
runs. A service proves its role with zenoh's user/password authentication: the user name is the
role's name, and the router's ACL subject for a role matches that user name only.

What each column lets a role do, in the terms of zenoh's ACL (``ingress``: from that client into
the router; ``egress``: from the router out to that client):

- ``publishes``: put (ingress);
- ``reads``: declare a subscriber (ingress) and receive puts (egress);
- ``serves``: declare a queryable (ingress), receive queries (egress) and reply (ingress);
- ``asks``: query (ingress) and receive the replies (egress);
- ``never``: puts refused even inside a ``publishes`` pattern (an explicit deny wins in zenoh);
- ``services``: the liveliness tokens it may declare (``{ns}/alive/{service}/*``, and
  ``{ns}/*/alive/{service}/*`` for a service that serves a robot);
- ``ros2``: the whole key space of one ROS 2 domain (common/rmw_zenoh.py ``domain_keyexprs``: its
  topics, zenoh-ext's ``@adv`` keys under them and its ``@ros2_lv`` graph), every message both ways:
  the bridge's ROS 2 side, and any rmw_zenoh node that logs in as ``ros2``.

``agv replay`` republishes a recording; on this router it runs as ``replay`` with ``--into
{ns}-replay`` (common/keys.py ``replay_namespace``), the one namespace it may put in (and answer
latched queries in), so a recording never feeds a live stack's sensors or commands; a viewer may
watch that namespace.

Every role may also query and watch the liveliness tokens of its namespace (who is alive: `agv goal`
and `agv topics` ask), and it learns which keys others subscribe to or answer inside the namespace
(declarations), so its publishers see their subscribers. Nothing outside the namespace passes.

Names in the table are :class:`common.keys.KeyPatterns` attributes, so no key string is written
here. Regenerate the shipped files with ``python -m services.security.roles deploy/zenoh``; a test
checks that they equal what this module generates.
"""

from __future__ import annotations

import json
import re
import secrets
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from common import rmw_zenoh as rz
from common.keys import DEFAULT_NS, KeyPatterns
from common.node import ROBOT_SERVICES


@dataclass(frozen=True)
class Role:
    does: str  # one line: who runs as this role
    publishes: tuple[str, ...] = ()
    reads: tuple[str, ...] = ()
    serves: tuple[str, ...] = ()
    asks: tuple[str, ...] = ()
    never: tuple[str, ...] = ()
    services: tuple[str, ...] = ()
    ros2: bool = False


ROLES: dict[str, Role] = {
    "sim": Role("agv sim", publishes=("odom", "laser_scan", "ground_truth", "replan", "map"), reads=("cmd_vel",),
                serves=("map", "sim_reset"), services=("sim",)),
    "planner": Role("agv planner", publishes=("waypoints", "nav_status"), reads=("map", "odom", "pose", "goal", "replan"),
                    serves=("waypoints",), asks=("map",), services=("global_planner",)),
    "controller": Role("agv controller", publishes=("cmd_vel", "nav_status", "replan"),
                       reads=("odom", "laser_scan", "pose", "waypoints", "replan"), asks=("waypoints",),
                       services=("local_controller",)),
    "trainer": Role("agv trainer", publishes=("policy", "experience_ack"), reads=("experience", "episodes"),
                    serves=("policy",), services=("trainer",)),
    "actor": Role("agv actor", publishes=("experience", "episodes"), never=("experience_ack",),
                  reads=("policy", "experience_ack"), asks=("policy",), services=("actor",)),
    "recorder": Role("agv record", reads=("everything",), asks=("map",), services=("recorder",)),
    "operator": Role("agv goal, teleop, the driver of agv eval --distributed", publishes=("goal", "cmd_vel"), reads=("everything",),
                     asks=("map", "waypoints", "policy", "sim_reset")),
    "viewer": Role("agv topics, agv echo, dashboards", reads=("everything", "replay_everything"),
                   asks=("map", "waypoints", "policy", "replay_everything")),
    "replay": Role("agv replay --into <ns>-replay", publishes=("replay_everything",), serves=("replay_everything",),
                   services=("replay",)),
    "mapper": Role("agv mapper (the map it builds and the pose it corrects)", publishes=("map", "pose"),
                   reads=("odom", "laser_scan"), serves=("map",), services=("mapper",)),
    "localizer": Role("agv localize (the map file it serves and the pose on it)", publishes=("map", "pose"),
                      reads=("odom", "laser_scan"), serves=("map",), services=("localizer",)),
    "ros2": Role("agv ros2 (the bridge; its ROS 2 side is the domain's keys)", publishes=("cmd_vel", "goal"),
                 reads=("laser_scan", "odom", "waypoints", "map"), asks=("map",), services=("ros2",), ros2=True),
}
ROLE_NAMES = tuple(ROLES)

DEPLOY_LISTEN = "tcp/0.0.0.0:7447"  # inside the router's container (deploy/ files address containers)
DEPLOY_CONNECT = "tcp/router:7447"  # the compose service name
DEPLOY_CREDENTIALS = "/run/secrets/zenoh_credentials"
PLACEHOLDER_PASSWORD = "CHANGE-ME"

_LIVELINESS_READ = ("liveliness_query", "declare_liveliness_subscriber")
_ALL_MESSAGES = ["put", "delete", "declare_subscriber", "query", "reply", "declare_queryable", "liveliness_token",
                 "liveliness_query", "declare_liveliness_subscriber"]
# zenoh's default is on: each local sender's 16 MiB pool stayed mapped in every session it reached,
# after it left too (issue 16; common/transport.py has it off too)
SHARED_MEMORY_OFF = {"enabled": False}
ROS2_DOMAIN = 0  # ROS_DOMAIN_ID of the ros2 role's keys (rmw_zenoh's default)


def _rule(rid: str, messages: list[str], flow: str, keys: list[str], permission: str = "allow") -> dict[str, Any]:
    return {"id": rid, "messages": messages, "flows": [flow], "permission": permission, "key_exprs": keys}


def access_control(ns: str = DEFAULT_NS, ros2_domain: int = ROS2_DOMAIN) -> dict[str, Any]:
    """The router's ``access_control`` block for namespace ``ns``: default deny, one subject per role
    (matched by user name), and for each role exactly the rules of its row in :data:`ROLES`."""
    p = KeyPatterns(ns)

    def keys(names: tuple[str, ...]) -> list[str]:
        return [getattr(p, n) for n in names]

    rules = [
        _rule("any-liveliness", list(_LIVELINESS_READ), "ingress", [p.alive_all, p.robot_alive_all]),
        _rule("any-declarations", ["declare_subscriber", "declare_queryable", "liveliness_token"], "egress",
              [p.everything, p.replay_everything]),
    ]
    policies = []
    for name, role in ROLES.items():
        own: list[dict[str, Any]] = []
        if role.publishes:
            own.append(_rule(f"{name}-publishes", ["put"], "ingress", keys(role.publishes)))
        if role.never:
            own.append(_rule(f"{name}-never", ["put", "delete"], "ingress", keys(role.never), "deny"))
        if role.reads:
            own.append(_rule(f"{name}-subscribes", ["declare_subscriber"], "ingress", keys(role.reads)))
            own.append(_rule(f"{name}-receives", ["put"], "egress", keys(role.reads)))
        if role.serves:
            own.append(_rule(f"{name}-serves", ["declare_queryable", "reply"], "ingress", keys(role.serves)))
            own.append(_rule(f"{name}-is-asked", ["query"], "egress", keys(role.serves)))
        if role.asks:
            own.append(_rule(f"{name}-asks", ["query"], "ingress", keys(role.asks)))
            own.append(_rule(f"{name}-is-answered", ["reply"], "egress", keys(role.asks)))
        if role.services:
            tokens = [t for s in role.services
                      for t in ((p.alive(s), p.robot_alive(s)) if s in ROBOT_SERVICES else (p.alive(s),))]
            own.append(_rule(f"{name}-alive", ["liveliness_token"], "ingress", tokens))
        if role.ros2:
            ros = list(rz.domain_keyexprs(ros2_domain))
            own.append(_rule(f"{name}-ros2-in", _ALL_MESSAGES, "ingress", ros))
            own.append(_rule(f"{name}-ros2-out", _ALL_MESSAGES, "egress", ros))
        rules += own
        policies.append({"id": name, "rules": ["any-liveliness", "any-declarations", *(r["id"] for r in own)],
                         "subjects": [name]})
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": [{"id": name, "usernames": [name]} for name in ROLES],
        "policies": policies,
    }


def router_config(ns: str = DEFAULT_NS, listen: str = DEPLOY_LISTEN,
                  dictionary_file: str = DEPLOY_CREDENTIALS) -> dict[str, Any]:
    """A router that admits only the users of ``dictionary_file`` and gives each its role's keys."""
    return {
        "mode": "router",
        "listen": {"endpoints": [listen]},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": True}},
        "transport": {"shared_memory": SHARED_MEMORY_OFF, "auth": {"usrpwd": {"dictionary_file": dictionary_file}}},
        "access_control": access_control(ns),
    }


def client_config(role: str, connect: str = DEPLOY_CONNECT, password: str = PLACEHOLDER_PASSWORD,
                  timeout_ms: int = -1) -> dict[str, Any]:
    """A client of the roles router that logs in as ``role`` (timeout_ms -1: wait for the router)."""
    if role not in ROLES:
        raise ValueError(f"role must be one of {', '.join(ROLE_NAMES)}, not {role!r}")
    return {
        "mode": "client",
        "connect": {"endpoints": [connect], "timeout_ms": timeout_ms, "exit_on_failure": False,
                    "retry": {"period_init_ms": 500, "period_max_ms": 4000, "period_increase_factor": 2}},
        "scouting": {"multicast": {"enabled": False}},
        "transport": {"shared_memory": SHARED_MEMORY_OFF, "auth": {"usrpwd": {"user": role, "password": password}}},
    }


# ---------------------------------------------------------------------------- json5 text

_IDENT = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")


def _fmt(value: Any, indent: int = 0) -> str:
    pad, inner = "  " * indent, "  " * (indent + 1)
    if isinstance(value, dict):
        flat = [f"{k if _IDENT.match(k) else json.dumps(k)}: {_fmt(v, indent + 1)}" for k, v in value.items()]
        if all("\n" not in f for f in flat) and len(pad) + sum(map(len, flat)) < 90:  # short: one line
            return "{ " + ", ".join(flat) + " }"
        items = [f"{inner}{k if _IDENT.match(k) else json.dumps(k)}: {_fmt(v, indent + 1)}," for k, v in value.items()]
        return "{\n" + "\n".join(items) + f"\n{pad}}}"
    if isinstance(value, list) and any(isinstance(v, (dict, list)) for v in value):
        return "[\n" + "\n".join(f"{inner}{_fmt(v, indent + 1)}," for v in value) + f"\n{pad}]"
    if isinstance(value, list):
        return "[" + ", ".join(json.dumps(v) for v in value) + "]"
    return json.dumps(value)


def _comment(lines: list[str]) -> str:
    return "".join(f"// {line}\n" if line else "//\n" for line in lines)


ROUTER_HEADER = [
    "Zenoh router with roles: user/password authentication (user name = role name) and an",
    "access-control list, default deny, that gives each role exactly its keys (deploy/README.md,",
    "\"Roles\"). GENERATED by `python -m services.security.roles deploy/zenoh` from the ROLES table",
    "in services/security/roles.py: edit the table, not this file (a test compares the two).",
    "Mount the users file (one user:password a line) read-only at the dictionary_file path; tests",
    "use deploy/zenoh/test-credentials.txt. Passwords travel in the clear over plain tcp: combine",
    "with TLS (router-tls.json5) off a single host. `agv up --secure` runs the same table on loopback.",
    "zenoh's shared memory is off (each sender's 16 MiB pool stayed mapped in every session it reached).",
]


def router_json5(ns: str = DEFAULT_NS, listen: str = DEPLOY_LISTEN, dictionary_file: str = DEPLOY_CREDENTIALS,
                 header: list[str] | None = None) -> str:
    return _comment(ROUTER_HEADER if header is None else header) + _fmt(router_config(ns, listen, dictionary_file)) + "\n"


def client_json5(role: str, connect: str = DEPLOY_CONNECT, password: str = PLACEHOLDER_PASSWORD,
                 timeout_ms: int = -1, header: list[str] | None = None) -> str:
    if header is None:
        header = [f"A service that logs in to router-roles.json5 as the role {role!r} ({ROLES[role].does}).",
                  "GENERATED from services/security/roles.py. Set the password to this role's line of the",
                  "router's users file (the endpoint is the compose service name).",
                  f"Use: agv ... --zenoh-config deploy/zenoh/client-{role}.json5"]
    return _comment(header) + _fmt(client_config(role, connect, password, timeout_ms)) + "\n"


def markdown_table(ns: str = DEFAULT_NS) -> str:
    """The ACL as a table, one row per role (deploy/README.md holds it; a test compares)."""
    p = KeyPatterns(ns)

    def cell(names: tuple[str, ...], ros2: bool = False) -> str:
        out = [f"`{getattr(p, n)}`" for n in names]
        if ros2:
            out.append("ROS 2 domain " + ", ".join(f"`{k}`" for k in rz.domain_keyexprs(ROS2_DOMAIN)))
        return ", ".join(out) or "-"

    rows = ["| role (user) | who | publishes | subscribes to | answers queries on | may query | never |",
            "|---|---|---|---|---|---|---|"]
    for name, r in ROLES.items():
        rows.append(f"| `{name}` | {r.does} | {cell(r.publishes, r.ros2)} | {cell(r.reads, r.ros2)} | "
                    f"{cell(r.serves, r.ros2)} | {cell(r.asks, r.ros2)} | {cell(r.never)} |")
    return "\n".join(rows) + "\n"


# ---------------------------------------------------------------------------- credentials

TEST_PASSWORDS = {name: f"tests-only-{name}" for name in ROLES}
# zenoh's users file has no comments: every line is user:password, so the header is one line that
# zenoh reads as a user no ACL subject matches (default deny: it may connect, and nothing passes)
TEST_CREDENTIALS_HEADER = ("# FOR TESTS ONLY, never outside the test suite (these passwords are public); zenoh reads "
                           "this line as a user that no role matches:denied-everything\n")


def credentials_text(passwords: dict[str, str], header: str = "") -> str:
    """A zenoh usrpwd dictionary file: one ``user:password`` a line."""
    for user, pw in passwords.items():
        if ":" in user or "\n" in user + pw or not pw:
            raise ValueError(f"user {user!r}: a user name holds no ':' and a password is one non-empty line")
    return header + "".join(f"{u}:{p}\n" for u, p in passwords.items())


def throwaway_passwords() -> dict[str, str]:
    """A fresh random password for every role (``agv up --secure``)."""
    return {name: secrets.token_urlsafe(24) for name in ROLES}


def deploy_files() -> dict[str, str]:
    """File name -> text of every file this module ships in deploy/zenoh/."""
    files = {"router-roles.json5": router_json5(),
             "test-credentials.txt": credentials_text(TEST_PASSWORDS, TEST_CREDENTIALS_HEADER)}
    files.update({f"client-{role}.json5": client_json5(role) for role in ROLES})
    return files


def main(argv: list[str]) -> int:
    if len(argv) != 1:
        print("usage: python -m services.security.roles DIR   (writes router-roles.json5, client-<role>.json5, "
              "test-credentials.txt)", file=sys.stderr)
        return 2
    out = Path(argv[0])
    if not out.is_dir():
        print(f"error: {out}: not a folder", file=sys.stderr)
        return 2
    for name, text in deploy_files().items():
        (out / name).write_text(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
