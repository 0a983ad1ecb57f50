"""The controller node over real zenoh on loopback: lockstep answers, path -> status, watchdog, bad input."""

from __future__ import annotations

import math
import threading
import time

import numpy as np
import pytest

from common.messages import LaserScan, NavStatus, Odometry, Path, Twist
from common.transport import Publisher, QoS, Subscriber, ZenohOptions, open_session
from services.local_controller.node import ControllerNode, ControllerNodeConfig
from services.local_controller.pid import PIDController

AMIN, AINC = -math.pi / 2 + math.pi / 720, math.pi / 360


class Inbox:
    def __init__(self) -> None:
        self.items: list = []
        self.cond = threading.Condition()

    def __call__(self, msg, key) -> None:
        with self.cond:
            self.items.append(msg)
            self.cond.notify_all()

    def wait_for(self, pred, timeout: float = 5.0):
        end = time.monotonic() + timeout
        with self.cond:
            while True:
                hit = [m for m in self.items if pred(m)]
                if hit:
                    return hit[0]
                left = end - time.monotonic()
                if left <= 0:
                    return None
                self.cond.wait(left)


def scan(seq: int, stamp: float) -> LaserScan:
    return LaserScan(stamp=stamp, seq=seq, angle_min=AMIN, angle_max=AMIN + 359 * AINC, angle_increment=AINC,
                     range_min=0.2, range_max=10.0, ranges=np.full(360, 3.0, np.float32))


@pytest.fixture
def wired(rendezvous, keys):
    node = ControllerNode(PIDController(), ZenohOptions(listen=(rendezvous,)), keys,
                          ControllerNodeConfig(scan_timeout=0.5))
    spin = threading.Thread(target=node.spin, daemon=True)
    spin.start()
    s = open_session(ZenohOptions(connect=(rendezvous,)))
    cmds, status = Inbox(), Inbox()
    subs = [Subscriber(s, keys.cmd_vel, Twist, cmds, QoS.COMMAND),
            Subscriber(s, keys.nav_status, NavStatus, status, QoS.COMMAND)]
    pubs = {"odom": Publisher(s, keys.odom, Odometry, QoS.SENSOR),
            "scan": Publisher(s, keys.laser_scan, LaserScan, QoS.SENSOR),
            "path": Publisher(s, keys.waypoints, Path, QoS.COMMAND)}
    yield node, s, pubs, cmds, status
    for x in (*subs, *pubs.values()):
        x.close()
    s.close()
    node.close()
    spin.join(timeout=3)


def _until_answered(pubs, cmds, seq: int, stamp: float, timeout: float = 8.0):
    """Publish odom + scan (re-sent: the sensor path is best effort) until the answer arrives."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        pubs["odom"].put(Odometry(stamp=stamp, x=0.0, y=0.0, theta=0.0, v=0.0, w=0.0))
        pubs["scan"].put(scan(seq, stamp))
        tw = cmds.wait_for(lambda m: m.seq == seq, timeout=0.3)
        if tw is not None:
            return tw
    return None


def test_answers_scans_in_lockstep_and_drives_a_path(wired):
    node, s, pubs, cmds, status = wired
    tw = _until_answered(pubs, cmds, 1, 0.1)
    assert tw is not None and (tw.v, tw.w) == (0.0, 0.0)  # no path yet: idle, but answered
    assert tw.source == "follower"  # ... by the follower's own stop, which is not the PID's
    path = Path(stamp=0.1, goal_id="g7", planner="test", status="ok", points=np.array([[2.0, 1.0]], np.float32))
    for _ in range(20):
        pubs["path"].put(path)
        if status.wait_for(lambda m: m.goal_id == "g7", timeout=0.2) or node.follower.goal_id == "g7":
            break
    tw = _until_answered(pubs, cmds, 2, 0.2)
    assert tw is not None and tw.v > 0 and tw.w > 0  # PID toward (2, 1): forward and left
    assert tw.source == "pid"  # the wire says who decided it (Twist v2)
    st = status.wait_for(lambda m: m.goal_id == "g7" and m.state == "driving")
    assert st is not None and st.n_waypoints == 1
    assert math.isclose(st.distance_to_goal, math.hypot(2.0, 1.0), rel_tol=1e-5)


def test_zero_command_when_scans_stop(wired):
    node, s, pubs, cmds, status = wired
    assert _until_answered(pubs, cmds, 5, 0.5) is not None
    stop = cmds.wait_for(lambda m: m.seq == -1, timeout=3.0)  # 0.5 s of silence
    assert stop is not None and (stop.v, stop.w) == (0.0, 0.0)


def test_bad_payload_is_counted_and_node_goes_on(wired, keys):
    node, s, pubs, cmds, status = wired
    assert _until_answered(pubs, cmds, 1, 0.1) is not None
    for _ in range(5):
        s.put(keys.laser_scan, b"\x93garbage")
        time.sleep(0.05)
    assert _until_answered(pubs, cmds, 2, 0.2) is not None
    assert node.node.stats.get(keys.laser_scan).rejected >= 1
