"""The mapper node: laser_scan + odom in, the growing map (latched, ``{ns}/map``) and the corrected
pose (``{ns}/{robot}/pose``, a PoseEstimate) out.

A thin adapter around :class:`core.Mapper`:

- odometry (QoS.SENSOR) is kept as the latest message; each LaserScan is paired with the newest
  odometry not older than it (waited for briefly: the two arrive on different subscribers), the
  mapper's update runs on the scan subscriber's worker thread (never zenoh's), and one PoseEstimate
  goes out per scan;
- the map is published latched every ``map_period`` seconds of wall time from the main loop, when it
  changed, so a late subscriber (the planner) fetches the latest;
- time going back (a sim reset) starts a new map;
- odometry beyond +-1e4 m and scans outside common/bounds.py's limits are rejected on their key,
  as is a scan whose ranges and angles disagree; neither stops the node.
"""

from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass

import numpy as np

from common.bounds import check_odometry, check_scan, default_area
from common.keys import Keys
from common.messages import LaserScan, OccupancyGrid, Odometry, PoseEstimate
from common.node import Node
from common.transport import QoS, ZenohOptions
from services.mapper.core import Estimate, Mapper, MapperConfig
from services.mapper.graph import GraphConfig

# a long-running node keeps a few scans per pose-graph node (their submaps for loop matches), not
# every scan: a robot parked for an hour would otherwise keep 36,000 of them
NODE_MAPPER = MapperConfig(graph=GraphConfig(scans_per_node=4))


@dataclass(frozen=True)
class MapperNodeConfig:
    map_period: float = 1.0   # s (wall) between map publications
    odom_wait: float = 0.05   # s to wait for the odometry matching a scan
    mapper: MapperConfig = NODE_MAPPER


def pose_message(est: Estimate) -> PoseEstimate:
    return PoseEstimate(stamp=float(est.stamp), x=float(est.x), y=float(est.y), theta=float(est.theta),
                        cov=np.asarray(est.cov, np.float32).reshape(3, 3))


def scan_angles(scan: LaserScan) -> np.ndarray:
    n = len(scan.ranges)
    if not (math.isfinite(scan.angle_increment) and n > 0):
        raise ValueError(f"scan of {n} beams with angle_increment {scan.angle_increment}")
    return scan.angle_min + scan.angle_increment * np.arange(n)


class _ScanOdom:
    """Pairs each LaserScan with the newest odometry not older than it (waited for briefly: the two
    arrive on different subscribers); ``_on_pair`` runs on the scan subscriber's worker thread."""

    def _listen(self, node: Node, keys: Keys, odom_wait: float) -> None:
        self._odom_wait = odom_wait
        self._odom_cond = threading.Condition()
        self._odom: Odometry | None = None
        area = default_area()
        node.subscribe(keys.odom, Odometry, self._on_odom, QoS.SENSOR, check=lambda m: check_odometry(m, area))
        node.subscribe(keys.laser_scan, LaserScan, self._on_scan, QoS.SENSOR, check=check_scan)
        self._stats = node.stats

    def _on_odom(self, msg: Odometry, key: str) -> None:
        with self._odom_cond:
            self._odom = msg
            self._odom_cond.notify_all()

    def _odom_for(self, scan: LaserScan) -> Odometry | None:
        deadline = time.monotonic() + self._odom_wait
        with self._odom_cond:
            while self._odom is None or self._odom.stamp < scan.stamp - 1e-6:
                left = deadline - time.monotonic()
                if left <= 0:
                    break
                self._odom_cond.wait(left)
            return self._odom

    def _on_scan(self, scan: LaserScan, key: str) -> None:
        odom = self._odom_for(scan)
        if odom is None:
            return
        try:
            angles = scan_angles(scan)
        except ValueError as e:
            self._stats.rejected(key, e)
            return
        self._on_pair(scan, odom, angles)

    def _on_pair(self, scan: LaserScan, odom: Odometry, angles: np.ndarray) -> None:
        raise NotImplementedError


class MapperNode(_ScanOdom):
    def __init__(self, opts: ZenohOptions = ZenohOptions(), keys: Keys = Keys(),
                 cfg: MapperNodeConfig = MapperNodeConfig()) -> None:
        self.cfg = cfg
        self.mapper = Mapper(cfg.mapper)
        self.node = Node("mapper", opts, keys)
        self.log = self.node.log
        self._lock = threading.Lock()
        self._last_stamp = -math.inf
        self._map_scans = -1  # scans in the map last published
        self._last_map = 0.0
        self.scans = 0
        self.pose_pub = self.node.publisher(keys.pose, PoseEstimate, QoS.SENSOR)
        self.map_pub = self.node.latched(keys.map, OccupancyGrid)
        self._listen(self.node, keys, cfg.odom_wait)

    def _on_pair(self, scan: LaserScan, odom: Odometry, angles: np.ndarray) -> None:
        with self._lock:
            if scan.stamp < self._last_stamp - 1e-9:  # the sim was reset: a new map
                self.log.info("time went back (%.2f -> %.2f s): starting a new map", self._last_stamp, scan.stamp)
                self.mapper.reset()
                self._map_scans = -1
            self._last_stamp = scan.stamp
            est = self.mapper.update(scan.stamp, (odom.x, odom.y, odom.theta),
                                     np.asarray(scan.ranges, np.float64), angles, scan.range_min)
            self.scans += 1
        self.pose_pub.put(pose_message(est))

    def publish_map(self, force: bool = False) -> bool:
        with self._lock:
            if self.mapper.grid is None or (self.mapper.n_scans == self._map_scans and not force):
                return False
            grid = self.mapper.map()
            self._map_scans = self.mapper.n_scans
            stamp = self._last_stamp
        assert grid is not None
        self.map_pub.put(grid.to_message(stamp))
        return True

    def _step(self) -> None:
        now = time.monotonic()
        if now - self._last_map >= self.cfg.map_period:
            self._last_map = now
            self.publish_map()

    def spin(self) -> None:
        self.node.spin(self._step, period=0.05)

    def close(self) -> None:
        self.node.close()


class LocalizerNode(_ScanOdom):
    """``agv localize``: localisation on a known map (services/mapper/amcl.GlobalLocalizer).

    It serves the map file on ``{ns}/map`` (latched, as map_server does; ``publish_map=False`` when
    another node serves it) and publishes one PoseEstimate per scan on ``{ns}/{robot}/pose``: from
    the initial pose when one is given (the scan-to-map tracker), else from a uniform spread over the
    map (the particle filter until it converges). While it searches (at start without an initial
    pose, or after a lost track) the covariance is the particle cloud's, and a consumer's bound on
    it (the controller's ``--pose-cov-max``) tells a lost robot. Time going back (a sim reset)
    starts it again, from the initial pose when there is one."""

    def __init__(self, grid, opts: ZenohOptions = ZenohOptions(), keys: Keys = Keys(),
                 initial: tuple[float, float, float] | None = None, publish_map: bool = True,
                 odom_wait: float = 0.05, seed: int = 0) -> None:
        from services.mapper.amcl import GlobalLocalizer

        self.grid = grid
        self.initial = initial
        self._make = lambda: GlobalLocalizer(grid, seed=seed, initial=initial)
        self.localizer = self._make()
        self.node = Node("localizer", opts, keys)
        self.log = self.node.log
        self._lock = threading.Lock()
        self._last_stamp = -math.inf
        self.scans = 0
        self.pose_pub = self.node.publisher(keys.pose, PoseEstimate, QoS.SENSOR)
        if publish_map:
            self.node.latched(keys.map, OccupancyGrid).put(grid.to_message(0.0))
        self._listen(self.node, keys, odom_wait)

    def _on_pair(self, scan: LaserScan, odom: Odometry, angles: np.ndarray) -> None:
        with self._lock:
            if scan.stamp < self._last_stamp - 1e-9:
                self.log.info("time went back (%.2f -> %.2f s): localising again", self._last_stamp, scan.stamp)
                self.localizer = self._make()
            self._last_stamp = scan.stamp
            searching = self.localizer.searching
            est = self.localizer.update(scan.stamp, (odom.x, odom.y, odom.theta),
                                        np.asarray(scan.ranges, np.float64), angles, scan.range_min)
            self.scans += 1
            if searching != self.localizer.searching:
                self.log.info("%s at (%.2f, %.2f, %.0f deg)", "lost the track" if self.localizer.searching
                              else "localised", est.x, est.y, math.degrees(est.theta))
        self.pose_pub.put(pose_message(est))

    def spin(self) -> None:
        self.node.spin(None, period=0.05)

    def close(self) -> None:
        self.node.close()
