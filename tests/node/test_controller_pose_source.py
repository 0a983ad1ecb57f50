"""`agv controller --pose-source pose` over real zenoh on loopback: it holds still until a
localiser's first estimate, drives on the odometry mapped through the estimate, and a lost
localisation stops it and fails the goal with the reason in NavStatus."""

from __future__ import annotations

import threading
import time

import numpy as np

from common.messages import LaserScan, NavStatus, Odometry, Path, PoseEstimate, Twist
from common.transport import Publisher, QoS, Subscriber, ZenohOptions, open_session
from services.local_controller.node import ControllerNode, ControllerNodeConfig
from services.local_controller.pid import PIDController
from tests.node.test_controller_node import Inbox, scan


def test_controller_drives_on_the_localised_pose_and_stops_when_it_is_lost(rendezvous, keys):
    node = ControllerNode(PIDController(), ZenohOptions(listen=(rendezvous,)), keys,
                          ControllerNodeConfig(scan_timeout=5.0, pose_source="pose"))
    spin = threading.Thread(target=node.spin, daemon=True)
    spin.start()
    s = open_session(ZenohOptions(connect=(rendezvous,)))
    cmds, status = Inbox(), Inbox()
    subs = [Subscriber(s, keys.cmd_vel, Twist, cmds, QoS.COMMAND),
            Subscriber(s, keys.nav_status, NavStatus, status, QoS.COMMAND)]
    odom_pub = Publisher(s, keys.odom, Odometry, QoS.SENSOR)
    scan_pub = Publisher(s, keys.laser_scan, LaserScan, QoS.SENSOR)
    pose_pub = Publisher(s, keys.pose, PoseEstimate, QoS.SENSOR)
    path_pub = Publisher(s, keys.waypoints, Path, QoS.COMMAND)
    seq = [0]

    def step(stamp: float, odom_xy=(0.0, 0.0)) -> Twist | None:
        """One scan at ``stamp`` with its odometry; the answer (re-sent: sensors are best effort)."""
        seq[0] += 1
        for _ in range(20):
            odom_pub.put(Odometry(stamp=stamp, x=odom_xy[0], y=odom_xy[1], theta=0.0, v=0.0, w=0.0))
            scan_pub.put(scan(seq[0], stamp))
            tw = cmds.wait_for(lambda m, k=seq[0]: m.seq == k, timeout=0.3)
            if tw is not None:
                return tw
        return None

    try:
        assert path_pub.wait_matched(5.0) and pose_pub.wait_matched(5.0)
        # the goal lies 2 m ahead along +y of the map; the odometry thinks the robot faces +x at
        # (0, 0), the localiser knows it stands at (1, 0) facing +y
        path_pub.put(Path(0.0, "g1", "astar", "ok", np.array([[1.0, 0.0], [1.0, 2.0]], np.float32)))
        time.sleep(0.3)
        tw = step(0.1)
        assert tw is not None and (tw.v, tw.w) == (0.0, 0.0)  # no estimate yet: hold still
        for k in range(3):  # the estimate of the scan just answered, then more scans
            pose_pub.put(PoseEstimate(0.1 + 0.1 * k, 1.0, 0.0, np.pi / 2, np.diag([1e-4, 1e-4, 1e-4]).astype(np.float32)))
            time.sleep(0.1)
            tw = step(0.2 + 0.1 * k)
        assert tw is not None and tw.v > 0.0 and abs(tw.w) < 0.3  # the goal is straight ahead on the map
        # the localiser goes quiet: after 1 s of odometry time without an estimate the robot stops
        tw = step(2.0)
        assert tw is not None and (tw.v, tw.w) == (0.0, 0.0)
        failed = status.wait_for(lambda m: m.state == "failed", timeout=3.0)
        assert failed is not None and "localisation lost" in failed.detail, failed
    finally:
        for x in (*subs, odom_pub, scan_pub, pose_pub, path_pub):
            x.close()
        s.close()
        node.close()
        spin.join(timeout=3)
