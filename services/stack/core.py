"""The stack's pure logic: one navigation episode of the paper's Figure 1, in process and lockstep.

``NavStack`` joins the same cores the services run: the sim's :class:`SimRunner` (pybullet), the
planner's :class:`GlobalPlannerCore` and the controller's :class:`WaypointFollower`. The order of
events per episode is the order the distributed services follow in lockstep, so an in-process run
and a distributed run give the same outcomes for the same seeds:

1. reset the sim (seed, start) -> the first odometry and scan;
2. plan from the start to the goal (sim time 0) -> a Path; the controller takes it;
3. per scan: the follower answers with a Twist; the sim steps one control period with it;
4. when the follower reports blocked (a Replan with its pose and the laser hits near it), the planner
   marks the hits, plans again from the pose in the Replan, and the new Path is taken before the
   next scan is answered;
5. the episode ends when the follower reports "reached", the sim reports a collision, the planner
   finds no path, or the time limit (sim time) passes.

On a built map (``map_file``, a map_server YAML from ``agv map``) the planner plans on that map
instead of the world's raster. With ``localize`` the sim's odometry drifts (``odom_noise``, 2 % /
0.5 deg/s unless given) and the follower drives on the pose a localiser estimates from the scans
against the map (services/mapper/amcl.GlobalLocalizer, told each episode's start pose as an
operator would with ``--initial-pose``); its velocities stay the odometry's. A localiser that loses
its track (its scans stop agreeing with the map) stops the robot: the episode ends "lost". The
metrics (path length, clearance, collisions) always use the sim's true pose, and SPL's shortest
path stays the one on the world's own raster.

Every executed Twist says who decided it (``source``); the episode's tally of them gives its
``pid_share`` and ``override_share``. The distributed runner counts the same Twists off the bus.
"""

from __future__ import annotations

import math
import time
import uuid
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from common.grid import CostMap, GridMap
from common.messages import LaserScan, OccupancyGrid, Odometry, Path
from services.local_controller.core import CommandTally
from services.stack.metrics import Episode, EpisodeResult, plan_stage

DIRECT = "direct"
LOCALIZE_ODOM_NOISE = (0.02, 0.5)  # 2 % velocity error, 0.5 deg/s heading drift (issue 17's setting)


@dataclass
class Trace:
    """What a person wants to see of an episode: the driven path, the plans, the movers."""

    poses: list[tuple[float, float]] = field(default_factory=list)
    plans: list[np.ndarray] = field(default_factory=list)
    movers: list[list[tuple[float, float]]] = field(default_factory=list)


def path_message(goal_id: str, planner: str, status: str, points: np.ndarray, stamp: float, stage: str = "") -> Path:
    return Path(stamp=stamp, goal_id=goal_id, planner=planner, status=status,
                points=np.asarray(points, np.float32).reshape(-1, 2), stage=stage)


class DirectPlanner:
    """``--planner direct``: one waypoint at the goal, to judge a controller alone."""

    name = DIRECT

    def plan(self, start, goal, now: float = 0.0):
        from services.global_planner.core import PlanResult

        pts = np.asarray([goal], np.float32)
        return PlanResult("ok", DIRECT, pts, math.hypot(goal[0] - start[0], goal[1] - start[1]), 0.0, "")

    def add_obstacles(self, points, now: float) -> None:
        pass

    def clear_obstacles(self) -> None:
        pass

    def set_map(self, grid) -> None:
        pass


def make_stack_planner(algo: str, weights: str | None = None, margin: float | None = None):
    """A planner core by name; ``direct`` is the stack's own one-waypoint planner."""
    if algo == DIRECT:
        return DirectPlanner()
    from dataclasses import replace

    from services.global_planner.core import GlobalPlannerCore, PlannerConfig, make_planner

    cfg = PlannerConfig() if margin is None else replace(PlannerConfig(), margin=margin)
    return GlobalPlannerCore(make_planner(algo, weights, cfg), cfg)


class ShortestPaths:
    """Shortest collision-free path lengths on the inflated grid (robot radius + 5 cm), for SPL.

    The 8-connected distance field overestimates a straight run by up to 8%, so the length is the
    A* path after line-of-sight shortcutting (any-angle), capped by the field."""

    def __init__(self, grid: OccupancyGrid) -> None:
        from services.global_planner.core import AStarPlanner, PlannerConfig, PlanningContext

        cfg = PlannerConfig(margin=0.05, start_tolerance=0.0, goal_tolerance=0.0)
        self.ctx = PlanningContext.from_grid(GridMap.from_message(grid), cfg)
        self.astar = AStarPlanner(cfg)
        self.cost: CostMap = self.ctx.cm

    def __call__(self, start, goal) -> float:
        field_ = self.cost.distance_field(goal)
        r, c = self.cost.grid.world_to_cell(start[0], start[1])
        if not self.cost.grid.in_bounds(r, c):
            return math.inf
        d8 = float(field_[int(r), int(c)])
        if not math.isfinite(d8):
            return d8
        res = self.astar.plan(self.ctx, (float(start[0]), float(start[1])), (float(goal[0]), float(goal[1])))
        return min(d8, res.length) if res.status != "no_path" else d8


class NavStack:
    def __init__(self, world: str, planner: str = "sac", controller: str = "oddpg",
                 planner_weights: str | None = None, controller_weights: str | None = None,
                 robot: str = "r0", margin: float | None = None, map_file: str | None = None,
                 localize: bool = False, odom_noise: tuple[float, float] | None = None) -> None:
        from common.grid import load_map_server
        from services.local_controller.core import make_controller
        from services.local_controller.follower import WaypointFollower
        from services.sim.core import OdomNoiseConfig, SimCore, SimRunner

        self.robot = robot
        if localize and odom_noise is None:
            odom_noise = LOCALIZE_ODOM_NOISE
        noise = OdomNoiseConfig(odom_noise[0], math.radians(odom_noise[1])) if odom_noise else OdomNoiseConfig()
        self.core = SimCore(world, robots=(robot,), odom_noise=noise)
        self.sim = SimRunner(self.core)
        self.planner_name = planner
        self.planner = make_stack_planner(planner, planner_weights, margin)
        true_map = self.core.occupancy_grid()
        self.built_map = load_map_server(map_file) if map_file else None
        self.grid_msg = self.built_map.to_message() if self.built_map is not None else true_map
        self.planner.set_map(self.grid_msg)
        self.shortest = ShortestPaths(true_map)  # SPL's reference: the world's own raster
        self.localize = localize
        self.odom_noise = odom_noise or (0.0, 0.0)
        self.known_map = self.built_map if self.built_map is not None else GridMap.from_message(true_map)
        self.follower = WaypointFollower(make_controller(controller, controller_weights))
        self.tally = CommandTally()  # the current episode's executed commands by source
        self.stages: list[str] = []

    def close(self) -> None:
        self.core.close()

    def _latest(self, out) -> tuple[Odometry | None, LaserScan | None]:
        odom = scan = None
        for r, msg in out:
            if r != self.robot:
                continue
            if isinstance(msg, Odometry):
                odom = msg
            else:
                scan = msg
        return odom, scan

    def _plan(self, start, goal, now: float, goal_id: str) -> tuple[Path, float]:
        t0 = time.perf_counter()
        res = self.planner.plan((float(start[0]), float(start[1])), (float(goal[0]), float(goal[1])), now)
        ms = (time.perf_counter() - t0) * 1e3
        self.stages.append(plan_stage(res.status, res.stage))  # the episode's stage shares
        return path_message(goal_id, res.planner, res.status, res.points, now, res.stage), ms

    def run_episode(self, ep: Episode, time_limit: float, trace: Trace | None = None,
                    on_step: Callable[[Odometry], None] | None = None) -> EpisodeResult:
        goal_id = uuid.UUID(int=ep.seed & ((1 << 128) - 1)).hex[-8:]  # the low bits: the seed shows
        self.tally = CommandTally()
        self.stages: list[str] = []  # per plan: the planner stage that produced it
        odom, scan = self._latest(self.sim.reset(seed=ep.seed, start=ep.start, goal=ep.goal))
        assert odom is not None and scan is not None
        locate = self._localiser(ep) if self.localize else None
        truth = self._truth(odom)
        self.planner.clear_obstacles()  # as the planner node does when sim time goes back
        shortest = self.shortest(ep.start, ep.goal)
        path, plan_ms = self._plan(ep.start, ep.goal, 0.0, goal_id)
        plan_times = [plan_ms]
        replans = 0
        driven = 0.0
        radius = self.core.robot_cfg.radius
        min_clear = math.inf
        if trace is not None:
            trace.plans.append(np.asarray(path.points))
        if path.status == "no_path":
            return self._result("no_path", odom, driven, shortest, replans, min_clear, plan_times, ep)
        self.follower.set_path(path)
        outcome = "timeout"
        while odom.stamp < time_limit - 1e-9:
            pose = odom
            if locate is not None:
                pose = locate(odom, scan)
                if pose is None:
                    outcome = "lost"
                    break
            res = self.follower.step(scan, pose)
            st = res.status
            if st is not None and st.state == "reached":
                outcome = "reached"
                break
            if st is not None and st.state == "failed":
                outcome = "no_path"
                break
            new_path = None
            if res.replan is not None:
                replans += 1
                rp = res.replan
                self.planner.add_obstacles(rp.obstacles, rp.stamp)
                new_path, ms = self._plan((rp.x, rp.y), ep.goal, rp.stamp, goal_id)
                plan_times.append(ms)
                if trace is not None:
                    trace.plans.append(np.asarray(new_path.points))
            prev = truth
            self.tally.add(res.twist.source)  # executed from here on (a reached / failed step is not)
            odom2, scan2 = self._latest(self.sim.lockstep({self.robot: (res.twist.v, res.twist.w)}))
            odom, scan = odom2 or odom, scan2 or scan
            truth = self._truth(odom)
            driven += math.hypot(truth.x - prev.x, truth.y - prev.y)
            min_clear = min(min_clear, self._clearance(truth, scan, radius))
            if trace is not None:
                trace.poses.append((truth.x, truth.y))
                trace.movers.append([(m[0], m[1]) for m in self.mover_positions()])
            if on_step is not None:
                on_step(truth)
            if self.core.state(self.robot).collided:
                outcome = "collision"
                break
            if new_path is not None:
                if new_path.status == "no_path":
                    outcome = "no_path"
                    break
                self.follower.set_path(new_path)
        return self._result(outcome, odom, driven, shortest, replans, min_clear, plan_times, ep)

    def _truth(self, odom: Odometry) -> Odometry:
        """The sim's true pose: the odometry itself unless it drifts."""
        return self.core.ground_truth(self.robot) if self.core.odom_noise.enabled else odom

    def _localiser(self, ep: Episode) -> Callable[[Odometry, LaserScan], Odometry | None]:
        """A fresh localiser told the episode's start; per scan the odometry with the estimated pose
        in place of the dead-reckoned one, or None once the track is lost."""
        from services.mapper.amcl import GlobalLocalizer

        loc = GlobalLocalizer(self.known_map, seed=ep.seed & 0xFFFFFFFF,
                              initial=(float(ep.start[0]), float(ep.start[1]), float(ep.start[2])))

        def locate(odom: Odometry, scan: LaserScan) -> Odometry | None:
            ranges = np.asarray(scan.ranges, np.float64)
            angles = scan.angle_min + scan.angle_increment * np.arange(len(ranges))
            est = loc.update(odom.stamp, (odom.x, odom.y, odom.theta), ranges, angles, scan.range_min)
            if loc.searching:
                return None
            return Odometry(odom.stamp, est.x, est.y, est.theta, odom.v, odom.w)

        return locate

    def mover_positions(self) -> list[tuple[float, float]]:
        return [(float(x), float(y)) for x, y in self.core.mover_xy]

    def _clearance(self, odom: Odometry, scan: LaserScan, radius: float) -> float:
        from services.sim.world import clearance

        r = np.asarray(scan.ranges)
        r = r[np.isfinite(r)]
        laser = float(r.min()) - radius if r.size else math.inf
        return min(laser, clearance(self.core.world, odom.x, odom.y) - radius)

    def _result(self, outcome, odom, driven, shortest, replans, min_clear, plan_times, ep) -> EpisodeResult:
        t = self.tally
        return EpisodeResult(outcome=outcome, time=float(odom.stamp), path_length=driven, shortest_length=shortest,
                             replans=replans, min_clearance=min_clear,
                             plan_ms=float(np.mean(plan_times)) if plan_times else 0.0,
                             seed=ep.seed, start=tuple(ep.start), goal=tuple(ep.goal),  # type: ignore[arg-type]
                             commands=t.commands, pid_share=t.pid_share, override_share=t.override_share,
                             plan_stages=tuple(self.stages))
