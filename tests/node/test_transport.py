"""Two real zenoh sessions on 127.0.0.1: pub/sub of every message type, query/reply, liveliness."""

import json
import threading
import time

import numpy as np
import pytest
import zenoh

from common import codec
from common import messages as m
from common.node import Node
from common.transport import (
    Channel,
    LatchedPublisher,
    Publisher,
    QoS,
    Queryable,
    Stats,
    Subscriber,
    ZenohOptions,
    build_config,
    request,
)
from tests.strategies import message_strategy


class Inbox:
    def __init__(self):
        self.items = []
        self.cond = threading.Condition()

    def __call__(self, msg, key):
        with self.cond:
            self.items.append((key, msg))
            self.cond.notify_all()

    def wait(self, n, timeout=5.0):
        with self.cond:
            self.cond.wait_for(lambda: len(self.items) >= n, timeout)
        return self.items


def wait_until(pred, timeout=5.0):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(0.02)
    return False


def test_default_config_is_loopback_only_without_multicast():
    conf = build_config(ZenohOptions(), listen=["tcp/127.0.0.1:0"], connect=["tcp/127.0.0.1:7447"])
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is False
    assert json.loads(conf.get_json("mode")) == "peer"
    listen = json.loads(conf.get_json("listen/endpoints"))
    endpoints = listen if isinstance(listen, list) else [e for v in listen.values() for e in v]
    assert endpoints and all(e.startswith("tcp/127.0.0.1:") for e in endpoints)


def test_open_session_defaults_become_rendezvous_then_connect(rendezvous):
    from common.transport import open_session

    first = open_session()  # listens at the rendezvous
    second = open_session()  # port taken: listens on an ephemeral port and connects
    try:
        inbox = Inbox()
        sub = Subscriber(second, "rdv/test", m.Goal, inbox)
        pub = Publisher(first, "rdv/test", m.Goal)
        assert wait_until(lambda: (pub.put(m.Goal(0.0, "g", 1.0, 2.0)) or True) and len(inbox.items) > 0)
        sub.close()
        pub.close()
    finally:
        second.close()
        first.close()


@pytest.mark.filterwarnings("ignore::hypothesis.errors.NonInteractiveExampleWarning")
@pytest.mark.parametrize("cls", m.ALL_MESSAGES, ids=lambda c: c.TYPE)
def test_pub_sub_every_message_type(session_pair, ns, cls):
    a, b = session_pair
    msgs = [message_strategy(cls).example() for _ in range(5)]
    key = f"{ns}/typed/{cls.TYPE}"
    inbox = Inbox()
    # BLOCK congestion control: this test is about the types, and under load a DROP publisher may
    # drop a burst (commands are latest-wins by design)
    sub = Subscriber(b, key, cls, inbox, qos=QoS.EXPERIENCE)
    pub = Publisher(a, key, cls, qos=QoS.EXPERIENCE)
    assert pub.wait_matched(10.0)
    for msg in msgs:
        pub.put(msg)
    got = inbox.wait(len(msgs), timeout=15.0)
    assert [g for _, g in got] == msgs
    assert pub.stats.get(key).published == len(msgs)
    sub.close()
    pub.close()


def test_publisher_refuses_wrong_type(session_pair, ns):
    pub = Publisher(session_pair[0], f"{ns}/x", m.Goal)
    with pytest.raises(TypeError):
        pub.put(m.Odometry(0, 0, 0, 0, 0, 0))
    pub.close()


def test_sensor_subscriber_is_latest_wins():
    ch = Channel(capacity=1, ring=True)
    for i in range(5):
        ch.put(i)
    assert ch.get(0.1) == 4 and ch.get(0.01) is None


def test_query_reply_and_errors(session_pair, keys):
    a, b = session_pair

    def handler(payload):
        req = codec.decode(payload, m.Goal)
        return [m.Odometry(req.stamp, req.x, req.y, 0.0, 0.0, 0.0), m.Twist(req.stamp, 0.1, 0.2, 7)]

    q = Queryable(a, keys.sim_reset, handler)
    time.sleep(0.3)
    replies = request(b, keys.sim_reset, m.Goal(2.0, "g", 1.0, -1.0), timeout=3.0)
    assert replies == [m.Odometry(2.0, 1.0, -1.0, 0.0, 0.0, 0.0), m.Twist(2.0, 0.1, 0.2, 7)]
    from common.transport import QueryError

    with pytest.raises(QueryError, match="expected Goal"):
        request(b, keys.sim_reset, m.Odometry(0, 0, 0, 0, 0, 0), timeout=3.0)
    assert q.stats.get(keys.sim_reset).rejected == 1
    q.close()


def test_latched_publisher_serves_late_subscribers(session_pair, keys):
    a, b = session_pair
    grid = m.OccupancyGrid(0.0, 0.05, -1.0, -1.0, 3, 2, np.array([[0, 100, -1], [0, 0, 0]], np.int8))
    pub = LatchedPublisher(a, keys.map, m.OccupancyGrid)
    pub.put(grid)
    time.sleep(0.2)
    inbox = Inbox()
    sub = Subscriber(b, keys.map, m.OccupancyGrid, inbox, fetch_latest=True)
    assert inbox.wait(1)[0][1] == grid
    sub.close()
    pub.close()


def test_liveliness_appears_and_disappears(rendezvous, keys):
    watcher = zenoh.open(build_config(ZenohOptions(), listen=[rendezvous], connect=[]))
    events = []
    ls = watcher.liveliness().declare_subscriber(keys.alive_all, lambda s: events.append((str(s.key_expr), s.kind)))
    node = Node("probe", ZenohOptions(connect=(rendezvous,)), keys, node_id="n1")
    token = keys.alive("probe", "n1")
    assert wait_until(lambda: (token, zenoh.SampleKind.PUT) in events)
    assert [str(r.ok.key_expr) for r in watcher.liveliness().get(keys.alive_all, timeout=2.0) if r.ok] == [token]
    node.close()
    assert wait_until(lambda: (token, zenoh.SampleKind.DELETE) in events)
    ls.undeclare()
    watcher.close()


def test_fetch_latest_retries_until_the_latched_publisher_is_up(session_pair, keys):
    """Services start in any order: a subscriber that comes up before the map's publisher must
    still get a map that is never published again (only served to queries)."""
    a, b = session_pair
    grid = m.OccupancyGrid(0.0, 0.05, -1.0, -1.0, 3, 2, np.array([[0, 100, -1], [0, 0, 0]], np.int8))
    inbox = Inbox()
    sub = Subscriber(b, keys.map, m.OccupancyGrid, inbox, fetch_latest=True)
    time.sleep(1.0)  # the first query found nothing
    assert inbox.items == []
    served = []

    def answer(_payload):
        served.append(1)
        return [grid]

    q = Queryable(a, keys.map, answer)  # a late latched value: answers queries, never publishes
    assert inbox.wait(1)[0][1] == grid
    n = len(served)
    time.sleep(2.5)
    assert len(served) == n, "the subscriber kept querying after it had the value"
    sub.close()
    q.close()


def test_counters_per_key_for_exact_and_wildcard_subscribers(session_pair, ns):
    """Every reliable message arrives in order; a bad payload is counted (received and rejected) under
    the key it came on, for an exact key and for a wildcard's match, and the handler never sees it."""
    a, b = session_pair
    key = f"{ns}/cmd/r0"
    exact, wild = Inbox(), Inbox()
    stats = Stats()
    subs = [Subscriber(b, key, m.Twist, exact, QoS.EXPERIENCE, stats=stats),
            Subscriber(b, f"{ns}/cmd/*", m.Twist, wild, QoS.EXPERIENCE, stats=Stats())]
    pub = Publisher(a, key, m.Twist, QoS.EXPERIENCE)
    assert pub.wait_matched(10.0)
    time.sleep(0.2)
    n = 300
    for i in range(n):
        pub.put(m.Twist(float(i), 0.1, 0.0, i))
    a.put(key, b"\x81\xa1a", congestion_control=zenoh.CongestionControl.BLOCK)  # not a Twist
    pub.put(m.Twist(float(n), 0.1, 0.0, n))
    for inbox in (exact, wild):
        assert [g.seq for _, g in inbox.wait(n + 1, timeout=15.0)] == list(range(n + 1))
    assert wait_until(lambda: stats.get(key).rejected == 1)
    assert stats.snapshot() == {key: {"received": n + 2, "rejected": 1, "published": 0, "dropped": 0}}
    assert wait_until(lambda: subs[1].stats.get(key).rejected == 1)
    assert subs[1].stats.get(key).received == n + 2 and f"{ns}/cmd/*" not in subs[1].stats.snapshot()
    assert pub.stats.get(key).published == n + 1
    for s in subs:
        s.close()
    pub.close()
