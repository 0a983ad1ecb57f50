"""`agv map`'s loop: frontier exploration in an in-process lockstep sim, mapping as it goes.

It composes the services' own cores, as ``NavStack`` does: the sim's :class:`SimRunner` (with its
odometry noise and lidar noise on), the mapper's :class:`Mapper` (log-odds grid + scan matching),
the planner's :class:`GlobalPlannerCore` (astar on the partial map, unknown cells blocked) and the
controller's :class:`WaypointFollower` (pid by default), which drives on the mapper's corrected pose,
not the odometry. Per scan:

1. the mapper matches the scan, corrects the pose and adds the scan to the map;
2. at the start the explorer turns once in place (the lidar sees 180 degrees); with no goal (at the
   start, after reaching one, after a failure) it picks the nearest reachable frontier cluster
   (services/mapper/frontier.py) and plans to it on the current map; at a goal it turns to face
   the goal's frontier, then picks the next;
3. every ``replan_period`` s the plan is made again on the grown map, and the goal dropped when its
   frontier is gone (the area behind it is known now);
4. it ends when no reachable frontier is left, at the time limit, or on a collision.

The sim's ground truth is read only for the trace and the scores, never by the loop.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from common.grid import GridMap
from common.messages import LaserScan, Odometry, Path
from services.mapper.core import Mapper, MapperConfig
from services.mapper.frontier import FrontierConfig, frontier_mask, frontiers
from services.mapper.quality import MapScores, score_map


@dataclass(frozen=True)
class ExploreConfig:
    max_time: float = 900.0         # s of sim time
    replan_period: float = 2.0      # s of sim time between plans on the grown map
    goal_timeout: float = 60.0      # s on one goal before it is given up
    spin_speed: float = 0.8         # rad/s of the look-around turn (at the start) and of facing a frontier
    face_tolerance: float = 0.25    # rad: facing the frontier of a reached goal within this
    planner: str = "astar"
    controller: str = "pid"
    planner_margin: float = 0.1     # inflation beyond the robot radius the planner keeps
    seed: int = 0
    velocity_error: float = 0.02    # odometry noise (0 = off)
    heading_drift: float = math.radians(0.5)
    lidar_noise: bool = True
    movers: bool = True             # False: the world's movers are left out (a static site)
    frontier: FrontierConfig = FrontierConfig()
    mapper: MapperConfig = MapperConfig(second_pass=True)  # a run ends: finalize maps its scans again
    mover_sense_range: float = 6.0  # m: returns tracked for movers (their returns stay out of the map)
    mover_mask_margin: float = 0.15  # m beyond a tracked mover's radius whose returns stay out of the map
    lane_plan_margin: float = 0.3   # m: plans keep this beyond a lane's discs (+ the robot's inflation) where they can


@dataclass
class ExploreResult:
    outcome: str                    # "done" (no frontier left), "time", "collision"
    sim_time: float
    wall_time: float
    grid: GridMap
    scores: MapScores
    truth: GridMap
    start: tuple[float, float]
    collided_with: str = ""         # the sim's "static", "mover[i]" on a collision
    collision_speed: float = 0.0    # m/s: the robot's true speed the step before (0: hit standing)
    shielded: int = 0               # scans whose command the mover shield changed
    poses: list[tuple[float, float, float]] = field(default_factory=list)   # the mapper's
    truth_poses: list[tuple[float, float, float]] = field(default_factory=list)
    goals: list[tuple[float, float]] = field(default_factory=list)
    pose_errors: list[float] = field(default_factory=list)                   # m, per scan
    final_poses: list[tuple[float, float, float]] = field(default_factory=list)  # each scan's pose in the final map
    final_pose_errors: list[float] = field(default_factory=list)             # m, per scan, against the truth
    heading_errors: list[float] = field(default_factory=list)                # rad, per scan
    update_ms: list[float] = field(default_factory=list)
    match_ms: list[float] = field(default_factory=list)
    scores_before_loops: MapScores | None = None  # the map before the final loop-closing optimisation
    scores_before_remap: MapScores | None = None  # the map Mapper._remap_at_headings replaced (its own fitted margin)
    scores_fixed_margin: MapScores | None = None  # after it, with the live map's surface margin (not the fitted one)
    surface_margin: float | None = None  # m: the final map's surface margin, fitted to its faces (LogOddsGrid.fitted_margin)
    second_pass_kept: bool = False  # the final map is the second pass's (Mapper._second_pass: the heading filter's)
    consistency: tuple[float, float] | None = None  # (first pass, second pass): how well each map explains its scans
    axes_residual: float | None = None  # rad: p90 of |node heading - the site's axes' measurement| (Mapper._site_axes)
    axes_applied: bool = False  # ... over its trigger: the graph optimised with the axes as heading factors
    headings_remapped: bool = False  # ... and every scan matched again at its corrected heading (Mapper._remap_at_headings)
    normals_fitted: bool = False    # the final map drawn with fitted surface normals (MapperConfig.final_normal_fit)
    nodes: int = 0                  # the pose graph's key scans
    loop_edges: int = 0


Progress = Callable[[float, float, MapScores | None], None]  # (sim time, max time, scores now)


class Explorer:
    def __init__(self, world: str, cfg: ExploreConfig = ExploreConfig()) -> None:
        from dataclasses import replace

        from services.global_planner.core import GlobalPlannerCore, PlannerConfig, make_planner
        from services.local_controller.core import make_controller
        from services.local_controller.follower import FollowerConfig, WaypointFollower
        from services.local_controller.movers import MoverConfig, MoverShield, MoverTracker
        from services.sim.core import LidarConfig, OdomNoiseConfig, SimCore, SimRunner
        from services.sim.world import load_world

        self.cfg = cfg
        w = load_world(world)
        if not cfg.movers:
            w = replace(w, movers=())
        lidar = LidarConfig() if cfg.lidar_noise else LidarConfig(noise_std=0.0, dropout=0.0)
        self.core = SimCore(w, lidar=lidar, seed=cfg.seed,
                            odom_noise=OdomNoiseConfig(cfg.velocity_error, cfg.heading_drift))
        self.sim = SimRunner(self.core)
        pcfg = PlannerConfig(margin=cfg.planner_margin)
        self.planner = GlobalPlannerCore(make_planner(cfg.planner, None, pcfg), pcfg)
        # the explorer guards every command itself (driving, turning to look, standing at a goal),
        # so the follower's own mover layer is off and the one tracker sees every scan
        self.follower = WaypointFollower(make_controller(cfg.controller, None), FollowerConfig(dynamic_avoidance=False))
        self.tracker = MoverTracker(MoverConfig(sense_range=cfg.mover_sense_range))
        self.shield = MoverShield()
        self.n_shielded = 0  # scans whose command the mover shield changed
        self._drop = np.zeros(0, bool)  # this scan's tracker points that are a mover's
        self.mapper = Mapper(cfg.mapper)
        # the world's own raster, on the mapper's lattice (whole multiples of the resolution from
        # the origin): a world whose bounds are not on it (gen: worlds) is rasterised over its
        # bounds pushed out to the lattice, so that map and truth compare cell for cell
        from services.sim.world import rasterize

        res = cfg.mapper.resolution
        x0, y0, x1, y1 = w.bounds
        snapped = (math.floor(x0 / res + 1e-9) * res, math.floor(y0 / res + 1e-9) * res,
                   math.ceil(x1 / res - 1e-9) * res, math.ceil(y1 / res - 1e-9) * res)
        g = rasterize(replace(w, bounds=snapped), res)
        self.truth = GridMap(g.data, g.resolution, (g.origin_x, g.origin_y))

    def close(self) -> None:
        self.core.close()

    def scores(self) -> MapScores:
        grid = self.mapper.map(crop=False)
        assert grid is not None
        st = self.core.world.start
        return score_map(grid, self.truth, (st[0], st[1]))

    def run(self, progress: Progress | None = None, progress_every: float = 2.0) -> ExploreResult:
        cfg = self.cfg
        t_wall = time.perf_counter()
        out = self.sim.reset(seed=cfg.seed)
        odom, scan = _latest(out)
        angles = scan.angle_min + scan.angle_increment * np.arange(len(scan.ranges))
        st = self.core.world.start
        res = ExploreResult("time", 0.0, 0.0, GridMap(np.zeros((1, 1), np.int8), 0.05), MapScores(0, 0, 0, 0, 0),
                            self.truth, (st[0], st[1]))
        goal: tuple[float, float] | None = None
        self._look: tuple[float, float] | None = None  # the frontier the current goal is to see
        face: tuple[float, float] | None = None  # turn toward this in place (a goal reached)
        goal_since = 0.0
        last_plan = -math.inf
        spin_left = 2 * math.pi  # look round first
        blacklist: list[tuple[float, float]] = []
        goal_n = 0
        force_plan = False
        next_progress = 0.0
        outcome = "time"
        while odom.stamp < cfg.max_time - 1e-9:
            now = odom.stamp
            ranges = np.asarray(scan.ranges, np.float64)
            # movers from the scan at the predicted pose (the match moves it by millimetres); their
            # returns stay out of the map and out of the match: a mover is not part of the site
            pred = self.mapper.pose_of((odom.x, odom.y, odom.theta))
            movers = self.tracker.update(now, *pred, ranges, scan.angle_min, scan.angle_increment)
            est = self.mapper.update(now, (odom.x, odom.y, odom.theta), self._static_ranges(ranges, pred, movers),
                                     angles, scan.range_min)
            tm = self.mapper.timing
            res.update_ms.append((tm.match + tm.integrate) * 1e3)
            res.match_ms.append(tm.match * 1e3)
            gt = self.core.ground_truth()
            res.poses.append((est.x, est.y, est.theta))
            res.truth_poses.append((gt.x, gt.y, gt.theta))
            res.pose_errors.append(math.hypot(est.x - gt.x, est.y - gt.y))
            res.heading_errors.append(abs(math.remainder(est.theta - gt.theta, 2 * math.pi)))
            pose = Odometry(stamp=now, x=est.x, y=est.y, theta=est.theta, v=odom.v, w=odom.w)
            if progress is not None and now >= next_progress:
                next_progress = now + progress_every
                progress(now, cfg.max_time, self.scores())
            v, w = 0.0, 0.0
            if face is not None:  # a goal reached: turn to look at its frontier (the lidar sees 180 degrees)
                err = math.remainder(math.atan2(face[1] - est.y, face[0] - est.x) - est.theta, 2 * math.pi)
                if abs(err) < cfg.face_tolerance:
                    face = None
                else:
                    w = math.copysign(min(cfg.spin_speed, max(0.3, 1.5 * abs(err))), err)
            elif spin_left > 0:
                w = cfg.spin_speed
                spin_left -= abs(odom.w) * self.core.robot_cfg.control_period if odom.w else 0.0
                if odom.stamp > 0 and abs(odom.w) < 1e-3 and spin_left < 2 * math.pi - 0.5:
                    spin_left = 0.0  # not turning (held): give up the turn
            else:
                grid = None
                if goal is not None and now - goal_since > cfg.goal_timeout:
                    blacklist.append(goal)
                    goal = None
                if goal is not None and now - last_plan >= cfg.replan_period:
                    grid = self.mapper.map(crop=False)
                    if not _frontier_near(grid, goal, cfg.frontier.view_radius + 0.2):
                        goal = None  # its frontier is known now
                    elif force_plan or not self._path_clear(grid, pose, now):
                        # the grown map blocks the plan (or the follower asked): plan again; a plan that
                        # still holds is kept, so the follower's own stall rules and recovery can act
                        path = self._plan(grid, pose, goal, now, goal_n)
                        force_plan = False
                        if path.status == "no_path":
                            blacklist.append(goal)
                            goal = None
                        else:
                            self.follower.set_path(path)
                    last_plan = now
                if goal is None:
                    grid = grid or self.mapper.map(crop=False)
                    goal = self._next_goal(grid, pose, blacklist, now, goal_n)
                    if goal is None:
                        outcome = "done"
                        break
                    goal_n += 1
                    goal_since = last_plan = now
                    res.goals.append(goal)
                step = self.follower.step(scan, pose)
                state = step.status.state if step.status is not None else self.follower.state
                if state == "reached":  # look at its frontier; what is left of it is not seen from here
                    blacklist.append(goal)  # type: ignore[arg-type]
                    goal, face = None, self._look
                elif state == "failed":
                    blacklist.append(goal)  # type: ignore[arg-type]
                    goal = None
                else:
                    if step.replan is not None:
                        self.planner.add_obstacles(step.replan.obstacles, now)
                        last_plan, force_plan = -math.inf, True  # plan again at once
                    v, w = step.twist.v, step.twist.w
            v, w = self._guard((v, w), pose, movers, goal)
            odom2, scan2 = _latest(self.sim.lockstep({"r0": (v, w)}))
            odom, scan = odom2 or odom, scan2 or scan
            if self.core.state().collided:
                outcome = "collision"
                res.collision_speed = abs(gt.v)
                break
        res.outcome = outcome
        res.collided_with = self.core.state().collided_with
        res.shielded = self.n_shielded
        res.sim_time = float(odom.stamp)
        res.scores_before_loops = self.scores()
        self.mapper.finalize()
        res.loop_edges, res.nodes = self.mapper.graph.n_loops, len(self.mapper.graph)
        res.second_pass_kept, res.consistency = self.mapper.second_pass_kept, self.mapper.consistency_scores
        res.axes_residual, res.axes_applied = self.mapper.axes_residual, self.mapper.axes_applied
        res.headings_remapped, res.normals_fitted = self.mapper.headings_remapped, self.mapper.normals_fitted
        final = self.mapper.scan_poses()
        if len(final) == len(res.truth_poses):  # every scan kept (agv map's mapper keeps them all)
            res.final_poses = [tuple(map(float, p)) for p in final]
            tp = np.asarray(res.truth_poses)
            res.final_pose_errors = np.hypot(final[:, 0] - tp[:, 0], final[:, 1] - tp[:, 1]).tolist()
        before = self.mapper.grid_before_remap
        if before is not None:
            before.margin = before.fitted_margin()
            st = self.core.world.start
            res.scores_before_remap = score_map(before.to_grid(crop=False), self.truth, (st[0], st[1]))
        grid = self.mapper.grid
        if grid is not None and grid.margin is not None:
            res.surface_margin, grid.margin = grid.margin, None
            res.scores_fixed_margin = self.scores()
            grid.margin = res.surface_margin
        res.grid = self.mapper.map(crop=True)  # type: ignore[assignment]
        res.scores = self.scores()
        res.wall_time = time.perf_counter() - t_wall
        if progress is not None:
            progress(res.sim_time, cfg.max_time, res.scores)
        return res

    def _static_ranges(self, ranges: np.ndarray, pose, movers) -> np.ndarray:
        """The scan with the returns of moving things dropped (inf: the beam says nothing): those of
        a segment the tracker saw move, and those within reach of a tracked mover's disc."""
        tr = self.tracker
        drop = self._mover_points(movers)
        if not drop.any():
            return ranges
        beam = np.flatnonzero(np.isfinite(ranges) & (ranges < tr.cfg.sense_range))  # tr.points' beams
        out = ranges.copy()
        out[beam[drop]] = np.inf
        return out

    def _mover_points(self, movers) -> np.ndarray:
        """Which of the tracker's points (this scan's) are a mover's: in a segment seen to move, or
        within reach of a tracked mover's disc (a mover sliding along its own outline can look still)."""
        tr = self.tracker
        drop = tr.moving_mask.copy()
        for m in movers:
            d = np.hypot(tr.points[:, 0] - m.center[0], tr.points[:, 1] - m.center[1])
            drop |= d < m.radius + self.cfg.mover_mask_margin
        self._drop = drop
        return drop

    def _guard(self, cmd: tuple[float, float], pose: Odometry, movers, goal) -> tuple[float, float]:
        """Every command, whatever the explorer is doing (driving, turning to look, standing at a
        goal), through the mover shield: a robot standing in a mover's way is hit as surely as one
        driving into it (the sim counts contact either way), so it drives out of the way instead."""
        trail = self.tracker.trail()
        if not movers and not len(trail):
            return cmd
        static = self.tracker.points[~self._drop]  # a mover's returns are not walls to keep clear of
        xyt = (pose.x, pose.y, pose.theta)
        out = self.shield.filter(cmd, xyt, (pose.v, pose.w), movers, static, trail, goal)
        self.n_shielded += int(self.shield.last_override)
        if self.shield.last_override and movers and out[0] < 0.05:
            out = self._turn_away(out, pose, movers)
        return out

    def _turn_away(self, cmd: tuple[float, float], pose: Odometry, movers) -> tuple[float, float]:
        """The shield found nothing clear and stands the robot still: turn it in place away from the
        nearest mover instead, so that driving off becomes a clear command (the robot cannot
        reverse, and the shield's lattice holds one command per rollout, never a turn then a drive)."""
        xyt = (pose.x, pose.y, pose.theta)
        if np.isinf(self.shield.time_to_contact(self.shield.rollout(xyt, (pose.v, pose.w), np.array([cmd])), movers)[0]):
            return cmd  # standing still is clear
        m = min(movers, key=lambda m: math.hypot(m.center[0] - pose.x, m.center[1] - pose.y))
        away = math.atan2(pose.y - m.center[1], pose.x - m.center[0])
        err = math.remainder(away - pose.theta, 2 * math.pi)
        return 0.0, math.copysign(self.shield.cfg.w_max, err) if abs(err) > 0.2 else cmd[1]

    def _path_clear(self, grid: GridMap, pose: Odometry, now: float) -> bool:
        """The rest of the follower's path is still collision-free on the planner's cost map of
        ``grid`` (from the robot to the waypoint it drives to, then waypoint to waypoint)."""
        pts = np.asarray(self.follower.points, np.float64).reshape(-1, 2)[self.follower.index:]
        if not len(pts):
            return False
        self.planner.set_map(grid)
        cm = self.planner.context(now).cm
        seg = np.vstack([[pose.x, pose.y], pts])
        ok = cm.line_of_sight_many(seg[:-1], seg[1:])
        return bool(ok[1:].all()) if len(ok) > 1 else True  # the first leg starts where the robot is (maybe in the inflation)

    def _plan(self, grid: GridMap, pose: Odometry, goal, now: float, n: int) -> Path:
        from services.stack.core import path_message

        lanes = self.tracker.trail()
        r = None
        if len(lanes):  # round the lanes movers ran in where the site allows (crossing one is the shield's)
            self.planner.set_map(grid.with_obstacles(lanes[:, :2], float(lanes[:, 2].max()) + self.cfg.lane_plan_margin))
            r = self.planner.plan((pose.x, pose.y), goal, now)
        if r is None or r.status == "no_path":
            self.planner.set_map(grid)
            r = self.planner.plan((pose.x, pose.y), goal, now)
        return path_message(f"explore-{n}", r.planner, r.status, r.points, now, r.stage)

    def _next_goal(self, grid: GridMap, pose: Odometry, blacklist, now: float, n: int):
        """The nearest reachable frontier that the planner can plan to, or None."""
        lanes = self.tracker.trail()  # where movers ran: no goal there (the robot stops at a goal)
        for f in frontiers(grid, (pose.x, pose.y), self.cfg.frontier, blacklist, avoid=lanes)[:5]:
            path = self._plan(grid, pose, f.goal, now, n + 1)
            if path.status != "no_path":
                self.follower.set_path(path)
                self._look = f.centroid
                return f.goal
            blacklist.append(f.goal)
        return None


def _frontier_near(grid: GridMap, xy, radius: float) -> bool:
    r, c = grid.world_to_cell(xy[0], xy[1])
    k = int(math.ceil(radius / grid.resolution))
    r0, c0 = max(int(r) - k, 0), max(int(c) - k, 0)
    sub = grid.data[r0:int(r) + k + 1, c0:int(c) + k + 1]
    return bool(sub.size and frontier_mask(sub).sum() >= 3)


def _latest(out) -> tuple[Odometry | None, LaserScan | None]:
    odom = scan = None
    for _, msg in out:
        if isinstance(msg, Odometry):
            odom = msg
        else:
            scan = msg
    return odom, scan


def plot_map(res: ExploreResult, out, title: str = ""):
    """The built map (free white, unknown grey, occupied black) over the true walls (red where the
    world's raster is occupied and the map is not, within the cells the IoU counts; pale pink for
    obstacles' insides, which a laser never sees; blue where the map is occupied and the raster is
    not), the mapper's live and final poses, the true path and the frontier goals."""
    from pathlib import Path as _P

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from common.grid import FREE, OCCUPIED
    from services.mapper.quality import observable, on_lattice, reachable_free

    truth = res.truth
    data = on_lattice(res.grid, truth)
    img = np.full(data.shape + (3,), 0.62)
    img[data == FREE] = 1.0
    img[data == OCCUPIED] = 0.1
    t_occ, m_occ = truth.data == OCCUPIED, data == OCCUPIED
    # red only where the IoU counts a missing cell (the observable ring: a laser never sees an
    # obstacle's inside); the insides the map rightly leaves unknown are drawn faintly
    seen = observable(reachable_free(truth, res.start))
    img[t_occ & ~m_occ & ~seen] = (0.93, 0.86, 0.86)  # a true obstacle's inside, not counted
    img[t_occ & ~m_occ & seen] = (0.95, 0.35, 0.35)   # a true wall cell the map lacks
    img[m_occ & ~t_occ] = (0.25, 0.45, 0.95)   # a map obstacle the world lacks
    x0, y0, x1, y1 = truth.bounds
    fig, ax = plt.subplots(figsize=(7, 7 * (y1 - y0) / max(x1 - x0, 1e-9) + 0.6))
    ax.imshow(img, origin="lower", extent=(x0, x1, y0, y1), interpolation="nearest")
    tp = np.asarray(res.truth_poses).reshape(-1, 3)
    mp = np.asarray(res.poses).reshape(-1, 3)
    if len(tp):
        ax.plot(tp[:, 0], tp[:, 1], "-", color="tab:green", lw=1.2, alpha=0.8, label="true path")
        ax.plot(mp[:, 0], mp[:, 1], "--", color="tab:orange", lw=1.0, alpha=0.9, label="mapper's pose (live)")
        fp = np.asarray(res.final_poses).reshape(-1, 3)
        if len(fp):
            ax.plot(fp[:, 0], fp[:, 1], ":", color="tab:blue", lw=1.0, alpha=0.9, label="the final map's poses")
        ax.plot(tp[0, 0], tp[0, 1], "o", color="tab:green", ms=7)
    g = np.asarray(res.goals).reshape(-1, 2)
    if len(g):
        ax.plot(g[:, 0], g[:, 1], "x", color="tab:purple", ms=5, label="frontier goals")
    s = res.scores
    ax.set_title(title or f"IoU {s.iou:.3f}, explored {100 * s.explored:.1f} %, {res.sim_time:.0f} s ({res.outcome})")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_aspect("equal")
    ax.legend(loc="upper left", fontsize=7, framealpha=0.8)
    fig.tight_layout()
    out = _P(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=120)
    plt.close(fig)
    return out
