"""--zenoh-config FILE is merged over the safe defaults (issue 16, deliverable 6): what the file
leaves out stays loopback-only with multicast off; what it sets, it decides."""

from __future__ import annotations

import json
import threading

import pytest

from common.transport import ZenohOptions, build_config, effective_mode, open_session


def conf_of(tmp_path, text: str, **kw) -> dict:
    p = tmp_path / "z.json5"
    p.write_text(text)
    c = build_config(ZenohOptions(config_file=str(p), **kw))
    return {k: json.loads(c.get_json(k)) for k in
            ("mode", "scouting/multicast/enabled", "scouting/gossip/enabled", "listen/endpoints", "connect/endpoints")}


def test_a_file_that_sets_none_of_them_keeps_every_safe_default(tmp_path, rendezvous):
    c = conf_of(tmp_path, "{ timestamping: { enabled: { router: true, peer: true, client: true } } }")
    assert c["mode"] == "peer"
    assert c["scouting/multicast/enabled"] is False and c["scouting/gossip/enabled"] is True
    assert c["listen/endpoints"] == ["tcp/127.0.0.1:0"]  # not zenoh's tcp/[::]:0


def test_what_the_file_sets_wins(tmp_path):
    c = conf_of(tmp_path, '{ mode: "client", scouting: { multicast: { enabled: true }, gossip: { enabled: false } },'
                          ' connect: { endpoints: ["tcp/127.0.0.1:7999"] } }')
    assert c["mode"] == "client" and c["scouting/multicast/enabled"] is True
    assert c["scouting/gossip/enabled"] is False and c["connect/endpoints"] == ["tcp/127.0.0.1:7999"]
    assert c["listen/endpoints"] == []  # a client listens nowhere
    c = conf_of(tmp_path, '{ listen: { endpoints: ["tcp/127.0.0.1:7998"] } }')
    assert c["listen/endpoints"] == ["tcp/127.0.0.1:7998"] and c["scouting/multicast/enabled"] is False


def test_a_router_file_without_listen_listens_on_the_loopback_rendezvous(tmp_path, rendezvous):
    c = conf_of(tmp_path, '{ mode: "router" }')
    assert c["mode"] == "router" and c["listen/endpoints"] == [rendezvous]
    p = tmp_path / "r.json5"
    p.write_text('{ mode: "router" }')
    assert effective_mode(ZenohOptions(config_file=str(p))) == "router"


def test_sessions_from_a_file_without_endpoints_meet_at_the_rendezvous(tmp_path, rendezvous):
    p = tmp_path / "z.json5"
    p.write_text("{ }")
    opts = ZenohOptions(config_file=str(p))
    a, b = open_session(opts), open_session(opts)  # the first listens at the rendezvous, the second joins it
    try:
        got = threading.Event()
        sub = a.declare_subscriber("cfgtest/x", lambda s: got.set())
        for _ in range(50):
            b.put("cfgtest/x", b"1")
            if got.wait(0.1):
                break
        assert got.is_set()
        sub.undeclare()
    finally:
        b.close()
        a.close()


def test_a_bad_file_is_one_line(tmp_path):
    p = tmp_path / "bad.json5"
    p.write_text("{ mode: ")
    with pytest.raises(ValueError, match="not a valid zenoh config") as e:
        build_config(ZenohOptions(config_file=str(p)))
    assert "\n" not in str(e.value) and str(e.value).startswith(str(p))
