"""The simulator core: a pybullet world with diff-drive robots, lidars and movers. No zenoh.

One :class:`SimCore` owns one pybullet client (DIRECT mode, its own ``physicsClientId``), so several
cores live side by side in one process (parallel envs, tests). Time is passed in: ``advance(dt)``
moves the world by dt seconds of sim time; nothing here reads a clock.

Robots are kinematic discs (DESIGN.md section 4): the commanded (v, w) is clipped to the velocity
limits, reached through the acceleration limits, and integrated exactly along the arc. A collision
is contact between the robot body and any obstacle, mover or other robot (pybullet closest points
at distance 0); the robot then stops at its last free pose and stays stopped until reset.

Everything happens in the plane z = PLANE_Z: boxes are prisms from the floor to 0.5 m, while robots
and cylinders are spheres centred in that plane, which cut it in exactly the right circle. pybullet's
rays against spheres converge in a few GJK steps (to its 1 mm), against pybullet cylinders they cost
~4x more; the contact distance between a sphere in the plane and a prism or another such sphere
equals the 2-D distance, so collisions stay exact. The lidar is cast in 2-D by default
(services/sim/lidar2d.py, exact; ``LidarConfig.caster = "pybullet"`` for rayTestBatch).

Every static shape, mover and robot is its own body (movers and robots are moved with
``resetBasePositionAndOrientation``, only when a contact test or a ray test is about to read them);
contact tests are pre-filtered by distance so a step costs only a few closest-points calls.
"""

from __future__ import annotations

import math
import operator
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from common.messages import LaserScan, OccupancyGrid, Odometry
from services.sim.lidar2d import Lidar2D
from services.sim.pb import pybullet
from services.sim.world import (
    OBSTACLE_HEIGHT,
    BoxShape,
    CylinderShape,
    Grid,
    Mover,
    Shape,
    World,
    clearance,
    load_world,
    rasterize,
    shape_aabb,
)


@dataclass(frozen=True)
class RobotConfig:
    """The differential-drive disc of DESIGN.md section 4."""

    radius: float = 0.2
    v_min: float = 0.0  # m/s (the paper's vehicle drives forward only)
    v_max: float = 0.5
    w_max: float = 1.0  # rad/s, symmetric
    accel_v: float = 1.0  # m/s^2: 0 -> v_max in 0.5 s
    accel_w: float = 2.0  # rad/s^2
    control_period: float = 0.1  # s, one env step
    # a watchdog stop brakes harder than the drive's acceleration limit (which would take 0.5 s from
    # v_max to rest): from full speed the robot is at rest 0.2 s after the stop is ordered
    brake_v: float = 2.5  # m/s^2
    brake_w: float = 5.0  # rad/s^2


LIDAR_CASTERS = ("fast", "pybullet")


@dataclass(frozen=True)
class LidarConfig:
    """180 degrees in front, 360 beams of 0.5 degree, 10 m, small noise, a few dropped beams."""

    n_beams: int = 360
    fov: float = math.pi
    range_max: float = 10.0
    noise_std: float = 0.01  # m, Gaussian on every return
    dropout: float = 0.005  # probability that a beam returns nothing (inf)
    # m: each reset draws a bias uniformly in [-range_bias, range_bias], added to every return of
    # that robot's episode (a miscalibrated range offset); 0 = none, and then no draw at all
    range_bias: float = 0.0
    # who casts the beams: "fast" (services/sim/lidar2d.py, the exact 2-D cast these 2.5-D worlds
    # allow) or "pybullet" (rayTestBatch, whose convex cast places a surface to within 1 mm)
    caster: str = "fast"

    def __post_init__(self) -> None:
        if self.caster not in LIDAR_CASTERS:
            raise ValueError(f"lidar caster must be one of {', '.join(LIDAR_CASTERS)}, got {self.caster!r}")
        for name, lo, hi in (("noise_std", 0.0, 1.0), ("dropout", 0.0, 1.0), ("range_bias", 0.0, 1.0)):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and lo <= v <= hi):
                raise ValueError(f"lidar {name} must be within [{lo:g}, {hi:g}], got {v!r}")

    @property
    def angle_increment(self) -> float:
        return self.fov / self.n_beams

    @property
    def angle_min(self) -> float:
        """Beams are centred in their 0.5 degree slots: symmetric about the heading."""
        return -self.fov / 2 + self.angle_increment / 2

    @property
    def angle_max(self) -> float:
        return self.angle_min + (self.n_beams - 1) * self.angle_increment

    def angles(self) -> np.ndarray:
        return self.angle_min + self.angle_increment * np.arange(self.n_beams)


@dataclass(frozen=True)
class OdomNoiseConfig:
    """Wheel odometry that drifts, as a real robot's does; off by default (the classical baselines'
    figures are without it). With it on, a robot's Odometry is dead-reckoned from measured
    velocities: each step v and w are off by a relative error drawn with std ``velocity_error``
    (0.02 = 2 %), and w carries a gyro-like bias of ``heading_drift`` rad/s whose sign is drawn per
    episode (0.0087 rad/s = 0.5 deg/s). The true pose stays in RobotState (x, y, theta)."""

    velocity_error: float = 0.0
    heading_drift: float = 0.0  # rad/s

    def __post_init__(self) -> None:
        for name, hi in (("velocity_error", 0.5), ("heading_drift", 1.0)):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and 0.0 <= v <= hi):
                raise ValueError(f"odometry {name} must be within [0, {hi}], got {v!r}")

    @property
    def enabled(self) -> bool:
        return self.velocity_error > 0.0 or self.heading_drift > 0.0


def integrate_arc(x: float, y: float, th: float, v: float, w: float, dt: float) -> tuple[float, float, float]:
    """The exact unicycle arc over dt (what step_kinematics does after its limits): dead reckoning."""
    if abs(w) < 1e-9:
        return x + v * math.cos(th) * dt, y + v * math.sin(th) * dt, th
    th1 = th + w * dt
    x += v / w * (math.sin(th1) - math.sin(th))
    y -= v / w * (math.cos(th1) - math.cos(th))
    return x, y, (th1 + math.pi) % (2 * math.pi) - math.pi


@dataclass
class RobotState:
    name: str
    x: float
    y: float
    theta: float
    v: float = 0.0
    w: float = 0.0
    cmd_v: float = 0.0
    cmd_w: float = 0.0
    collided: bool = False
    collided_with: str = ""  # "static", "mover[i]" or a robot name
    braking: bool = False  # a watchdog stop: decelerate at brake_v / brake_w until a new command
    goal: tuple[float, float] | None = None
    body: int = -1
    rng: np.random.Generator = field(default_factory=lambda: np.random.default_rng(0))
    # odometry noise (OdomNoiseConfig): the dead-reckoned pose and measured (v, w); None when off
    odom: tuple[float, float, float] | None = None
    odom_vw: tuple[float, float] = (0.0, 0.0)
    drift: float = 0.0  # rad/s, this episode's heading drift
    odom_rng: np.random.Generator | None = None
    range_bias: float = 0.0  # m, this episode's lidar range bias (LidarConfig.range_bias)

    @property
    def pose(self) -> tuple[float, float, float]:
        return self.x, self.y, self.theta


class _Track:
    """A mover's path, precomputed so positioning it each step costs a few float operations."""

    def __init__(self, mover: Mover) -> None:
        p = mover._path()
        self.points = [(float(a), float(b)) for a, b in p]
        self.seg = [math.dist(self.points[i], self.points[i + 1]) for i in range(len(p) - 1)]
        self.total = sum(self.seg)
        self.speed = mover.speed

    def position(self, t: float) -> tuple[float, float]:
        if self.total <= 0.0 or self.speed <= 0.0:
            return self.points[0]
        s = (self.speed * t) % self.total
        for i, L in enumerate(self.seg):
            if s <= L or i == len(self.seg) - 1:
                f = s / L if L > 0 else 0.0
                (x0, y0), (x1, y1) = self.points[i], self.points[i + 1]
                return x0 + f * (x1 - x0), y0 + f * (y1 - y0)
            s -= L
        return self.points[-1]


_FRACTION = operator.itemgetter(2)  # hitFraction in a rayTestBatch result
PLANE_Z = 0.1  # m: the lidar plane, and the centre of robots and round obstacles
# m: a robot's list of nearby static shapes holds while it stays within this of where the list was
# made (the shapes within contact reach + this of that point: every one it can touch from there)
NEAR_SLACK = 0.25


def _quat(yaw: float) -> tuple[float, float, float, float]:
    return 0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2)


def _z(shape: Shape) -> float:
    return OBSTACLE_HEIGHT / 2 if isinstance(shape, BoxShape) else PLANE_Z


def _extent(shape: Shape) -> float:
    """Radius of a circle around the shape's centre that contains it."""
    if isinstance(shape, CylinderShape):
        return shape.radius
    return math.hypot(shape.hx, shape.hy)


def lidar_noise(ranges: np.ndarray, rng: np.random.Generator, lc: LidarConfig, range_min: float) -> np.ndarray:
    """The sensor model on top of either caster's exact ranges (inf = no return): Gaussian noise on
    every return, clipped at range_min, returns beyond range_max and dropped beams made inf.

    Both noise draws happen on every scan, so the noise stream does not depend on what was hit (nor
    on the caster)."""
    n = ranges.shape[0]
    if lc.noise_std > 0:
        # normal(0, std) is 0 + std * standard_normal, draw for draw: the same bits (up to the sign
        # of a zero, which ranges + noise drops), without normal()'s argument checks
        out = rng.standard_normal(n)
        out *= lc.noise_std
        out += ranges
    else:
        out = ranges + 0.0
    np.maximum(out, range_min, out=out)
    gone = out > lc.range_max  # inf (no return) included
    if lc.dropout > 0:
        gone |= rng.random(n) < lc.dropout
    np.putmask(out, gone, np.inf)  # out[gone] = inf, a little cheaper
    return out.astype(np.float32)


def step_kinematics(cfg: RobotConfig, x: float, y: float, th: float, v: float, w: float,
                    cmd_v: float, cmd_w: float, dt: float,
                    brake: bool = False) -> tuple[float, float, float, float, float]:
    """Limits, then acceleration limits (the braking ones for a watchdog stop), then the exact
    unicycle arc over dt."""
    tv = min(max(cmd_v, cfg.v_min), cfg.v_max) if math.isfinite(cmd_v) else 0.0
    tw = min(max(cmd_w, -cfg.w_max), cfg.w_max) if math.isfinite(cmd_w) else 0.0
    dv, dw = (cfg.brake_v * dt, cfg.brake_w * dt) if brake else (cfg.accel_v * dt, cfg.accel_w * dt)
    v = v + min(max(tv - v, -dv), dv)
    w = w + min(max(tw - w, -dw), dw)
    if abs(w) < 1e-9:
        x += v * math.cos(th) * dt
        y += v * math.sin(th) * dt
    else:
        th1 = th + w * dt
        x += v / w * (math.sin(th1) - math.sin(th))
        y -= v / w * (math.cos(th1) - math.cos(th))
        th = th1
    th = (th + math.pi) % (2 * math.pi) - math.pi
    return x, y, th, v, w


class SimCore:
    """A world with one or more robots. Pure: no zenoh, no clocks; time advances by ``advance(dt)``.

    ``reset(seed, start, goal, robot=None)`` resets the whole world (time 0, movers at their first
    waypoint, every robot at its start) when robot is None or the world has one robot; with a robot
    name in a multi-robot world it re-places only that robot and the world time goes on.
    """

    def __init__(self, world: World | str | Path = "open8x8", robots: Sequence[str] = ("r0",),
                 robot: RobotConfig = RobotConfig(), lidar: LidarConfig = LidarConfig(),
                 seed: int = 0, odom_noise: OdomNoiseConfig = OdomNoiseConfig()) -> None:
        if not robots or len(set(robots)) != len(robots):
            raise ValueError(f"robots must be distinct names, got {list(robots)}")
        self.world = world if isinstance(world, World) else load_world(world)
        self.robot_cfg, self.lidar_cfg = robot, lidar
        self.odom_noise = odom_noise
        self.p = pybullet()
        self.cid = self.p.connect(self.p.DIRECT)
        self._pending: dict[int, tuple[list[float], tuple[float, ...]]] = {}  # body -> pose not yet in pybullet
        self.t, self._t_ns = 0.0, 0
        self.seed = seed
        self._grid: Grid | None = None
        self._build_statics()
        self._build_movers()
        self.robots: dict[str, RobotState] = {}
        for i, name in enumerate(robots):
            x, y, th = self.world.start_for(i)
            st = RobotState(name, x, y, th, body=self._robot_body())
            self.robots[name] = st
        self._angles = lidar.angles()
        self._r0 = robot.radius + 0.005  # rays start just outside the own body
        self.lidar2d = self._make_lidar2d()
        self.reset(seed)

    def _make_lidar2d(self) -> Lidar2D | None:
        # the 2-D caster sees what rayTestBatch sees: statics, movers and the other robots
        if self.lidar_cfg.caster != "fast":
            return None
        return Lidar2D(self.world.statics, [m.shape for m in self.movers], self._angles, self._r0,
                       self.lidar_cfg.range_max, len(self.robots) - 1, self.robot_cfg.radius)

    def set_world(self, world: World | str | Path) -> None:
        """Swap in another world on the same pybullet client (training across generated worlds).

        resetSimulation drops every body and collision shape of this client, so nothing leaks over
        many swaps; the robots get new bodies under the same names, and the world is reset (time 0,
        every robot at the new world's start, the current seed)."""
        self.world = world if isinstance(world, World) else load_world(world)
        self.p.resetSimulation(physicsClientId=self.cid)
        self._pending.clear()
        self._grid = None
        self._build_statics()
        self._build_movers()
        for st in self.robots.values():
            st.body = self._robot_body()
        self.lidar2d = self._make_lidar2d()
        self.reset(self.seed)

    # ------------------------------------------------------------------ building
    def _build_statics(self) -> None:
        """One body per static shape: rays test them through the broadphase, which is ~3x faster
        than one compound body; contact tests are pre-filtered by each shape's bounding box."""
        self.static_bodies = []
        for s in self.world.statics:
            orn = _quat(s.yaw) if isinstance(s, BoxShape) else _quat(0.0)
            self.static_bodies.append(self.p.createMultiBody(0.0, self._shape_id(s), -1, [s.cx, s.cy, _z(s)], orn,
                                                             physicsClientId=self.cid))
        self._static_aabb = [shape_aabb(s) for s in self.world.statics]
        # per robot: (x, y, [(aabb, body), ...]) the static shapes near (x, y), in world order
        self._near: dict[str, tuple[float, float, list[tuple[tuple[float, float, float, float], int]]]] = {}
        self._checked_starts: dict[tuple[float, ...], tuple[float, float, float]] = {}

    def _shape_id(self, s: Shape) -> int:
        p, H = self.p, OBSTACLE_HEIGHT
        if isinstance(s, BoxShape):
            return p.createCollisionShape(p.GEOM_BOX, halfExtents=[s.hx, s.hy, H / 2], physicsClientId=self.cid)
        return p.createCollisionShape(p.GEOM_SPHERE, radius=s.radius, physicsClientId=self.cid)

    def _build_movers(self) -> None:
        self.movers = list(self.world.movers)
        self._tracks = [_Track(m) for m in self.movers]
        self._mover_bodies = []
        self._mover_extent = [_extent(m.shape) for m in self.movers]
        self._mover_yaw = [m.shape.yaw if isinstance(m.shape, BoxShape) else 0.0 for m in self.movers]
        self._mover_z = [_z(m.shape) for m in self.movers]
        self._mover_quat = [_quat(yaw) for yaw in self._mover_yaw]
        self.mover_xy = [m.waypoints[0] for m in self.movers]
        for m in self.movers:
            x, y = m.waypoints[0]
            b = self.p.createMultiBody(0.0, self._shape_id(m.shape), -1, [x, y, _z(m.shape)],
                                       physicsClientId=self.cid)
            self._mover_bodies.append(b)

    def _robot_body(self) -> int:
        c = self.robot_cfg
        shape = self.p.createCollisionShape(self.p.GEOM_SPHERE, radius=c.radius, physicsClientId=self.cid)
        return self.p.createMultiBody(0.0, shape, -1, [0, 0, PLANE_Z], physicsClientId=self.cid)

    # ------------------------------------------------------------------ reset
    @property
    def robot_names(self) -> list[str]:
        return list(self.robots)

    def reset(self, seed: int | None = None, start: Sequence[float] | None = None,
              goal: Sequence[float] | None = None, robot: str | None = None,
              range_bias: float | None = None) -> None:
        """Start over. ``start`` = (x, y[, theta]) and ``goal`` = (x, y) apply to ``robot`` (or the
        first robot when robot is None); ``seed`` seeds the lidar noise (robot i gets [seed, i]).
        ``range_bias`` sets the episode's lidar bias of every reset robot exactly (a training draw)
        instead of drawing it within +-LidarConfig.range_bias."""
        if seed is not None:
            self.seed = int(seed)
        names = self.robot_names
        target = robot if robot is not None else names[0]
        if target not in self.robots:
            raise ValueError(f"unknown robot {target!r} (robots: {', '.join(names)})")
        whole = robot is None or len(names) == 1
        if whole:
            self.t, self._t_ns = 0.0, 0
            self._place_movers()
        for i, name in enumerate(names):
            if not whole and name != target:
                continue
            st = self.robots[name]
            pose = self.world.start_for(i)
            if name == target and start is not None:
                # the same start each episode (a fixed one): checked once per world
                key = tuple(float(v) for v in start)
                pose = self._checked_starts.get(key) or self._check_start(start)
                if len(self._checked_starts) < 256:
                    self._checked_starts[key] = pose
            st.x, st.y, st.theta = pose
            st.v = st.w = st.cmd_v = st.cmd_w = 0.0
            st.braking = False
            st.collided, st.collided_with = False, ""
            st.rng = np.random.default_rng([self.seed, i])
            b = self.lidar_cfg.range_bias  # its own stream, so the per-beam noise is the same with or without it
            st.range_bias = float(np.random.default_rng([self.seed, i, 1]).uniform(-b, b)) if b > 0 else 0.0
            if range_bias is not None:
                st.range_bias = float(range_bias)
            if self.odom_noise.enabled:  # its own stream: the lidar's noise is the same with it on or off
                st.odom_rng = np.random.default_rng([self.seed, i, 2])
                st.drift = self.odom_noise.heading_drift * (1.0 if st.odom_rng.random() < 0.5 else -1.0)
                st.odom, st.odom_vw = st.pose, (0.0, 0.0)
            else:  # noise turned off between episodes (a training draw): no stale dead-reckoned pose
                st.odom, st.odom_rng, st.drift = None, None, 0.0
            if name == target:
                st.goal = None if goal is None else (float(goal[0]), float(goal[1]))
            self._place_robot(st)

    def _check_start(self, start: Sequence[float]) -> tuple[float, float, float]:
        if len(start) not in (2, 3) or not all(math.isfinite(float(v)) for v in start):
            raise ValueError(f"start must be [x, y] or [x, y, theta] of finite numbers, got {list(start)}")
        x, y = float(start[0]), float(start[1])
        th = float(start[2]) if len(start) == 3 else 0.0
        xmin, ymin, xmax, ymax = self.world.bounds
        if not (xmin < x < xmax and ymin < y < ymax):
            raise ValueError(f"start {[x, y]} lies outside the world bounds {list(self.world.bounds)}")
        if clearance(self.world, x, y) < self.robot_cfg.radius:
            raise ValueError(f"start {[x, y]} puts the robot inside an obstacle")
        return x, y, th

    def set_goal(self, goal: Sequence[float] | None, robot: str = "r0") -> None:
        self.robots[robot].goal = None if goal is None else (float(goal[0]), float(goal[1]))

    def _place_robot(self, st: RobotState) -> None:
        # pybullet's copy of a pose is read only by contact tests and rayTestBatch, which sync the
        # bodies they use first (_sync): a step moves no body in pybullet that nothing tests
        self._pending[st.body] = ([st.x, st.y, PLANE_Z], (0.0, 0.0, 0.0, 1.0))

    def _place_movers(self) -> None:
        for i, tr in enumerate(self._tracks):
            x, y = tr.position(self.t)
            self.mover_xy[i] = (x, y)
            self._pending[self._mover_bodies[i]] = ([x, y, self._mover_z[i]], self._mover_quat[i])

    def _sync(self, body: int) -> int:
        """Move one body to its pending pose (if any) in pybullet; returns the body."""
        pose = self._pending.pop(body, None)
        if pose is not None:
            self.p.resetBasePositionAndOrientation(body, pose[0], pose[1], physicsClientId=self.cid)
        return body

    def _sync_all(self) -> None:
        for body in list(self._pending):
            self._sync(body)

    # ------------------------------------------------------------------ stepping
    def command(self, robot: str, v: float, w: float) -> None:
        """Set the (v, w) a robot tracks from the next advance on (clipped to its limits there)."""
        st = self.robots[robot]
        st.cmd_v, st.cmd_w = float(v), float(w)
        st.braking = False

    def brake(self, robot: str) -> None:
        """A watchdog stop: target (0, 0), reached at the braking deceleration, until the next command."""
        st = self.robots[robot]
        st.cmd_v = st.cmd_w = 0.0
        st.braking = True

    def advance(self, dt: float | None = None) -> None:
        """Move the world by dt seconds (default: the control period): movers, then robots."""
        dt = self.robot_cfg.control_period if dt is None else float(dt)
        if not dt > 0:
            raise ValueError(f"dt must be > 0, got {dt}")
        self._t_ns += round(dt * 1e9)  # integer nanoseconds: stamps stay exact multiples of the tick
        self.t = self._t_ns / 1e9
        if self._tracks:
            self._place_movers()
        cfg = self.robot_cfg
        moved: list[tuple[RobotState, float, float, float]] = []  # each driving robot, its pose before
        for st in self.robots.values():
            if st.collided:
                continue
            moved.append((st, st.x, st.y, st.theta))
            st.x, st.y, st.theta, st.v, st.w = step_kinematics(cfg, st.x, st.y, st.theta, st.v, st.w,
                                                               st.cmd_v, st.cmd_w, dt, st.braking)
            self._place_robot(st)
        # checked after everyone moved, so robot-robot contact is symmetric
        hits = [(m, self._contact(m[0])) for m in moved]
        for (st, x, y, th), hit in hits:
            if hit:
                # the robot stops at its last free pose and stays there until reset
                st.collided, st.collided_with = True, hit
                st.v = st.w = 0.0
                st.x, st.y, st.theta = x, y, th
                self._place_robot(st)
        if self.odom_noise.enabled:
            for st in self.robots.values():
                self._dead_reckon(st, dt)

    def _dead_reckon(self, st: RobotState, dt: float) -> None:
        """Odometry from the velocities the robot really had this step, each measured with an
        error, plus the heading drift (a stopped robot's heading drifts too, as a gyro's does)."""
        cfg, rng = self.odom_noise, st.odom_rng
        assert st.odom is not None and rng is not None
        ev, ew = rng.normal(0.0, cfg.velocity_error, 2) if cfg.velocity_error > 0 else (0.0, 0.0)
        vm, wm = st.v * (1.0 + float(ev)), st.w * (1.0 + float(ew)) + st.drift
        st.odom = integrate_arc(*st.odom, vm, wm, dt)
        st.odom_vw = (vm, wm)

    def step(self, v: float, w: float, robot: str = "r0", dt: float | None = None) -> RobotState:
        """Single-robot convenience: command one robot, advance the world, return its state."""
        self.command(robot, v, w)
        self.advance(dt)
        return self.robots[robot]

    def step_all(self, commands: Mapping[str, tuple[float, float]], dt: float | None = None) -> None:
        for name, (v, w) in commands.items():
            self.command(name, v, w)
        self.advance(dt)

    def _near_statics(self, st: RobotState, reach: float) -> list[tuple[tuple[float, float, float, float], int]]:
        """The static shapes (bounding box, body) the robot may touch, in world order: those whose
        box lies within reach + NEAR_SLACK of where the list was made, kept while the robot stays
        within NEAR_SLACK of there (a box within reach of the robot is within reach + NEAR_SLACK of
        that point), so most steps test a handful of boxes instead of every static shape."""
        near = self._near.get(st.name)
        x, y = st.x, st.y
        if near is not None and (x - near[0]) ** 2 + (y - near[1]) ** 2 <= NEAR_SLACK * NEAR_SLACK:
            return near[2]
        lim = reach + NEAR_SLACK + 0.01  # 1 cm more: rounding never drops a box at the edge
        lim2 = lim * lim
        shapes = []
        for box, body in zip(self._static_aabb, self.static_bodies):
            x0, y0, x1, y1 = box
            gx = x0 - x if x < x0 else (x - x1 if x > x1 else 0.0)
            gy = y0 - y if y < y0 else (y - y1 if y > y1 else 0.0)
            if gx * gx + gy * gy <= lim2:
                shapes.append((box, body))
        self._near[st.name] = (x, y, shapes)
        return shapes

    def _contact(self, st: RobotState) -> str:
        p, cid = self.p, self.cid
        reach = self.robot_cfg.radius + 0.05
        x, y, r2 = st.x, st.y, reach * reach
        # distance from the centre to each near shape's bounding box first (plain Python beats
        # numpy on a few boxes), then exact closest-points tests on the ones within reach only
        for (x0, y0, x1, y1), body in self._near_statics(st, reach):
            gx = x0 - x if x < x0 else (x - x1 if x > x1 else 0.0)
            gy = y0 - y if y < y0 else (y - y1 if y > y1 else 0.0)
            if gx * gx + gy * gy <= r2 and p.getClosestPoints(self._sync(st.body), body, 0.0, physicsClientId=cid):
                return "static"
        for i, (mx, my) in enumerate(self.mover_xy):
            if math.hypot(mx - st.x, my - st.y) <= reach + self._mover_extent[i]:
                if p.getClosestPoints(self._sync(st.body), self._sync(self._mover_bodies[i]), 0.0,
                                      physicsClientId=cid):
                    return f"mover[{i}]"
        for other in self.robots.values():
            if other is not st and math.hypot(other.x - st.x, other.y - st.y) <= 2 * reach:
                if p.getClosestPoints(self._sync(st.body), self._sync(other.body), 0.0, physicsClientId=cid):
                    return other.name
        return ""

    # ------------------------------------------------------------------ sensing
    def scan(self, robot: str = "r0") -> np.ndarray:
        """One lidar scan: float32 ranges from the robot centre, inf where no return (or dropped)."""
        return self.sense(robot, self.exact_ranges(robot))

    def exact_ranges(self, robot: str = "r0") -> np.ndarray:
        """The caster's ranges, before the sensor model (float64, inf where no return)."""
        st = self.robots[robot]
        if self.lidar2d is not None:
            others = [(o.x, o.y) for o in self.robots.values() if o is not st]
            return self.lidar2d.cast(st.x, st.y, st.theta, self.mover_xy, others)
        return self._raytest(st)

    def sense(self, robot: str, ranges: np.ndarray) -> np.ndarray:
        """The sensor model on exact ranges (this robot's range bias, noise and dropouts): what scan()
        returns. A batched cast (services/sim/vector_env.py) hands its ranges in here."""
        st = self.robots[robot]
        if st.range_bias:
            ranges = ranges + st.range_bias
        return lidar_noise(ranges, st.rng, self.lidar_cfg, self.robot_cfg.radius)

    def _raytest(self, st: RobotState) -> np.ndarray:
        """pybullet's exact-to-1-mm ranges (float64, inf where no return) from one rayTestBatch."""
        lc = self.lidar_cfg
        ang = st.theta + self._angles
        c, s = np.cos(ang), np.sin(ang)
        n, z, r0, rmax = lc.n_beams, PLANE_Z, self._r0, lc.range_max
        frm = np.empty((n, 3))
        to = np.empty((n, 3))
        frm[:, 0], frm[:, 1], frm[:, 2] = st.x + r0 * c, st.y + r0 * s, z
        to[:, 0], to[:, 1], to[:, 2] = st.x + rmax * c, st.y + rmax * s, z
        self._sync_all()
        hits = self.p.rayTestBatch(frm, to, physicsClientId=self.cid)
        # one C-level pass over the result tuples; a miss has hit fraction 1.0 (and object id -1)
        frac = np.fromiter(map(_FRACTION, hits), np.float64, n)
        return np.where(frac < 1.0, r0 + frac * (rmax - r0), np.inf)

    def bare_scan(self, robot: str = "r0") -> tuple:
        """Only the rayTestBatch call of a scan, for the benchmark's baseline."""
        st, lc = self.robots[robot], self.lidar_cfg
        ang = st.theta + self._angles
        c, s = np.cos(ang), np.sin(ang)
        frm = np.stack([st.x + self._r0 * c, st.y + self._r0 * s, np.full_like(c, PLANE_Z)], 1)
        to = np.stack([st.x + lc.range_max * c, st.y + lc.range_max * s, np.full_like(c, PLANE_Z)], 1)
        self._sync_all()
        return self.p.rayTestBatch(frm, to, physicsClientId=self.cid)

    # ------------------------------------------------------------------ queries
    def state(self, robot: str = "r0") -> RobotState:
        return self.robots[robot]

    def distance_to_goal(self, robot: str = "r0") -> float:
        st = self.robots[robot]
        if st.goal is None:
            return math.inf
        return math.hypot(st.goal[0] - st.x, st.goal[1] - st.y)

    @property
    def grid(self) -> Grid:
        """Occupancy grid of the static geometry (0.05 m), computed once."""
        if self._grid is None:
            self._grid = rasterize(self.world, 0.05)
        return self._grid

    # ------------------------------------------------------------------ messages
    def odometry(self, robot: str = "r0") -> Odometry:
        """What the robot's odometry reports: the true pose, or with odometry noise on the
        dead-reckoned one (DESIGN.md section 7, "Noise")."""
        st = self.robots[robot]
        if st.odom is not None:
            (x, y, th), (v, w) = st.odom, st.odom_vw
            return Odometry(stamp=self.t, x=x, y=y, theta=th, v=v, w=w)
        return self.ground_truth(robot)

    def ground_truth(self, robot: str = "r0") -> Odometry:
        """The true pose and velocities, for evaluation (published on ground_truth when the
        odometry is noisy; no controller, planner or mapper reads it)."""
        st = self.robots[robot]
        return Odometry(stamp=self.t, x=st.x, y=st.y, theta=st.theta, v=st.v, w=st.w)

    def odom_pose(self, robot: str = "r0") -> tuple[float, float, float]:
        """The pose the odometry reports (the true pose when odometry noise is off)."""
        st = self.robots[robot]
        return st.odom if st.odom is not None else st.pose

    def laser_scan(self, ranges: np.ndarray, seq: int) -> LaserScan:
        lc = self.lidar_cfg
        return LaserScan(stamp=self.t, seq=int(seq), angle_min=lc.angle_min, angle_max=lc.angle_max,
                         angle_increment=lc.angle_increment, range_min=self.robot_cfg.radius,
                         range_max=lc.range_max, ranges=np.asarray(ranges, np.float32))

    def occupancy_grid(self) -> OccupancyGrid:
        g = self.grid
        return OccupancyGrid(stamp=0.0, resolution=g.resolution, origin_x=g.origin_x, origin_y=g.origin_y,
                             width=g.width, height=g.height, data=g.data)

    # ------------------------------------------------------------------ lifecycle
    def close(self) -> None:
        if self.cid >= 0:
            try:
                self.p.disconnect(physicsClientId=self.cid)
            except Exception:  # already gone (interpreter shutdown)
                pass
            self.cid = -1

    def __del__(self) -> None:
        self.close()

    def __enter__(self) -> SimCore:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# ---------------------------------------------------------------------------- clocked runner


@dataclass(frozen=True)
class ClockConfig:
    """Rates in sim time (DESIGN.md section 4): odometry 20 Hz, scans 10 Hz, and a watchdog that has
    the robot at rest within 0.5 s of sim time after its last command."""

    odom_rate: float = 20.0
    scan_rate: float = 10.0
    # s of sim time without a valid command -> a braking stop (RobotConfig.brake_v: 0.2 s from full
    # speed). 0.25 s tolerates two lost or late commands at the controller's 10 Hz, and a command is
    # applied at most one 0.05 s tick after it arrived: 0.05 + 0.25 + 0.2 = 0.5 s from the last
    # command to rest. (It was 0.5 s with the drive's own deceleration: 0.9 s and 0.26 m.)
    watchdog: float = 0.25

    @property
    def tick(self) -> float:
        return 1.0 / self.odom_rate

    @property
    def ticks_per_scan(self) -> int:
        n = self.odom_rate / self.scan_rate
        if abs(n - round(n)) > 1e-9 or round(n) < 1:
            raise ValueError(f"odom_rate ({self.odom_rate}) must be a whole multiple of scan_rate ({self.scan_rate})")
        return int(round(n))


Outgoing = list[tuple[str, Odometry | LaserScan]]


class SimRunner:
    """What the sim node does between messages, with no zenoh: a pure, testable schedule.

    ``tick()`` advances one odometry period and returns the messages due (odometry every tick, a
    scan every ``ticks_per_scan``); ``command()`` records a valid cmd_vel at the current sim time;
    the watchdog brakes a robot to rest when no command came for ``watchdog`` seconds of sim time.
    ``lockstep(commands)`` applies one command per robot and ticks up to the next scan: the node's
    lockstep mode and an in-process run call the same code, so they produce the same messages.
    """

    def __init__(self, core: SimCore, clock: ClockConfig = ClockConfig()) -> None:
        self.core, self.clock = core, clock
        self._ticks_per_scan = clock.ticks_per_scan
        self.seq = {r: -1 for r in core.robot_names}  # seq of the last scan sent, per robot
        self.last_cmd_t = {r: 0.0 for r in core.robot_names}
        self.watchdog_stops = {r: 0 for r in core.robot_names}
        self._tick = 0
        self.last_scan: dict[str, LaserScan] = {}
        # with odometry noise the node also publishes the true pose, taken at each odometry tick
        # (stamped alike); off, nothing is kept (an in-process run reads the core's state instead)
        self.collect_truth = False
        self.truth: list[tuple[str, Odometry]] = []

    def reset(self, seed: int | None = None, start: Sequence[float] | None = None,
              goal: Sequence[float] | None = None, robot: str | None = None) -> Outgoing:
        """Reset (see SimCore.reset) and return the first odometry and scan of each reset robot."""
        self.core.reset(seed, start, goal, robot)
        whole = robot is None or len(self.core.robots) == 1
        if whole:
            self._tick = 0
        names = self.core.robot_names if whole else [robot]
        for r in names:
            self.last_cmd_t[r] = self.core.t
        return [m for r in names for m in (self._odom(r), self._scan(r))]

    def command(self, robot: str, v: float, w: float) -> None:
        self.core.command(robot, v, w)
        self.last_cmd_t[robot] = self.core.t

    def tick(self) -> Outgoing:
        t = self.core.t
        for r, t_cmd in self.last_cmd_t.items():
            st = self.core.robots[r]
            # moving, or told to: brake (also after a last command of 0, which the drive's own
            # deceleration would take 0.5 s to reach from full speed)
            moving = st.cmd_v != 0.0 or st.cmd_w != 0.0 or st.v != 0.0 or st.w != 0.0
            if t - t_cmd >= self.clock.watchdog - 1e-9 and moving and not st.braking:
                self.core.brake(r)
                self.watchdog_stops[r] += 1
        self.core.advance(self.clock.tick)
        self._tick += 1
        out: Outgoing = [self._odom(r) for r in self.core.robot_names]
        if self._tick % self._ticks_per_scan == 0:
            out += [self._scan(r) for r in self.core.robot_names]
        return out

    def lockstep(self, commands: Mapping[str, tuple[float, float]]) -> Outgoing:
        """Apply each robot's command, then tick until the next scan (one control period)."""
        for r, (v, w) in commands.items():
            self.command(r, v, w)
        out: Outgoing = []
        while True:
            out += self.tick()
            if self._tick % self._ticks_per_scan == 0:
                return out

    def _odom(self, r: str) -> tuple[str, Odometry]:
        if self.collect_truth:
            self.truth.append((r, self.core.ground_truth(r)))
        return r, self.core.odometry(r)

    def _scan(self, r: str) -> tuple[str, LaserScan]:
        self.seq[r] += 1
        msg = self.core.laser_scan(self.core.scan(r), self.seq[r])
        self.last_scan[r] = msg
        return r, msg
