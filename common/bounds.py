"""Semantic bounds on decoded messages: the second line of defence after the codec.

The codec (common/codec.py) guarantees a message is well formed: right types, finite floats, arrays of
the declared dtype under a size bound. It cannot know that a Goal at x = 1e18 is absurd: such a value
is finite, and once it reaches the planner an index computation overflows and the service dies. So a
node that *acts* on a message (goals, maps, replans, paths, odometry, scans, velocity commands)
runs it through a check here first; a violation raises
:class:`BoundsError`, which is a :class:`~common.codec.DecodeError`, so every place that already
counts and drops undecodable payloads (the per-key ``rejected`` counter, logged at most once a
second) counts and drops these too. An ACL can be misconfigured: these checks hold regardless.

Everything here is pure (no zenoh) and every limit lives in :class:`Bounds`, so the numbers are in
one place. Coordinates are checked against an :class:`Area`: the map a node has, or, when it has
none, the square of +-``coord_limit`` metres.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from common.codec import MAX_ARRAY_ELEMENTS, DecodeError
from common.messages import Goal, LaserScan, OccupancyGrid, Odometry, Path, PoseEstimate, Replan, Twist


class BoundsError(DecodeError):
    """A well-formed message whose values are outside what any real run can produce."""


@dataclass(frozen=True)
class Bounds:
    # No shipped world is larger than a few tens of metres; 1e4 m keeps every cell index and every
    # squared distance far inside float64 / int64 at the finest resolution allowed below.
    coord_limit: float = 1e4
    # map_server grids are 0.01-0.1 m; 5 mm is finer than any lidar, 10 m coarser than any use.
    min_resolution: float = 0.005
    max_resolution: float = 10.0
    max_cells: int = 64 * 1024 * 1024  # 64 Mi int8 cells = 64 MB, before the planner's derived maps
    # a replan reports laser hits near the robot: 360 beams x 3 scans is ~1k; 10k leaves room and
    # caps the planner's cost (a 1M-point report cost it 916 MB for 10 s)
    max_obstacles: int = 10_000
    # laser hits may lie a little beyond a map without perimeter walls: up to a lidar range off it
    obstacle_pad: float = 10.0
    max_path_points: int = 100_000  # a plan on a 64 Mi-cell map is far shorter after its post-pass
    stamp_limit: float = 1e9  # s of sim time (31 years): a stamp beyond it is forged or corrupt
    # a scan: 360 beams here, 2k on real 2D lidars; 100k beams is 400 kB, over any real sensor
    max_beams: int = 100_000
    max_range: float = 1e4  # m: range_max and every finite range (real 2D lidars reach 30-100 m)
    # beam angles within one turn either side; the increment at least one turn over max_beams
    max_angle: float = 2 * math.pi
    min_angle_increment: float = 2 * math.pi / 100_000
    # 100x the robot's limits (services/sim/core.py RobotConfig: 0.5 m/s, 1 rad/s): a command or an
    # odometry beyond is forged; within, the sim clips a command to the robot's own limits
    max_speed: float = 50.0  # m/s
    max_turn: float = 100.0  # rad/s
    max_heading: float = 1e6  # rad: a heading is wrapped or at least never wound up this far


BOUNDS = Bounds()


@dataclass(frozen=True)
class Area:
    """An axis-aligned rectangle in metres: where coordinates may lie."""

    xmin: float
    ymin: float
    xmax: float
    ymax: float

    def contains(self, x: float, y: float, pad: float = 0.0) -> bool:
        return (self.xmin - pad <= x <= self.xmax + pad) and (self.ymin - pad <= y <= self.ymax + pad)

    def contains_all(self, pts: np.ndarray, pad: float = 0.0) -> bool:
        if len(pts) == 0:
            return True
        p = np.asarray(pts, np.float64).reshape(-1, 2)
        return bool(np.isfinite(p).all()
                    and p[:, 0].min() >= self.xmin - pad and p[:, 0].max() <= self.xmax + pad
                    and p[:, 1].min() >= self.ymin - pad and p[:, 1].max() <= self.ymax + pad)

    def __str__(self) -> str:
        return f"[{self.xmin:.6g}, {self.ymin:.6g}, {self.xmax:.6g}, {self.ymax:.6g}]"


def default_area(b: Bounds = BOUNDS) -> Area:
    """Where coordinates may lie when a node has no map."""
    return Area(-b.coord_limit, -b.coord_limit, b.coord_limit, b.coord_limit)


def _check_stamp(kind: str, stamp: float, b: Bounds) -> None:
    if not abs(stamp) <= b.stamp_limit:
        raise BoundsError(f"{kind} stamp {stamp:.6g} is beyond +-{b.stamp_limit:.6g} s")


def _check_xy(kind: str, x: float, y: float, area: Area) -> None:
    if not area.contains(x, y):
        raise BoundsError(f"{kind} at ({x:.6g}, {y:.6g}) lies outside the map {area}")


def check_grid(msg: OccupancyGrid, b: Bounds = BOUNDS) -> Area:
    """A map a node may use: sane resolution, cell count and placement. Returns the area it covers."""
    _check_stamp("OccupancyGrid", msg.stamp, b)
    if not b.min_resolution <= msg.resolution <= b.max_resolution:
        raise BoundsError(f"OccupancyGrid resolution {msg.resolution:.6g} m is outside "
                          f"[{b.min_resolution}, {b.max_resolution}] m")
    if msg.width <= 0 or msg.height <= 0 or msg.width * msg.height > b.max_cells:
        raise BoundsError(f"OccupancyGrid of {msg.width} x {msg.height} cells: need 1 to {b.max_cells} cells")
    area = Area(msg.origin_x, msg.origin_y, msg.origin_x + msg.width * msg.resolution,
                msg.origin_y + msg.height * msg.resolution)
    lim = b.coord_limit
    if not (-lim <= area.xmin and area.xmax <= lim and -lim <= area.ymin and area.ymax <= lim):
        raise BoundsError(f"OccupancyGrid covers {area}, beyond +-{lim:.6g} m")
    return area


def check_goal(msg: Goal, area: Area, b: Bounds = BOUNDS) -> None:
    _check_stamp("Goal", msg.stamp, b)
    _check_xy("Goal", msg.x, msg.y, area)


def _check_velocity(kind: str, v: float, w: float, b: Bounds) -> None:
    if not (abs(v) <= b.max_speed and abs(w) <= b.max_turn):
        raise BoundsError(f"{kind} v={v:.6g} m/s, w={w:.6g} rad/s: beyond +-{b.max_speed:g} m/s, "
                          f"+-{b.max_turn:g} rad/s")


def check_odometry(msg: Odometry, area: Area, b: Bounds = BOUNDS) -> None:
    _check_stamp("Odometry", msg.stamp, b)
    _check_xy("Odometry", msg.x, msg.y, area)
    if not abs(msg.theta) <= b.max_heading:
        raise BoundsError(f"Odometry heading {msg.theta:.6g} rad is beyond +-{b.max_heading:g} rad")
    _check_velocity("Odometry", msg.v, msg.w, b)


def check_pose_estimate(msg: PoseEstimate, area: Area, b: Bounds = BOUNDS) -> None:
    """A localiser's pose: sane stamp, inside the area, a bounded heading, a covariance with finite
    entries and no negative variance (a consumer compares its variance with a bound)."""
    _check_stamp("PoseEstimate", msg.stamp, b)
    _check_xy("PoseEstimate", msg.x, msg.y, area)
    if not abs(msg.theta) <= b.max_heading:
        raise BoundsError(f"PoseEstimate heading {msg.theta:.6g} rad is beyond +-{b.max_heading:g} rad")
    cov = np.asarray(msg.cov, np.float64)
    if not (np.isfinite(cov).all() and (np.diag(cov) >= 0).all()):
        raise BoundsError("PoseEstimate covariance must be finite with non-negative variances")


def check_twist(msg: Twist, b: Bounds = BOUNDS) -> None:
    """A velocity command: sane stamp and speeds (the sim then clips it to the robot's limits)."""
    _check_stamp("Twist", msg.stamp, b)
    _check_velocity("Twist", msg.v, msg.w, b)


def check_scan(msg: LaserScan, b: Bounds = BOUNDS) -> None:
    """A scan a node may act on: sane stamp, beam count, angles and ranges. Ranges may be inf or nan
    (no return); every finite one, and range_max, within max_range."""
    _check_stamp("LaserScan", msg.stamp, b)
    n = len(msg.ranges)
    if not 1 <= n <= b.max_beams:
        raise BoundsError(f"LaserScan of {n} beams: need 1 to {b.max_beams}")
    if not (abs(msg.angle_min) <= b.max_angle and abs(msg.angle_max) <= b.max_angle):
        raise BoundsError(f"LaserScan angles [{msg.angle_min:.6g}, {msg.angle_max:.6g}] rad are beyond "
                          f"+-{b.max_angle:.6g} rad")
    if not b.min_angle_increment <= abs(msg.angle_increment) <= b.max_angle:
        raise BoundsError(f"LaserScan angle_increment {msg.angle_increment:.6g} rad: need "
                          f"{b.min_angle_increment:.3g} to {b.max_angle:.6g} rad in magnitude")
    if not 0.0 <= msg.range_min <= msg.range_max <= b.max_range:
        raise BoundsError(f"LaserScan range_min {msg.range_min:.6g}, range_max {msg.range_max:.6g} m: need "
                          f"0 <= range_min <= range_max <= {b.max_range:g} m")
    r = np.asarray(msg.ranges)
    finite = r[np.isfinite(r)]
    # np.maximum.reduce is what .max() ends in, without its Python-level wrapper (~1 us a scan)
    if finite.size and float(np.maximum.reduce(np.abs(finite))) > b.max_range:
        raise BoundsError(f"LaserScan has finite ranges beyond {b.max_range:g} m")


def check_points(kind: str, pts: np.ndarray, area: Area, max_n: int, pad: float = 0.0) -> None:
    n = len(pts)
    if n > max_n:
        raise BoundsError(f"{kind} has {n} points, over the bound {max_n}")
    if not area.contains_all(pts, pad):
        raise BoundsError(f"{kind} has points outside the map {area}" + (f" (+{pad:g} m)" if pad else ""))


def check_replan(msg: Replan, area: Area, b: Bounds = BOUNDS) -> None:
    _check_stamp("Replan", msg.stamp, b)
    _check_xy("Replan", msg.x, msg.y, area)
    check_points("Replan obstacles", msg.obstacles, area, b.max_obstacles, b.obstacle_pad)


def check_path(msg: Path, area: Area, b: Bounds = BOUNDS) -> None:
    _check_stamp("Path", msg.stamp, b)
    check_points("Path", msg.points, area, b.max_path_points)


def check_xy(kind: str, xy: np.ndarray | list[float], area: Area) -> None:
    """An [x, y, ...] vector (a reset's start or goal) inside the area."""
    v = [float(t) for t in xy]
    if len(v) < 2 or not all(math.isfinite(t) for t in v):
        raise BoundsError(f"{kind} must be [x, y, ...] of finite numbers, got {v}")
    _check_xy(kind, v[0], v[1], area)


def pose_blocked(data: np.ndarray, resolution: float, origin: tuple[float, float], x: float, y: float) -> bool:
    """True when (x, y) is off the grid or in an occupied cell (>= 50: occupied in ROS terms).

    A map that puts the robot's own, last reported pose in a wall contradicts what the robot sees:
    either the robot is somewhere else (a sim reset into another world) or the map is wrong.
    """
    col = math.floor((x - origin[0]) / resolution)
    row = math.floor((y - origin[1]) / resolution)
    h, w = data.shape
    if not (0 <= row < h and 0 <= col < w):
        return True
    return int(data[row, col]) >= 50


@dataclass(frozen=True)
class WorldLimits:
    """What a world file (services/sim/world.py) may ask for."""

    coord_limit: float = 1e3  # m: bounds within +-1 km
    resolution: float = 0.05  # m: the map the sim publishes (DESIGN.md section 4)
    # the map must fit one message (common/codec.py MAX_ARRAY_ELEMENTS: 8 Mi cells, e.g. 144 x 144 m),
    # so it is under the planner's 64 Mi-cell bound too
    max_cells: int = MAX_ARRAY_ELEMENTS
    max_obstacles: int = 10_000  # walls + boxes + cylinders
    max_movers: int = 100
    max_waypoints: int = 1_000  # per mover
    max_starts: int = 100
    max_file_bytes: int = 4 * 1024 * 1024  # 10,000 obstacles take under 1 MB of TOML


WORLD_LIMITS = WorldLimits()
