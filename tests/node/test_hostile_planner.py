"""Valid but hostile messages against a real planner node over real zenoh (issue 16, deliverable 2).

Each of these once killed the planner or poisoned it for good: a Goal at x = 1e18 and a Replan at
x = 1e308 (OverflowError in nearest_free), a Replan with 10^6 obstacle points (916 MB for 10 s), a
4 x 4 OccupancyGrid at 1e-300 m (replaced the map, every later goal failed). Now each is counted as
rejected on its key and dropped, the node keeps running, and a goal sent afterwards is planned on
the map it had.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from common.grid import GridMap
from common.messages import Goal, OccupancyGrid, Odometry, Path, Replan
from common.transport import LatchedPublisher, Publisher, QoS, Subscriber, ZenohOptions, open_session
from services.global_planner.core import AStarPlanner, PlannerConfig
from tests.conftest import child_env
from tests.node.test_planner_node import Harness, island_map


@pytest.fixture
def planner(rendezvous, keys):
    h = Harness(keys, AStarPlanner(), PlannerConfig())
    yield h
    h.close()


def hostile_messages() -> list[tuple[str, object]]:
    return [
        ("goal", Goal(stamp=1.0, goal_id="far", x=1e18, y=0.5)),
        ("goal", Goal(stamp=1.0, goal_id="far-y", x=0.5, y=-1e18)),
        ("replan", Replan(stamp=1.0, goal_id="g1", reason="blocked", x=1e308, y=0.5,
                          obstacles=np.zeros((0, 2), np.float32))),
        ("replan", Replan(stamp=1.0, goal_id="g1", reason="blocked", x=1.0, y=0.5,
                          obstacles=np.random.default_rng(0).uniform(0, 6, (1_000_000, 2)).astype(np.float32))),
        ("replan", Replan(stamp=1.0, goal_id="g1", reason="blocked", x=1.0, y=0.5,
                          obstacles=np.array([[3.0e38, 0.5]], np.float32))),
        ("map", OccupancyGrid(stamp=0.0, resolution=1e-300, origin_x=0.0, origin_y=0.0, width=4, height=4,
                              data=np.zeros((4, 4), np.int8))),
    ]


def wait_rejected(node, key: str, n: int, timeout: float = 10.0) -> int:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        got = node.node.stats.get(key).rejected
        if got >= n:
            return got
        time.sleep(0.05)
    return node.node.stats.get(key).rejected


def test_hostile_goals_replans_and_grid_are_counted_dropped_and_the_next_goal_is_planned(planner, keys):
    h = planner
    h.send_map(island_map())
    assert h.goal_pub.wait_matched(10.0) and h.replan_pub.wait_matched(10.0)
    h.goal_pub.put(Goal(stamp=0.0, goal_id="g1", x=5.5, y=0.5))
    first = h.next_path()
    assert first.goal_id == "g1" and first.status == "ok"

    # reliable with BLOCK: the 8 MB replan must not be dropped by the sender's congestion control
    pubs = {"goal": h.goal_pub, "replan": Publisher(h.sess, keys.replan, Replan, QoS.EXPERIENCE), "map": h.map_pub}
    assert pubs["replan"].wait_matched(10.0)
    for kind, msg in hostile_messages():
        pubs[kind].put(msg)
    assert wait_rejected(h.node, keys.goal, 2) == 2
    assert wait_rejected(h.node, keys.replan, 3) == 3
    assert wait_rejected(h.node, keys.map, 1) == 1
    time.sleep(0.3)  # anything that got through would be planned by now

    assert h.node.node.loop_errors == 0 and h.thread.is_alive()
    assert h.paths.empty(), "a hostile message was acted on"  # no plan for any of them
    # the sender of a goal off the map learns why (the newest refused goal is answered)
    refusals = []
    while not h.status.empty():
        st = h.status.get()
        if st.state == "failed":
            refusals.append(st)
    assert refusals and refusals[-1].goal_id == "far-y" and "outside the map" in refusals[-1].detail
    # the working map is still the island map: the next goal is planned round the island
    h.goal_pub.put(Goal(stamp=2.0, goal_id="after", x=5.5, y=2.5))
    path = h.next_path()
    assert path.goal_id == "after" and path.status == "ok"
    assert np.allclose(path.points[-1], (5.5, 2.5), atol=1e-4)
    assert h.node.core.grid.width == 60 and h.node.core.grid.resolution == 0.1


def test_a_map_that_puts_the_robot_in_a_wall_is_held_until_a_reset_frees_it(planner, keys):
    h = planner
    h.send_map(island_map())
    assert h.goal_pub.wait_matched(10.0)
    h.pose, h.stamp = (0.5, 0.5), 5.0
    time.sleep(0.3)
    walled = island_map().data.copy()
    walled[3:8, 3:8] = 100  # a block on the robot
    h.map_pub.put(GridMap(walled, 0.1).to_message())
    end = time.monotonic() + 10
    while h.node.maps_held == 0 and time.monotonic() < end:
        time.sleep(0.05)
    assert h.node.maps_held == 1
    assert h.node.core.grid.data[5, 5] == 0  # the working map stayed
    h.goal_pub.put(Goal(stamp=5.0, goal_id="g1", x=5.5, y=0.5))
    assert h.next_path().status == "ok"  # planned from the robot's pose on the working map
    # the sim is reset (its clock goes back) and the robot stands where the held map is free
    h.pose, h.stamp = (5.5, 2.5), 0.0
    end = time.monotonic() + 10
    while h.node.core.grid.data[5, 5] == 0 and time.monotonic() < end:
        time.sleep(0.05)
    assert h.node.core.grid.data[5, 5] == 100


def test_a_planner_process_survives_hostile_messages_without_a_restart(rendezvous, keys, tmp_path):
    """The real `agv planner` process: still the same pid afterwards, and it plans the next goal."""
    log = tmp_path / "planner.log"
    with open(log, "w") as out:
        proc = subprocess.Popen([sys.executable, "-m", "services.cli", "planner", "--algo", "astar",
                                 "--ns", keys.ns, "--robot", keys.robot], env=child_env(rendezvous),
                                stdout=out, stderr=subprocess.STDOUT, start_new_session=True)
    sess = open_session(ZenohOptions(listen=(rendezvous,)))
    paths: list[Path] = []
    sub = Subscriber(sess, keys.waypoints, Path, lambda m, k: paths.append(m))
    map_pub = LatchedPublisher(sess, keys.map, OccupancyGrid)
    odom = Publisher(sess, keys.odom, Odometry, QoS.SENSOR)
    pubs = {"goal": Publisher(sess, keys.goal, Goal), "replan": Publisher(sess, keys.replan, Replan, QoS.EXPERIENCE),
            "map": map_pub}
    try:
        assert map_pub.wait_matched(60.0), "the planner did not come up"
        map_pub.put(island_map().to_message())
        assert pubs["goal"].wait_matched(20.0) and pubs["replan"].wait_matched(20.0)

        def plan(goal_id: str, x: float, y: float) -> Path:
            end = time.monotonic() + 30
            while time.monotonic() < end:
                odom.put(Odometry(stamp=1.0, x=0.5, y=0.5, theta=0.0, v=0.0, w=0.0))
                pubs["goal"].put(Goal(stamp=1.0, goal_id=goal_id, x=x, y=y))
                t = time.monotonic() + 1.0
                while time.monotonic() < t:
                    hit = [p for p in paths if p.goal_id == goal_id]
                    if hit:
                        return hit[0]
                    time.sleep(0.05)
            raise AssertionError(f"no plan for {goal_id}: {log.read_text()[-2000:]}")

        assert plan("g1", 5.5, 0.5).status == "ok"
        for kind, msg in hostile_messages():
            pubs[kind].put(msg)
        time.sleep(1.0)
        assert proc.poll() is None, log.read_text()[-2000:]
        after = plan("after", 5.5, 2.5)
        assert after.status == "ok" and np.allclose(after.points[-1], (5.5, 2.5), atol=1e-4)
        assert proc.poll() is None
        text = log.read_text()
        assert "Traceback" not in text and "rejected payload on" in text
    finally:
        for x in (sub, map_pub, odom, pubs["goal"], pubs["replan"]):
            x.close()
        sess.close()
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGTERM)
        proc.wait(10)
