"""Valid but hostile messages against a real controller node over real zenoh (issue 16, deliverable 2):
odometry, paths and collision reports far off any map, odometry at absurd speeds and scans with absurd
stamps, beam counts, angles or ranges are counted and dropped, never followed (nor answered)."""

from __future__ import annotations

import time

import numpy as np

from common import codec
from common.messages import LaserScan, Odometry, Path, Replan
from tests.node.test_controller_node import _until_answered, scan, wired  # noqa: F401 (the fixture)


def _rejected(node, key: str, n: int, timeout: float = 5.0) -> int:
    end = time.monotonic() + timeout
    while node.node.stats.get(key).rejected < n and time.monotonic() < end:
        time.sleep(0.05)
    return node.node.stats.get(key).rejected


def test_hostile_path_odometry_and_collision_report_are_counted_and_dropped(wired, keys):  # noqa: F811
    node, s, pubs, cmds, status = wired
    assert _until_answered(pubs, cmds, 1, 0.1) is not None
    evil = [Path(stamp=0.1, goal_id="far", planner="x", status="ok", points=np.array([[3e38, 1.0]], np.float32)),
            Path(stamp=0.1, goal_id="long", planner="x", status="ok",
                 points=np.zeros((100_001, 2), np.float32))]
    for p in evil:
        pubs["path"].put(p)
        time.sleep(0.05)
    pubs["odom"].put(Odometry(stamp=0.15, x=1e18, y=0.0, theta=0.0, v=0.0, w=0.0))
    s.put(keys.replan, codec.encode(
        Replan(stamp=0.1, goal_id="", reason="collision", x=1e308, y=0.0, obstacles=np.zeros((0, 2), np.float32))))
    assert _rejected(node, keys.waypoints, 2) == 2
    assert _rejected(node, keys.odom, 1) == 1
    assert _rejected(node, keys.replan, 1) == 1
    assert node.follower.goal_id not in ("far", "long") and node.follower.state != "failed"
    assert node.node.loop_errors == 0
    # still drives a sane path
    pubs["path"].put(Path(stamp=0.2, goal_id="g", planner="x", status="ok", points=np.array([[2.0, 1.0]], np.float32)))
    end = time.monotonic() + 5
    while node.follower.goal_id != "g" and time.monotonic() < end:
        time.sleep(0.05)
    tw = _until_answered(pubs, cmds, 2, 0.3)
    assert tw is not None and tw.v > 0


def _until_rejected(node, key: str, put, n: int, timeout: float = 5.0) -> bool:
    """put() again (the sensor path is best effort) until the node has counted n rejected on key."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        put()
        t = time.monotonic() + 0.3
        while time.monotonic() < t:
            if node.node.stats.get(key).rejected >= n:
                return True
            time.sleep(0.02)
    return False


def test_hostile_scans_and_odometry_are_counted_dropped_and_never_answered(wired, keys):  # noqa: F811
    node, s, pubs, cmds, status = wired
    assert _until_answered(pubs, cmds, 1, 0.1) is not None
    good = scan(2, 0.15)

    def evil(seq: int, **kw) -> LaserScan:
        base = dict(stamp=good.stamp, seq=seq, angle_min=good.angle_min, angle_max=good.angle_max,
                    angle_increment=good.angle_increment, range_min=good.range_min, range_max=good.range_max,
                    ranges=good.ranges)
        base.update(kw)
        return LaserScan(**base)

    scans = [evil(1001, stamp=1e300), evil(1002, ranges=np.full(1_000_000, 3.0, np.float32)),
             evil(1003, range_max=1e308), evil(1004, angle_increment=0.0), evil(1005, angle_increment=1e300),
             evil(1006, angle_min=-1e18, angle_max=1e18), evil(1007, ranges=np.full(360, 3e38, np.float32))]
    for i, sc in enumerate(scans, 1):
        assert _until_rejected(node, keys.laser_scan, lambda sc=sc: pubs["scan"].put(sc), i), sc.seq
    odoms = [Odometry(stamp=0.15, x=1e18, y=0.0, theta=0.0, v=0.0, w=0.0),
             Odometry(stamp=0.15, x=0.0, y=-1e18, theta=0.0, v=0.0, w=0.0),
             Odometry(stamp=0.15, x=0.0, y=0.0, theta=0.0, v=1e308, w=0.0),
             Odometry(stamp=0.15, x=0.0, y=0.0, theta=0.0, v=0.0, w=-1e308),
             Odometry(stamp=1e300, x=0.0, y=0.0, theta=0.0, v=0.0, w=0.0)]
    for i, od in enumerate(odoms, 1):
        assert _until_rejected(node, keys.odom, lambda od=od: pubs["odom"].put(od), i)
    time.sleep(0.3)
    assert not [c for c in cmds.items if c.seq >= 1001], "a hostile scan was answered"
    assert node.node.loop_errors == 0
    assert node._odom is None or abs(node._odom.v) <= 50 and abs(node._odom.x) <= 1e4
    # still serves: a sane scan is answered, and a sane path is driven
    assert _until_answered(pubs, cmds, 2, 0.2) is not None
    pubs["path"].put(Path(stamp=0.3, goal_id="g", planner="x", status="ok", points=np.array([[2.0, 1.0]], np.float32)))
    end = time.monotonic() + 5
    while node.follower.goal_id != "g" and time.monotonic() < end:
        time.sleep(0.05)
    tw = _until_answered(pubs, cmds, 3, 0.35)
    assert tw is not None and tw.v > 0
