"""The planner node over real zenoh on loopback: map + odom + goal in, Path + NavStatus out; replan."""

from __future__ import annotations

import queue
import threading
import time

import numpy as np
import pytest

from common.grid import GridMap
from common.messages import Goal, NavStatus, OccupancyGrid, Odometry, Path, Replan
from common.transport import LatchedPublisher, Publisher, QoS, Subscriber, ZenohOptions, open_session
from services.global_planner.core import AStarPlanner, GlobalPlannerCore, PlannerConfig, make_planner
from services.global_planner.node import PlannerNode


def island_map() -> GridMap:
    """6 x 3 m walled room with an island in the middle: two ways from left to right."""
    d = np.zeros((30, 60), np.int8)
    d[0, :] = d[-1, :] = d[:, 0] = d[:, -1] = 100
    d[10:20, 10:50] = 100
    return GridMap(d, 0.1)


class Harness:
    def __init__(self, keys, planner, cfg: PlannerConfig) -> None:
        self.keys = keys
        self.node = PlannerNode(GlobalPlannerCore(planner, cfg), ZenohOptions(), keys)
        self.thread = threading.Thread(target=self.node.spin, daemon=True)
        self.thread.start()
        self.sess = open_session(ZenohOptions())
        self.paths: queue.Queue[Path] = queue.Queue()
        self.status: queue.Queue[NavStatus] = queue.Queue()
        self.subs = [Subscriber(self.sess, keys.waypoints, Path, lambda m, k: self.paths.put(m)),
                     Subscriber(self.sess, keys.nav_status, NavStatus, lambda m, k: self.status.put(m))]
        self.map_pub = LatchedPublisher(self.sess, keys.map, OccupancyGrid)
        self.odom_pub = Publisher(self.sess, keys.odom, Odometry, QoS.SENSOR)
        self.goal_pub = Publisher(self.sess, keys.goal, Goal)
        self.replan_pub = Publisher(self.sess, keys.replan, Replan)
        self.pose = (0.5, 0.5)
        self.stamp = 0.0
        self._stop = threading.Event()
        self._odom = threading.Thread(target=self._odom_loop, daemon=True)
        self._odom.start()

    def _odom_loop(self) -> None:
        while not self._stop.is_set():
            self.odom_pub.put(Odometry(stamp=self.stamp, x=self.pose[0], y=self.pose[1], theta=0.0, v=0.0, w=0.0))
            self._stop.wait(0.02)

    def send_map(self, grid: GridMap) -> None:
        assert self.map_pub.wait_matched(10.0)
        self.map_pub.put(grid.to_message(stamp=0.0))

    def next_path(self, timeout: float = 15.0) -> Path:
        return self.paths.get(timeout=timeout)

    def close(self) -> None:
        self._stop.set()
        self._odom.join(1.0)
        for s in self.subs:
            s.close()
        for p in (self.map_pub, self.odom_pub, self.goal_pub, self.replan_pub):
            p.close()
        self.sess.close()
        self.node.node.stop_event.set()
        self.thread.join(2.0)
        self.node.close()


@pytest.fixture
def harness(rendezvous, keys):
    made: list[Harness] = []

    def make(planner, cfg: PlannerConfig = PlannerConfig()) -> Harness:
        h = Harness(keys, planner, cfg)
        made.append(h)
        return h

    yield make
    for h in made:
        h.close()


def min_distance(points: np.ndarray, q) -> float:
    """Smallest distance from the polyline's samples to the point q."""
    pts = np.asarray(points, np.float64)
    t = np.linspace(0, 1, 50)[None, :, None]
    samples = (pts[:-1, None] + (pts[1:] - pts[:-1])[:, None] * t).reshape(-1, 2)
    return float(np.min(np.linalg.norm(samples - np.asarray(q), axis=1)))


def test_node_answers_a_goal_with_a_path_and_planning_status(harness):
    h = harness(make_planner("sac"))
    h.send_map(island_map())
    assert h.goal_pub.wait_matched(10.0)
    h.goal_pub.put(Goal(stamp=0.0, goal_id="g1", x=5.5, y=0.5))
    path = h.next_path()
    assert path.goal_id == "g1" and path.status in ("ok", "fallback") and path.planner == "sac"
    assert path.stage == "skip" and len(path.points) == 2  # the start sees the goal along the bottom
    assert np.allclose(path.points[0], (0.5, 0.5), atol=1e-4) and np.allclose(path.points[-1], (5.5, 0.5), atol=1e-4)
    st = h.status.get(timeout=5.0)
    assert st.goal_id == "g1" and st.state == "planning"
    # an enclosed / occupied goal: Path no_path and NavStatus failed
    h.goal_pub.put(Goal(stamp=1.0, goal_id="g2", x=3.0, y=1.5))  # inside the island
    path = h.next_path()
    assert path.goal_id == "g2" and path.status == "no_path" and len(path.points) == 0
    states = []
    deadline = time.monotonic() + 5.0
    while "failed" not in states and time.monotonic() < deadline:
        try:
            st = h.status.get(timeout=0.5)
        except queue.Empty:
            continue
        if st.goal_id == "g2":
            states.append(st.state)
    assert "failed" in states


def test_replan_marks_reported_obstacles_and_avoids_them(harness):
    h = harness(AStarPlanner(), PlannerConfig(obstacle_radius=0.3, obstacle_ttl=30.0))
    h.send_map(island_map())
    assert h.goal_pub.wait_matched(10.0)
    h.goal_pub.put(Goal(stamp=0.0, goal_id="g1", x=5.5, y=0.5))
    first = h.next_path()
    assert first.status == "ok" and first.points[:, 1].max() < 1.1  # the short way, along the bottom
    assert first.stage == "astar"
    # the robot has moved a little and reports the corridor blocked ahead of it
    h.pose, h.stamp = (1.0, 0.5), 2.0
    time.sleep(0.2)  # let the node see the new pose
    blocker = (3.0, 0.5)
    assert h.replan_pub.wait_matched(10.0)
    h.replan_pub.put(Replan(stamp=2.0, goal_id="g1", reason="blocked", x=1.0, y=0.5,
                            obstacles=np.array([blocker], np.float32)))
    second = h.next_path()
    assert second.goal_id == "g1" and second.status == "ok"
    assert np.allclose(second.points[0], (1.0, 0.5), atol=1e-4)  # from the current pose
    assert second.points[:, 1].max() > 2.0  # around the top of the island
    assert min_distance(second.points, blocker) > 0.3 + 0.2  # clear of the reported cells + robot
