"""`agv localize`'s node over real zenoh on loopback: the map file served latched on {ns}/map,
one PoseEstimate per scan that follows the true pose while the odometry drifts."""

from __future__ import annotations

import math
import threading
import time

import numpy as np

from common.grid import GridMap
from common.messages import LaserScan, OccupancyGrid, Odometry, PoseEstimate
from common.transport import Publisher, QoS, Subscriber, ZenohOptions, open_session
from services.mapper.node import LocalizerNode
from tests.node.test_mapper_node import Inbox


def test_localizer_node_serves_the_map_and_tracks_the_true_pose(rendezvous, keys):
    from services.sim.core import OdomNoiseConfig, SimCore, SimRunner

    core = SimCore("arena", odom_noise=OdomNoiseConfig(velocity_error=0.04, heading_drift=math.radians(2.0)))
    g = core.grid
    grid = GridMap(np.asarray(g.data), g.resolution, (g.origin_x, g.origin_y))
    node = LocalizerNode(grid, ZenohOptions(listen=(rendezvous,)), keys, initial=core.world.start)
    threading.Thread(target=node.spin, daemon=True).start()
    s = open_session(ZenohOptions(connect=(rendezvous,)))
    poses, maps = Inbox(), Inbox()
    subs = [Subscriber(s, keys.pose, PoseEstimate, poses, QoS.SENSOR),
            Subscriber(s, keys.map, OccupancyGrid, maps, QoS.COMMAND, fetch_latest=True)]
    odom_pub = Publisher(s, keys.odom, Odometry, QoS.COMMAND)
    scan_pub = Publisher(s, keys.laser_scan, LaserScan, QoS.COMMAND)
    runner = SimRunner(core)
    try:
        assert maps.wait_count(1, 5.0)
        served = GridMap.from_message(maps.items[0])
        assert np.array_equal(served.data, grid.data) and served.origin == grid.origin
        assert odom_pub.wait_matched(5.0) and scan_pub.wait_matched(5.0)
        s.put(keys.odom, b"\x93not odometry")  # malformed: counted, dropped
        # odometry is latest-wins (a ring of one): let it be read before good odometry follows it
        end = time.monotonic() + 10
        while node.node.stats.get(keys.odom).rejected < 1 and time.monotonic() < end:
            time.sleep(0.01)
        out = runner.reset(seed=1)
        truth = []
        for _ in range(80):
            odom = next(m for _, m in out if isinstance(m, Odometry))
            scan = next(m for _, m in out if isinstance(m, LaserScan))
            truth.append(core.ground_truth())
            for _ in range(10):  # best-effort sensors: a scan with no answer is sent again
                odom_pub.put(odom)
                scan_pub.put(scan)
                if poses.wait_count(len(truth), 1.0):
                    break
            assert len(poses.items) >= len(truth), f"no pose for scan {len(truth)}"
            front = np.nan_to_num(np.asarray(scan.ranges), nan=10.0, posinf=10.0)[90:270]
            out = runner.lockstep({"r0": (0.3, 0.0) if front.min() > 0.8 else (0.0, 0.6)})
        est, gt = poses.items[-1], truth[-1]
        err, drift = math.hypot(est.x - gt.x, est.y - gt.y), math.hypot(odom.x - gt.x, odom.y - gt.y)
        print(f"localised {err:.3f} m off, odometry {drift:.3f} m")
        assert err < 0.05 and err < drift  # it corrects the odometry's drift
        assert est.cov.shape == (3, 3) and 0 < est.cov[0, 0] < 0.01
        assert node.node.stats.get(keys.odom).rejected == 1
    finally:
        for sub in subs:
            sub.close()
        s.close()
        node.close()
        core.close()
