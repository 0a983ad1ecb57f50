"""The planner follows one map publisher (issue 16, deliverable 2): the first whose map it uses, by
the zenoh id the transport gives (source_info on a latched publisher's puts, the replier id on a
fetched map). A different map from another session, or one put with no id, is counted and dropped;
the same map from a new session (a restarted sim) is followed; a map that puts the robot in a wall
is still held and logged (tests/node/test_hostile_planner.py)."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from common import codec
from common.grid import GridMap
from common.messages import OccupancyGrid
from common.transport import LatchedPublisher, ZenohOptions, open_session
from services.global_planner.core import AStarPlanner, GlobalPlannerCore, PlannerConfig
from services.global_planner.node import PlannerNode
from tests.node.test_planner_node import Harness, island_map


@pytest.fixture
def planner(rendezvous, keys):
    h = Harness(keys, AStarPlanner(), PlannerConfig())
    yield h
    h.close()


def other_map(cell: tuple[int, int] = (25, 55)) -> GridMap:
    """The island map with one more occupied cell, away from the robot."""
    d = island_map().data.copy()
    d[cell] = 100
    return GridMap(d, 0.1)


def wait(pred, timeout: float = 10.0) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(0.05)
    return pred()


def test_a_map_from_another_publisher_is_counted_and_dropped(planner, keys):
    h = planner
    h.send_map(island_map())
    assert wait(lambda: h.node.core.grid is not None)
    assert h.node._map_source == str(h.sess.zid())
    intruder = open_session(ZenohOptions())
    try:
        forged = LatchedPublisher(intruder, keys.map, OccupancyGrid)
        assert forged.wait_matched(10.0)
        forged.put(other_map().to_message())  # a publisher of its own: another id
        assert wait(lambda: h.node.maps_foreign == 1)
        intruder.put(keys.map, codec.encode(other_map((24, 55)).to_message()))  # a bare put: no id at all
        assert wait(lambda: h.node.maps_foreign == 2)
        assert h.node.node.stats.get(keys.map).rejected >= 2
        assert h.node.core.grid.data[25, 55] == 0 and h.node.core.grid.data[24, 55] == 0  # the map stayed
        forged.close()
    finally:
        intruder.close()
    # the publisher it follows still replaces the map
    h.map_pub.put(other_map().to_message())
    assert wait(lambda: h.node.core.grid.data[25, 55] == 100)
    assert h.node.maps_foreign == 2


def test_the_same_map_from_a_new_publisher_is_followed(planner, keys):
    """A restarted sim opens a new session: the same map from it moves the planner over to it."""
    h = planner
    h.send_map(island_map())
    assert wait(lambda: h.node.core.grid is not None)
    restarted = open_session(ZenohOptions())
    try:
        pub = LatchedPublisher(restarted, keys.map, OccupancyGrid)
        assert pub.wait_matched(10.0)
        pub.put(island_map().to_message(stamp=1.0))
        assert wait(lambda: h.node._map_source == str(restarted.zid()))
        h.map_pub.put(other_map().to_message())  # the old session is no longer the map's publisher
        assert wait(lambda: h.node.maps_foreign == 1)
        assert h.node.core.grid.data[25, 55] == 0
        pub.put(other_map().to_message())
        assert wait(lambda: h.node.core.grid.data[25, 55] == 100)
        pub.close()
    finally:
        restarted.close()


def test_a_fetched_map_and_later_puts_carry_the_same_id(rendezvous, keys):
    """A planner that starts after the map was published fetches it (the replier's id); the same
    publisher's later put (its source_info) is then taken as coming from the same publisher."""
    sess = open_session(ZenohOptions())
    pub = LatchedPublisher(sess, keys.map, OccupancyGrid)
    pub.put(island_map().to_message())
    node = PlannerNode(GlobalPlannerCore(AStarPlanner(), PlannerConfig()), ZenohOptions(), keys)
    thread = threading.Thread(target=node.spin, daemon=True)
    thread.start()
    try:
        assert wait(lambda: node.core.grid is not None)
        assert node._map_source == str(sess.zid())
        assert pub.wait_matched(10.0)
        pub.put(other_map().to_message())
        assert wait(lambda: node.core.grid.data[25, 55] == 100)
        assert node.maps_foreign == 0
        assert np.array_equal(node.core.grid.data, other_map().data)
    finally:
        node.node.stop_event.set()
        thread.join(2.0)
        node.close()
        pub.close()
        sess.close()
