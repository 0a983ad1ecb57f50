"""The controller node: laser_scan + odom + waypoints in, cmd_vel (+ nav_status, replan) out.

A thin adapter around :class:`follower.WaypointFollower`:

- every LaserScan (QoS.SENSOR) is answered by one Twist whose ``seq`` echoes the scan's, so the sim
  can run in lockstep; a scan re-announced with the same seq gets the same answer again (no second
  controller step);
- the Odometry used for a scan is the newest one not older than the scan (waited for briefly, since
  the two arrive on different keys); it is pulled by the scan's own thread (:class:`LatestOdometry`);
- no scan for ``scan_timeout`` (0.5 s) -> a zero command (seq -1), repeated while the silence lasts;
- waypoints (Path) replace the current path; NavStatus and Replan are published as the core emits them;
- ``pose_source="pose"`` (``agv up --localize``): the follower drives on the odometry mapped through a
  localiser's newest PoseEstimate (common/pose_correction.py: tf's map -> odom), not on the
  drifting odometry; before the first estimate it holds still, and a lost localisation (no estimate
  for 1 s, or a position std over 0.25 m) stops the robot and fails the goal, saying why in NavStatus.

Defence in depth (common/bounds.py): odometry, paths and the sim's collision reports whose
coordinates lie beyond +-1e4 m (the controller has no map), odometry with absurd speeds, a path over
100,000 points, and scans with an absurd stamp, beam count (over 100,000), angles or ranges (over
1e4 m) are counted as rejected on their key and dropped before the follower sees them (a dropped
scan is not answered).
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import zenoh

from common import codec
from common.bounds import (
    check_odometry,
    check_path,
    check_pose_estimate,
    check_replan,
    check_scan,
    default_area,
)
from common.keys import Keys
from common.messages import LaserScan, NavStatus, Odometry, Path, PoseEstimate, Replan, Twist
from common.node import Node
from common.pose_correction import POSE_SOURCES, PoseCorrection
from common.transport import QoS, ZenohOptions
from services.local_controller.core import Controller
from services.local_controller.follower import FollowerConfig, WaypointFollower


class LatestOdometry:
    """The odometry stream, pulled by whoever needs the newest pose (the scan handler, the watchdog).

    Odometry and its scan arrive together; with a subscriber worker of its own, a second Python
    thread woke on every scan and held the GIL for the decode while the scan waited, and on a busy
    machine that thread was often descheduled holding it: scan -> cmd_vel p50 went from 0.7-1.2 ms
    to 3.8-4.0 ms (the same minutes, load ~10 on 2 cores) with the odometry sent on every scan
    rather than once. Zenoh keeps the newest sample in a ring of one (latest wins, as the transport's
    SENSOR subscribers do) and its threads never take the GIL; the caller decodes and checks it, with
    the node's counters as Node.subscribe's check would count them."""

    def __init__(self, node: Node, key: str, check: Callable[[Odometry], None]) -> None:
        self._node, self._key, self._check = node, key, check
        self._lock = threading.Lock()
        self._sub = node.session.declare_subscriber(key, zenoh.handlers.RingChannel(1))

    def poll(self) -> Odometry | None:
        """The odometry that arrived since the last poll (None if none, or it was rejected)."""
        with self._lock:
            try:
                sample = self._sub.handler.try_recv()
            except zenoh.ZError:  # undeclared: closing
                return None
            if sample is None:
                return None
            stats = self._node.stats
            stats.received(self._key)
            try:
                msg = codec.decode(sample.payload.to_bytes(), Odometry)
                self._check(msg)
            except codec.DecodeError as e:  # BoundsError is one: counted with the decode errors, dropped
                stats.rejected(self._key, e)
                return None
            return msg

    def close(self) -> None:
        try:
            self._sub.undeclare()
        except Exception:  # the session is closed already
            pass


@dataclass(frozen=True)
class ControllerNodeConfig:
    scan_timeout: float = 0.5     # s without a scan -> zero command
    odom_wait: float = 0.05       # s to wait for the odometry matching a scan
    # lockstep: a scan that arrives while there is nothing to drive (no path yet, waiting for a
    # replan, goal reached or failed) is held, unanswered, until a path arrives, so the sim's clock
    # waits for the planner and a distributed run is as deterministic as an in-process one
    lockstep: bool = False
    hold_timeout: float = 5.0     # lockstep: wall s a scan may be held waiting for a path
    follower: FollowerConfig = FollowerConfig()
    pose_source: str = "odom"     # or "pose": a localiser's {ns}/{robot}/pose

    def __post_init__(self) -> None:
        if self.pose_source not in POSE_SOURCES:
            raise ValueError(f"--pose-source must be {' or '.join(POSE_SOURCES)}, not {self.pose_source!r}")


class ControllerNode:
    def __init__(self, controller: Controller, opts: ZenohOptions = ZenohOptions(), keys: Keys = Keys(),
                 cfg: ControllerNodeConfig = ControllerNodeConfig()) -> None:
        self.cfg = cfg
        self.follower = WaypointFollower(controller, cfg.follower)
        self.node = Node("local_controller", opts, keys)
        self.log = self.node.log
        self._lock = threading.RLock()
        self._path_stamp = -1.0
        self._odom: Odometry | None = None
        self._last_scan_wall = time.monotonic()
        self._last_seq: int | None = None
        self._last_twist: Twist | None = None
        self._stopped_for_silence = False
        self.decisions = 0
        # in lockstep a lost Twist stalls the sim until it re-announces the scan: never drop one
        self.cmd = self.node.publisher(keys.cmd_vel, Twist, QoS.EXPERIENCE if cfg.lockstep else QoS.COMMAND)
        self.status = self.node.publisher(keys.nav_status, NavStatus, QoS.COMMAND)
        self.replan = self.node.publisher(keys.replan, Replan, QoS.COMMAND)
        area = default_area()  # no map here: the +-1e4 m square
        self._odom_in = LatestOdometry(self.node, keys.odom, lambda m: check_odometry(m, area))
        self._held: LaserScan | None = None
        self._held_since = time.monotonic()
        # the latest plan is latched: a restarted controller fetches it and resumes the goal
        self.node.subscribe(keys.waypoints, Path, self._on_path, QoS.COMMAND, fetch_latest=True,
                            check=lambda m: check_path(m, area))
        self.node.subscribe(keys.replan, Replan, self._on_replan, QoS.COMMAND, check=lambda m: check_replan(m, area))
        self.node.subscribe(keys.laser_scan, LaserScan, self._on_scan, QoS.SENSOR, check=check_scan)
        self._correction = PoseCorrection() if cfg.pose_source == "pose" else None
        self._pose_lock = threading.Lock()
        if self._correction is not None:
            self.node.subscribe(keys.pose, PoseEstimate, self._on_pose_estimate, QoS.SENSOR,
                                check=lambda m: check_pose_estimate(m, area))

    # ---- handlers (subscriber worker threads, never zenoh's) ---------------------------------
    def _on_odom(self, msg: Odometry, key: str) -> None:
        self._odom = msg  # in-process callers (bench/controller_path.py) hand odometry in directly

    def _on_pose_estimate(self, msg: PoseEstimate, key: str) -> None:
        with self._pose_lock:
            self._correction.on_pose(msg)  # type: ignore[union-attr]

    def _localised(self, odom: Odometry) -> tuple[Odometry | None, str | None]:
        """(the pose to drive on, why the localisation is lost): the odometry itself without a
        localiser; (None, None) before its first estimate."""
        if self._correction is None:
            return odom, None
        with self._pose_lock:
            self._correction.on_odom(odom)
            pose = self._correction.apply(odom)
            lost = self._correction.lost() if pose is not None else None
        return pose, lost

    def _newest_odom(self) -> Odometry | None:
        msg = self._odom_in.poll()
        if msg is not None:
            self._odom = msg
        return self._odom

    def _on_path(self, msg: Path, key: str) -> None:
        with self._lock:
            if msg.goal_id == self.follower.goal_id and msg.stamp < self._path_stamp:
                return  # an older plan of this goal (the latched copy fetched after a newer one)
            self._path_stamp = msg.stamp
            self.follower.set_path(msg)
            held, self._held = self._held, None
            self.log.info("path %s: %d waypoints (%s)", msg.goal_id, len(msg.points), msg.status)
            if held is not None:
                self._handle_scan(held)

    def _on_replan(self, msg: Replan, key: str) -> None:
        """The sim reports a collision as a Replan with reason "collision": the goal has failed."""
        if msg.reason != "collision":
            return  # our own blocked reports
        with self._lock:
            self.follower.fail(f"collision at ({msg.x:.2f}, {msg.y:.2f})")
        self.log.warning("collision reported by the sim at (%.2f, %.2f)", msg.x, msg.y)

    def _odom_for(self, scan: LaserScan) -> Odometry | None:
        # lockstep: the sim waits for us, so wait as long as it takes the odometry to arrive
        deadline = time.monotonic() + (2.0 if self.cfg.lockstep else self.cfg.odom_wait)
        def stale(o: Odometry | None) -> bool:
            if o is None:
                return True
            if self.cfg.lockstep:  # the sim sends both at each scan's stamp; after a reset time goes back
                return abs(o.stamp - scan.stamp) > 1e-6
            return o.stamp < scan.stamp - 1e-6

        odom = self._newest_odom()
        while stale(odom) and time.monotonic() < deadline:
            time.sleep(0.0002)  # sent with the scan, it is rarely late: a short poll, no second thread
            odom = self._newest_odom()
        return odom

    def _on_scan(self, scan: LaserScan, key: str) -> None:
        # one scan at a time: a held scan may be answered from the path subscriber's thread
        with self._lock:
            self._handle_scan(scan)

    def _handle_scan(self, scan: LaserScan) -> None:
        self._last_scan_wall = time.monotonic()
        self._stopped_for_silence = False
        if scan.seq == self._last_seq and self._last_twist is not None:
            self.cmd.put(self._last_twist)  # a re-announced scan: same answer, no second step
            return
        if self.cfg.lockstep:
            with self._lock:
                idle = self.follower.state != "driving"
                if idle:
                    if self._held is None or self._held.seq != scan.seq:
                        self._held_since = time.monotonic()
                    self._held = scan
            if idle:
                if self.follower.state in ("reached", "failed"):
                    self._publish_status(scan)
                return
        odom = self._odom_for(scan)
        lost = None
        if odom is not None:
            odom, lost = self._localised(odom)
        if odom is None:  # no pose yet: hold still, but answer so lockstep goes on
            tw = Twist(stamp=scan.stamp, v=0.0, w=0.0, seq=scan.seq)
            self.cmd.put(tw)
            return
        if lost is not None:
            self._stop_lost(scan, odom, lost)
            return
        with self._lock:
            try:
                res = self.follower.step(scan, odom)
            except ValueError as e:  # e.g. a scan of the wrong size: count, answer with a stop
                self.node.stats.rejected(self.node.keys.laser_scan, e)
                res = None
        tw = res.twist if res else Twist(stamp=scan.stamp, v=0.0, w=0.0, seq=scan.seq)
        self.cmd.put(tw)
        self._last_seq, self._last_twist = scan.seq, tw
        self.decisions += 1
        if res and res.status is not None:
            self.status.put(res.status)
        if res and res.replan is not None:
            self.replan.put(res.replan)
            self.log.info("blocked at (%.2f, %.2f): replan requested", res.replan.x, res.replan.y)

    def _stop_lost(self, scan: LaserScan, pose: Odometry, why: str) -> None:
        """A lost localisation: stop, and fail the goal being driven (once), saying why."""
        self.cmd.put(Twist(stamp=scan.stamp, v=0.0, w=0.0, seq=scan.seq))
        st = None
        with self._lock:
            driving = self.follower.state == "driving"
            if driving:
                self.follower.fail(f"localisation lost: {why}")
                st = self.follower.status_now(scan.stamp, pose)
        if driving:
            self.log.warning("localisation lost (%s): stopped", why)
            if st is not None:
                self.status.put(st)

    def _publish_status(self, scan: LaserScan) -> None:
        """While holding in lockstep, NavStatus still goes out (once per state change)."""
        odom = self._newest_odom()
        if odom is not None and self._correction is not None:
            odom = self._localised(odom)[0]
        if odom is None:
            return
        with self._lock:
            st = self.follower.status_now(scan.stamp, odom)
        if st is not None:
            self.status.put(st)

    # ---- loop ---------------------------------------------------------------------------------
    def _release_stale_hold(self) -> None:
        """Lockstep: a scan held for a path that does not come (planner down, lost message) is
        answered with a stop after ``hold_timeout`` s, so sim time goes on and the goal can time out."""
        with self._lock:
            held = self._held
            if held is None or time.monotonic() - self._held_since < self.cfg.hold_timeout:
                return
            self._held = None
        self.log.warning("no path for %.0f s: answering the held scan with a stop", self.cfg.hold_timeout)
        self.cmd.put(Twist(stamp=held.stamp, v=0.0, w=0.0, seq=held.seq))

    def _watchdog(self) -> None:
        self._newest_odom()  # between scans too: odometry is counted (and rejected) as it comes
        if self.cfg.lockstep:
            self._release_stale_hold()
        if time.monotonic() - self._last_scan_wall > self.cfg.scan_timeout:
            if not self._stopped_for_silence:
                self.log.warning("no laser scan for %.1f s: stopping", self.cfg.scan_timeout)
            self._stopped_for_silence = True
            stamp = self._odom.stamp if self._odom else 0.0
            self.cmd.put(Twist(stamp=stamp, v=0.0, w=0.0, seq=-1))

    def spin(self) -> None:
        self.node.spin(self._watchdog, period=0.1)

    def close(self) -> None:
        self._odom_in.close()
        self.node.close()
