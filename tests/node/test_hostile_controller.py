"""Valid but hostile messages against a real controller node over real zenoh (issue 16, deliverable 2):
odometry, paths and collision reports far off any map are counted and dropped, never followed."""

from __future__ import annotations

import time

import numpy as np

from common import codec
from common.messages import Odometry, Path, Replan
from tests.node.test_controller_node import _until_answered, wired  # noqa: F401 (the fixture)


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
