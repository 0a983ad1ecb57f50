"""The planner service: a thin adapter between zenoh and :class:`GlobalPlannerCore`.

Subscribes ``{ns}/map`` (fetching the latched map on start), ``goal``, ``odom`` and ``replan``;
publishes ``waypoints`` (Path, latched so a late controller can fetch the latest plan) and
``nav_status`` ("planning" when it starts a plan, "failed" when there is no path).

Handlers only record what arrived; the planning itself runs in the node's own loop, never on a
subscriber thread. A replan marks the reported obstacles in the cost map for ``obstacle_ttl``
seconds of simulation time (the stamps of odom / replan) and plans again from the current pose.

Defence in depth (common/bounds.py): a map with an absurd resolution, size or placement, and a goal,
odometry or replan whose coordinates lie off the working map (or beyond +-1e4 m before there is
one), or a replan with more than 10,000 obstacle points, is counted as rejected on its key and
dropped; it never reaches the core (a goal off the map is answered with NavStatus "failed", so the
sender learns why, but it does not replace the current goal). A new map that puts the robot's last known pose in an obstacle
or off the map does not replace a working map: it is logged and held until the sim's clock goes
back (a reset, as when the sim restarts in another world) with the robot's pose free in it; a newer
map replaces a held one. Exceptions in a loop step are counted and logged, and the loop goes on.

Map publisher identity: the planner takes maps from one publisher, the first whose map it uses (its
zenoh id, as the transport gives it: the sim's latched publisher sets it on each put, and a fetched
map carries its replier's id). A map from another publisher, or from one that gives no id once a
publisher is known, is counted as rejected on the map key, logged, and dropped, unless it is the
same map (a restarted sim: its new id is then followed). The id is what the sender says: it keeps a
second map source out by mistake or by a forged put that does not copy it; the router's roles
(deploy/zenoh/router-roles.json5: only the sim may put a map) are what keep it out for sure.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass

import numpy as np

from common.bounds import (
    Area,
    BoundsError,
    check_goal,
    check_grid,
    check_odometry,
    check_pose_estimate,
    check_replan,
    default_area,
    pose_blocked,
)
from common.grid import GridMap
from common.keys import Keys
from common.messages import Goal, NavStatus, OccupancyGrid, Odometry, Path, PoseEstimate, Replan
from common.node import Node
from common.pose_correction import POSE_SOURCES, PoseCorrection
from common.transport import QoS, ZenohOptions
from services.global_planner.core import GlobalPlannerCore, PlanResult


@dataclass
class _Request:
    goal: Goal
    start: tuple[float, float] | None  # None: the current odometry pose
    stamp: float


class MapSourceError(BoundsError):
    """A map from another publisher than the one the planner follows."""


def _same_map(a: OccupancyGrid, b: OccupancyGrid) -> bool:
    return (a.width, a.height, a.resolution, a.origin_x, a.origin_y) == (b.width, b.height, b.resolution, b.origin_x,
                                                                        b.origin_y) and np.array_equal(a.data, b.data)


class PlannerNode:
    def __init__(self, core: GlobalPlannerCore, opts: ZenohOptions = ZenohOptions(), keys: Keys = Keys(),
                 node_id: str | None = None, pose_source: str = "odom") -> None:
        if pose_source not in POSE_SOURCES:
            raise ValueError(f"--pose-source must be {' or '.join(POSE_SOURCES)}, not {pose_source!r}")
        self.core = core
        self.keys = keys
        self.node = Node("global_planner", opts, keys, node_id)
        self.log = self.node.log
        self._lock = threading.Lock()
        self._wake = threading.Event()
        self._pose: Odometry | None = None
        self._goal: Goal | None = None
        self._pending: _Request | None = None
        self._new_map: tuple[OccupancyGrid, str | None] | None = None
        self._map_source: str | None = None  # the zenoh id of the map publisher the planner follows
        self._map_msg: OccupancyGrid | None = None  # the last map taken from it
        self.maps_foreign = 0
        self._new_obstacles: list[tuple[np.ndarray, float]] = []  # core state changes only in step()
        self._time_reset = False
        self._refused: tuple[Goal, str] | None = None  # the newest goal refused by the bounds check
        self._area: Area = default_area()  # where coordinates may lie: the working map's area
        self._held: tuple[GridMap, Area] | None = None  # a map that contradicts the robot's pose
        self.maps_held = 0
        self.plans = 0
        self.path_pub = self.node.latched(keys.waypoints, Path)
        self.status_pub = self.node.publisher(keys.nav_status, NavStatus)
        self.node.subscribe(keys.map, OccupancyGrid, self._on_map, fetch_latest=True, check=check_grid,
                            with_source=True)
        # on a localiser's pose (agv up --localize): the odometry mapped through the newest estimate
        self._correction = PoseCorrection() if pose_source == "pose" else None
        if self._correction is not None:
            self.node.subscribe(keys.pose, PoseEstimate, self._on_pose_estimate, qos=QoS.SENSOR,
                                check=lambda m: check_pose_estimate(m, self._odom_area()))
        self.node.subscribe(keys.odom, Odometry, self._on_odom, qos=QoS.SENSOR,
                            check=lambda m: check_odometry(m, self._odom_area()))
        self.node.subscribe(keys.goal, Goal, self._on_goal, check=self._check_goal)
        self.node.subscribe(keys.replan, Replan, self._on_replan, check=lambda m: check_replan(m, self._area))

    def _check_goal(self, msg: Goal) -> None:
        try:
            check_goal(msg, self._area)
        except BoundsError as e:  # counted and dropped by the Node; the loop tells the sender why
            with self._lock:
                self._refused = (msg, str(e))  # the newest only: a flood gets at most one answer a step
            self._wake.set()
            raise

    def _odom_area(self) -> Area:
        """The working map's area, grown to cover a held map: the pose that confirms it lies there."""
        a, held = self._area, self._held
        if held is None:
            return a
        h = held[1]
        return Area(min(a.xmin, h.xmin), min(a.ymin, h.ymin), max(a.xmax, h.xmax), max(a.ymax, h.ymax))

    # --- handlers (subscriber threads): record and wake the loop ---------------------------
    def _on_map(self, msg: OccupancyGrid, key: str, source: str | None = None) -> None:
        with self._lock:
            self._new_map = (msg, source)
        self._wake.set()

    def _on_odom(self, msg: Odometry, key: str) -> None:
        with self._lock:
            if self._pose is not None and msg.stamp < self._pose.stamp - 1e-6:
                self._time_reset = True  # the sim was reset: reported obstacles belong to the old run
            if self._correction is not None:
                self._correction.on_odom(msg)
                msg = self._correction.apply(msg)  # None until the first estimate: plans wait
            self._pose = msg

    def _on_pose_estimate(self, msg: PoseEstimate, key: str) -> None:
        with self._lock:
            self._correction.on_pose(msg)  # type: ignore[union-attr]

    def _on_goal(self, msg: Goal, key: str) -> None:
        with self._lock:
            self._goal = msg
            self._pending = _Request(msg, None, msg.stamp)
        self._wake.set()

    def _on_replan(self, msg: Replan, key: str) -> None:
        with self._lock:
            goal = self._goal
            if goal is None or (msg.goal_id and msg.goal_id != goal.goal_id):
                self.log.info("replan for goal %r ignored (current goal %r)", msg.goal_id,
                              goal.goal_id if goal else None)
                return
            if msg.reason == "collision":  # the sim stopped the robot until a reset: nothing to plan
                self.log.info("collision reported at (%.2f, %.2f)", msg.x, msg.y)
                return
            self._new_obstacles.append((np.asarray(msg.obstacles, np.float64), msg.stamp))
            # plan from where the controller was blocked (its pose when it sent the Replan), not the
            # newest odometry: in lockstep the two may differ by a step, and a replan must not depend
            # on which message arrived first
            self._pending = _Request(goal, (msg.x, msg.y), msg.stamp)
        self.log.info("replan (%s): %d obstacle points marked", msg.reason, len(msg.obstacles))
        self._wake.set()

    # --- the loop ----------------------------------------------------------------------------
    def step(self) -> None:
        with self._lock:
            new_map, self._new_map = self._new_map, None
            new_obstacles, self._new_obstacles = self._new_obstacles, []
            time_reset, self._time_reset = self._time_reset, False
            refused, self._refused = self._refused, None
        if refused is not None:
            goal, why = refused
            self.status_pub.put(NavStatus(stamp=goal.stamp, goal_id=goal.goal_id, state="failed", waypoint_index=0,
                                          n_waypoints=0, distance_to_goal=0.0, detail=why))
        if time_reset:
            self.core.clear_obstacles()
        if new_map is not None and self._from_map_source(*new_map):
            self._take_map(new_map[0])
        if time_reset and self._held is not None:
            self._adopt_held()
        for pts, stamp in new_obstacles:
            self.core.add_obstacles(pts, stamp)
        with self._lock:
            req, pose = self._pending, self._pose
            if req is None or self.core.grid is None or (req.start is None and pose is None):
                return  # wait for the map / the first odometry
            self._pending = None
        start = req.start if req.start is not None else (pose.x, pose.y)
        # a replan plans at the time of its report; a goal at the newest sim time known
        now = req.stamp if req.start is not None else max(req.stamp, pose.stamp if pose is not None else req.stamp)
        self._status(req.goal, "planning", 0, "")
        res = self.core.plan(start, (req.goal.x, req.goal.y), now)
        self.plans += 1
        self._publish(req.goal, res, now)

    def _from_map_source(self, msg: OccupancyGrid, source: str | None) -> bool:
        """Whether a map comes from the publisher the planner follows (it follows the first one)."""
        known, last = self._map_source, self._map_msg
        if known is None or source == known:
            if known is None and source is not None:
                self.log.info("map publisher %s", source)
            self._map_source = source if source is not None else known
            return True
        if last is not None and _same_map(msg, last):
            self.log.info("map publisher %s now (the same map as %s's)", source, known)
            self._map_source = source if source is not None else known
            return True
        self.maps_foreign += 1
        self.node.stats.rejected(self.keys.map, MapSourceError(
            f"map {msg.width}x{msg.height} at {msg.resolution:g} m from publisher {source or '(no id)'} dropped: "
            f"the planner takes maps from {known} ({self.maps_foreign} dropped)"))
        return False

    def _take_map(self, msg: OccupancyGrid) -> None:
        try:
            area = check_grid(msg)
            grid = GridMap.from_message(msg)
        except ValueError as e:  # BoundsError (checked on receipt too) or a shape mismatch
            self.node.stats.rejected(self.keys.map, e)
            return
        pose = self._pose
        if self.core.grid is not None and pose is not None and pose_blocked(grid.data, grid.resolution, grid.origin,
                                                                            pose.x, pose.y):
            # a working map and the robot's own pose agree; this one does not: keep the working one
            self._held = (grid, area)
            self.maps_held += 1
            self.log.warning("map %dx%d at %.3f m puts the robot's pose (%.2f, %.2f) in an obstacle or off the map: "
                             "held, the working map stays until a sim reset shows the robot free in it",
                             msg.width, msg.height, msg.resolution, pose.x, pose.y)
            return
        self._held = None
        self._map_msg = msg
        self._use_map(grid, area)

    def _adopt_held(self) -> None:
        assert self._held is not None
        grid, area = self._held
        pose = self._pose
        if pose is not None and not pose_blocked(grid.data, grid.resolution, grid.origin, pose.x, pose.y):
            self._held = None
            self.log.warning("the sim was reset and the robot's pose (%.2f, %.2f) is free in the held map: using it",
                             pose.x, pose.y)
            self._use_map(grid, area)

    def _use_map(self, grid: GridMap, area: Area) -> None:
        self.core.set_map(grid)
        self._area = area
        self.log.info("map %dx%d at %.3f m", grid.width, grid.height, grid.resolution)

    def _publish(self, goal: Goal, res: PlanResult, stamp: float) -> None:
        self.path_pub.put(Path(stamp=float(stamp), goal_id=goal.goal_id, planner=res.planner, status=res.status,
                               points=np.asarray(res.points, np.float32).reshape(-1, 2), stage=res.stage))
        self.log.info("goal %s: %s (%s), %d points, %.2f m, %.1f ms %s", goal.goal_id, res.status, res.stage or "-",
                      len(res.points), res.length, res.plan_ms, res.detail)
        if res.status == "no_path":
            self._status(goal, "failed", 0, res.detail or "no path")

    def _status(self, goal: Goal, state: str, n: int, detail: str) -> None:
        pose = self._pose
        dist = float(np.hypot(goal.x - pose.x, goal.y - pose.y)) if pose is not None else 0.0
        self.status_pub.put(NavStatus(stamp=pose.stamp if pose else goal.stamp, goal_id=goal.goal_id, state=state,
                                      waypoint_index=0, n_waypoints=n, distance_to_goal=dist, detail=detail))

    def _wait_and_step(self) -> None:
        self._wake.wait(0.05)
        self._wake.clear()
        self.step()

    def spin(self) -> None:
        # Node.spin guards each step (an exception is counted, logged, and the loop goes on), beats
        # the supervisor's heartbeat and logs the counters; the wait for work is inside the step
        self.node.spin(self._wait_and_step, period=0.0)

    def close(self) -> None:
        self.node.close()
