"""The mapper node over real zenoh on loopback: scans + odometry from a noisy-odometry sim in,
a PoseEstimate per scan and the latched growing map out; malformed payloads counted and dropped."""

from __future__ import annotations

import math
import threading
import time

from common.grid import OCCUPIED, GridMap
from common.messages import LaserScan, OccupancyGrid, Odometry, PoseEstimate
from common.transport import Publisher, QoS, Subscriber, ZenohOptions, open_session
from services.mapper.node import MapperNode, MapperNodeConfig


class Inbox:
    def __init__(self) -> None:
        self.items: list = []
        self.cond = threading.Condition()

    def __call__(self, msg, key) -> None:
        with self.cond:
            self.items.append(msg)
            self.cond.notify_all()

    def wait_count(self, n: int, timeout: float = 10.0) -> bool:
        end = time.monotonic() + timeout
        with self.cond:
            while len(self.items) < n:
                left = end - time.monotonic()
                if left <= 0:
                    return False
                self.cond.wait(left)
            return True


def test_mapper_node_publishes_pose_and_map(rendezvous, keys):
    from services.sim.core import OdomNoiseConfig, SimCore, SimRunner

    node = MapperNode(ZenohOptions(listen=(rendezvous,)), keys, MapperNodeConfig(map_period=0.2))
    spin = threading.Thread(target=node.spin, daemon=True)
    spin.start()
    s = open_session(ZenohOptions(connect=(rendezvous,)))
    poses, maps = Inbox(), Inbox()
    subs = [Subscriber(s, keys.pose, PoseEstimate, poses, QoS.SENSOR),
            Subscriber(s, keys.map, OccupancyGrid, maps, QoS.COMMAND)]
    odom_pub = Publisher(s, keys.odom, Odometry, QoS.COMMAND)
    scan_pub = Publisher(s, keys.laser_scan, LaserScan, QoS.COMMAND)
    core = SimCore("open8x8", odom_noise=OdomNoiseConfig(velocity_error=0.02, heading_drift=math.radians(0.5)))
    runner = SimRunner(core)
    try:
        assert odom_pub.wait_matched(5.0) and scan_pub.wait_matched(5.0)
        time.sleep(0.3)
        s.put(keys.laser_scan, b"\x93not a scan")  # malformed: counted, dropped
        out = runner.reset(seed=1)
        truth = []
        for k in range(60):
            for _, msg in out:
                (odom_pub if isinstance(msg, Odometry) else scan_pub).put(msg)
                if isinstance(msg, LaserScan):
                    truth.append(core.ground_truth())
                    # one scan at a time; sensor streams are best effort (a ring of one, latest
                    # wins), so a scan with no pose after a second is announced again, as the sim does
                    for _ in range(10):
                        if poses.wait_count(len(truth), 1.0):
                            break
                        odom_pub.put(out[-2][1])
                        scan_pub.put(msg)
                    assert len(poses.items) == len(truth), f"no pose for scan {len(truth)}"
            out = runner.lockstep({"r0": (0.3, 0.2 if k > 20 else 0.0)})
        assert maps.wait_count(1, 5.0)
        est, gt = poses.items[-1], truth[-1]
        assert math.hypot(est.x - gt.x, est.y - gt.y) < 0.05
        assert est.cov.shape == (3, 3) and est.cov[0, 0] > 0
        grid = GridMap.from_message(maps.items[-1])
        assert (grid.data == OCCUPIED).sum() > 100
        # a late subscriber gets the latched map
        late = Inbox()
        subs.append(Subscriber(s, keys.map, OccupancyGrid, late, QoS.COMMAND, fetch_latest=True))
        assert late.wait_count(1, 5.0)
        deadline = time.monotonic() + 3.0
        while node.node.stats.get(keys.laser_scan).rejected < 1 and time.monotonic() < deadline:
            time.sleep(0.05)
        assert node.node.stats.get(keys.laser_scan).rejected == 1
    finally:
        core.close()
        for sub in subs:
            sub.close()
        odom_pub.close()
        scan_pub.close()
        s.close()
        node.close()
