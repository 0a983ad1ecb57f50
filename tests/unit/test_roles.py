"""services/security/roles.py: the one ROLES table gives the shipped router, client and test
credential files (they must equal what it generates), and each role exactly its row."""

from __future__ import annotations

from pathlib import Path

import pytest
import zenoh

from common import rmw_zenoh as rz
from common.keys import KeyPatterns, Keys, in_namespace, replay_namespace
from services.security import roles

ZCONF = Path(__file__).resolve().parents[2] / "deploy" / "zenoh"


@pytest.mark.parametrize("name", sorted(roles.deploy_files()))
def test_shipped_file_equals_the_generated_one(name):
    shipped = (ZCONF / name).read_text()
    assert shipped == roles.deploy_files()[name], \
        f"deploy/zenoh/{name} is stale: run python -m services.security.roles deploy/zenoh"


def test_roles_are_the_issues_eight_and_replay_mapper_localizer_and_ros2():
    assert roles.ROLE_NAMES == ("sim", "planner", "controller", "trainer", "actor", "recorder", "operator", "viewer",
                                "replay", "mapper", "localizer", "ros2")


def test_every_name_in_the_table_is_a_key_pattern():
    p = KeyPatterns()
    for role in roles.ROLES.values():
        for name in role.publishes + role.reads + role.serves + role.asks + role.never:
            assert isinstance(getattr(p, name), str), name


def test_patterns_include_the_concrete_keys():
    k, p = Keys("agv", "r3"), KeyPatterns("agv")
    pairs = [(k.odom, p.odom), (k.cmd_vel, p.cmd_vel), (k.sim_reset, p.sim_reset), (k.map, p.map),
             (k.experience("sac", "a1"), p.experience), (k.experience_ack("sac"), p.experience_ack),
             (k.episodes("sac", "a1"), p.episodes), (k.policy("sac"), p.policy),
             (k.alive("sim", "1-ab"), p.alive("sim")), (k.robot_alive("sim", "1-ab"), p.robot_alive("sim"))]
    # agv replay --into: a recorded key moved to the replay namespace
    pairs.append((in_namespace(k.odom, replay_namespace("agv")), p.replay_everything))
    # the ROS 2 side: a topic, an advanced publisher's key under it (the verbatim @adv chunk), a graph token
    topic = rz.topic_keyexpr(0, "/map", "nav_msgs/msg/OccupancyGrid", "RIHS01_" + "0" * 64)
    node = rz.NodeInfo(0, "ab12", 3, "agv_bridge")
    pairs += [(topic, rz.domain_keyexprs(0)[0]), (f"{topic}/@adv/pub/ab12/7/_", rz.domain_keyexprs(0)[1]),
              (rz.node_token(node), rz.domain_keyexprs(0)[2])]
    for key, pattern in pairs:
        assert zenoh.KeyExpr(pattern).includes(zenoh.KeyExpr(key)), (pattern, key)


def _allowed(acl, role: str, message: str, flow: str) -> tuple[set[str], set[str]]:
    rules = {r["id"]: r for r in acl["rules"]}
    policy = next(p for p in acl["policies"] if p["subjects"] == [role])
    allow, deny = set(), set()
    for rid in policy["rules"]:
        r = rules[rid]
        if message in r["messages"] and flow in r["flows"]:
            (allow if r["permission"] == "allow" else deny).update(r["key_exprs"])
    return allow, deny


def test_who_may_publish_what():
    acl = roles.access_control("agv")
    assert acl["default_permission"] == "deny" and acl["enabled"] is True
    puts = {name: _allowed(acl, name, "put", "ingress") for name in roles.ROLES}
    p = KeyPatterns("agv")
    assert puts["sim"][0] == {p.odom, p.laser_scan, p.ground_truth, p.replan, p.map}
    assert puts["controller"][0] == {p.cmd_vel, p.nav_status, p.replan}
    assert puts["planner"][0] == {p.waypoints, p.nav_status}
    assert puts["trainer"][0] == {p.policy, p.experience_ack}
    assert puts["actor"] == ({p.experience, p.episodes}, {p.experience_ack})
    assert puts["operator"][0] == {p.goal, p.cmd_vel}
    assert puts["recorder"] == puts["viewer"] == (set(), set())
    # the replay puts only in its own namespace (agv replay --into agv-replay), which the viewer reads
    assert puts["replay"] == ({"agv-replay/**"}, set()) and p.replay_everything == "agv-replay/**"
    assert p.replay_everything in _allowed(acl, "viewer", "put", "egress")[0]
    # the bridge: teleop and goals in, and anything on ROS 2 domain 0's keys, nothing else outside agv/**
    ros = set(rz.domain_keyexprs(0))
    assert puts["ros2"][0] == {p.cmd_vel, p.goal} | ros
    for message in ("put", "declare_subscriber", "declare_queryable", "reply", "liveliness_token"):
        assert ros <= _allowed(acl, "ros2", message, "ingress")[0], message
    outside = {k for n in roles.ROLES if n != "ros2" for k in _allowed(acl, n, "put", "ingress")[0]}
    assert all(k.startswith(("agv/", "agv-replay/")) for k in outside), outside
    # nobody but the sim answers reset, and only the operator may ask for one
    serves = {n for n in roles.ROLES if p.sim_reset in _allowed(acl, n, "reply", "ingress")[0]}
    asks = {n for n in roles.ROLES if p.sim_reset in _allowed(acl, n, "query", "ingress")[0]}
    assert serves == {"sim"} and asks == {"operator"}
    # each subject is one user name, the role's own
    assert acl["subjects"] == [{"id": n, "usernames": [n]} for n in roles.ROLES]


def test_generated_configs_are_valid_zenoh(tmp_path):
    for name, text in roles.deploy_files().items():
        if name.endswith(".json5"):
            (tmp_path / name).write_text(text)
            zenoh.Config.from_file(str(tmp_path / name))


def test_credentials_refuse_a_colon_in_a_user_name():
    with pytest.raises(ValueError):
        roles.credentials_text({"a:b": "x"})
    pw = roles.throwaway_passwords()
    assert set(pw) == set(roles.ROLES) and len(set(pw.values())) == len(pw)


def test_deploy_readme_holds_the_table():
    text = (ZCONF.parent / "README.md").read_text()
    assert roles.markdown_table() in text, "deploy/README.md's roles table is stale: paste roles.markdown_table()"
