"""The view's node over real zenoh on loopback: it listens on 127.0.0.1 only, a malformed message is
counted and dropped while the view goes on, every robot of the namespace shows up, and a Foxglove
client that subscribes after the map was sent still gets it."""

from __future__ import annotations

import numpy as np
import pytest

from common import codec
from common import messages as m
from common.transport import ZenohOptions, open_session
from services.viewer.node import ViewerNode
from tests.conftest import wait

websockets_sync = pytest.importorskip("websockets.sync.client")


@pytest.fixture
def net(rendezvous, keys):
    session = open_session(ZenohOptions(listen=(rendezvous,)))
    view = ViewerNode(ZenohOptions(connect=(rendezvous,)), keys.ns, port=0)
    yield session, view
    view.close()
    session.close()


def _listening(port: int) -> list[str]:
    """Local addresses (hex, as /proc/net/tcp{,6} has them) of the sockets listening on ``port``."""
    found = []
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        try:
            with open(table) as f:
                rows = f.read().splitlines()[1:]
        except OSError:
            continue
        for row in rows:
            cols = row.split()
            addr, p = cols[1].split(":")
            if int(p, 16) == port and cols[3] == "0A":  # LISTEN
                found.append(addr)
    return found


def test_the_server_listens_on_the_loopback_only(net):
    _, view = net
    assert view.url == f"ws://127.0.0.1:{view.port}"
    assert _listening(view.port) == ["0100007F"]  # 127.0.0.1, nothing else (no 0.0.0.0, no ::)


def test_a_malformed_message_is_counted_and_dropped_and_the_view_goes_on(net, keys):
    session, view = net
    r1 = keys.for_robot("r1")
    pub = session.declare_publisher(keys.odom)
    pub1 = session.declare_publisher(r1.odom)
    wait(lambda: pub.matching_status.matching and pub1.matching_status.matching, what="the view's subscriptions")
    for n, bad in enumerate((b"\x00garbage", codec.encode(m.Goal(0.0, "g", 1.0, 2.0))), start=1):
        pub.put(bad)  # not msgpack; another type (one at a time: a sensor key keeps only the latest)
        wait(lambda n=n: view.node.stats.get(keys.odom).rejected >= n, what=f"{n} rejected")
    pub.put(codec.encode(m.Odometry(1.0, 0.5, 0.5, 0.0, 0.0, 0.0)))
    pub1.put(codec.encode(m.Odometry(1.0, -0.5, 0.5, 0.0, 0.0, 0.0)))
    wait(lambda: view.published.get("/r0/odom") and view.published.get("/r1/odom"), what="both robots' poses")
    assert view.published["/tf"] >= 2 and view._worker.is_alive()


def test_a_late_client_gets_the_map_sent_before_it_came(net, keys):
    import base64
    import json
    import struct

    from tests.foxglove_decode import decoder

    session, view = net
    pub = session.declare_publisher(keys.map)
    wait(lambda: pub.matching_status.matching, what="the view's map subscription")
    pub.put(codec.encode(m.OccupancyGrid(0.0, 0.1, -1.0, -2.0, 3, 2, np.array([[0, 100, -1], [0, 0, 0]], "<i1"))))
    wait(lambda: view.published.get("/map"), what="the map")
    with websockets_sync.connect(view.url, subprotocols=["foxglove.sdk.v1"], proxy=None) as ws:
        assert json.loads(ws.recv(timeout=5))["op"] == "serverInfo"
        (ch,) = json.loads(ws.recv(timeout=5))["channels"]
        assert (ch["topic"], ch["schemaName"], ch["encoding"]) == ("/map", "foxglove.Grid", "protobuf")
        ws.send(json.dumps({"op": "subscribe", "subscriptions": [{"id": 3, "channelId": int(ch["id"])}]}))
        frame = ws.recv(timeout=5)
        assert frame[0] == 1 and struct.unpack_from("<I", frame, 1)[0] == 3
        grid = decoder("foxglove.Grid", "protobuf", base64.b64decode(ch["schema"]))(frame[13:])
        assert grid.column_count == 3 and list(np.frombuffer(grid.data, "<i1")) == [0, 100, -1, 0, 0, 0]
