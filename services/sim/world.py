"""World files (DESIGN.md section 4): TOML -> a validated :class:`World`, and its occupancy grid.

A world is given by name (a file shipped in ``services/sim/worlds/``), by path, as a generated
world ``gen:FAMILY[:seed=N][:key=value...]`` (``services/sim/procgen.py``), or as a ROS map_server
map, ``site.yaml`` (its occupied cells as boxes: ``services/sim/mapworld.py``). Every problem
raises :class:`WorldError` whose message names the file, the entry and the problem, so the CLI can
print it as one line.

Keys (DESIGN.md section 4): ``name``, ``bounds`` = [xmin, ymin, xmax, ymax], ``perimeter`` (walls
0.1 m thick just inside the bounds, default true), ``start`` = [x, y, theta]; tables ``[[wall]]``
(from, to, thickness = 0.1), ``[[box]]`` (center, size, yaw = 0), ``[[cylinder]]`` (center, radius),
``[[mover]]`` (shape "cylinder" with radius | "box" with size and yaw, waypoints, speed = 0.3,
mode "pingpong" | "loop"). One addition: ``starts`` = [[x, y, theta], ...], the starts of robots
r1, r2, ... when several robots share the world (robot 0 uses ``start``). Anything else is an
error, as are zero-length walls, shapes or mover waypoints outside the bounds, and a start within
the robot radius of a static shape.

All static geometry is reduced to two primitives, rotated boxes and cylinders (a wall is a box along
its segment), so the pybullet world, the rasteriser and the geometric checks agree on one shape list.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from common.bounds import WORLD_LIMITS

WORLDS_DIR = Path(__file__).parent / "worlds"
GEN_PREFIX = "gen:"  # a generated world's name: gen:FAMILY[:seed=N][:key=value...] (services/sim/procgen.py)
PERIMETER_THICKNESS = 0.1
OBSTACLE_HEIGHT = 0.5
BOUNDS_TOL = 1e-6


class WorldError(ValueError):
    """A world file that cannot be used; the message is one line: file, entry, problem."""


@dataclass(frozen=True)
class BoxShape:
    """A rotated box: centre, half extents, yaw (rad)."""

    cx: float
    cy: float
    hx: float
    hy: float
    yaw: float = 0.0


@dataclass(frozen=True)
class CylinderShape:
    cx: float
    cy: float
    radius: float


Shape = BoxShape | CylinderShape


@dataclass(frozen=True)
class Mover:
    """A kinematic obstacle moving along its waypoints at constant speed."""

    shape: Shape  # at the first waypoint
    waypoints: tuple[tuple[float, float], ...]
    speed: float
    mode: str  # "pingpong" or "loop"

    def _path(self) -> np.ndarray:
        p = np.asarray(self.waypoints, dtype=np.float64)
        if self.mode == "loop":
            return np.vstack([p, p[:1]])
        return np.vstack([p, p[-2::-1]])  # there and back

    def position(self, t: float) -> tuple[float, float]:
        """Centre at sim time t (a pure function of t, so runs are reproducible)."""
        path = self._path()
        seg = np.linalg.norm(np.diff(path, axis=0), axis=1)
        total = float(seg.sum())
        if total <= 0.0 or self.speed <= 0.0:
            return float(path[0, 0]), float(path[0, 1])
        s = (self.speed * t) % total
        cum = np.concatenate([[0.0], np.cumsum(seg)])
        i = int(min(np.searchsorted(cum, s, side="right") - 1, len(seg) - 1))
        f = (s - cum[i]) / seg[i] if seg[i] > 0 else 0.0
        q = path[i] + f * (path[i + 1] - path[i])
        return float(q[0]), float(q[1])


@dataclass(frozen=True)
class World:
    name: str
    source: str
    bounds: tuple[float, float, float, float]
    start: tuple[float, float, float]
    statics: tuple[Shape, ...]  # perimeter included
    movers: tuple[Mover, ...]
    starts: tuple[tuple[float, float, float], ...] = ()  # extra robots' starts (r1, r2, ...)

    def start_for(self, index: int) -> tuple[float, float, float]:
        """Start of the index-th robot: `start`, then `starts`, then a spot beside the last one."""
        all_starts = (self.start, *self.starts)
        if index < len(all_starts):
            return all_starts[index]
        x, y, th = all_starts[-1]
        return x, y + 0.6 * (index - len(all_starts) + 1), th


# ---------------------------------------------------------------------------- geometry


def signed_distance(shape: Shape, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Signed distance from points to a shape (negative inside), vectorised."""
    if isinstance(shape, CylinderShape):
        return np.hypot(x - shape.cx, y - shape.cy) - shape.radius
    c, s = math.cos(shape.yaw), math.sin(shape.yaw)
    dx, dy = x - shape.cx, y - shape.cy
    lx, ly = np.abs(dx * c + dy * s) - shape.hx, np.abs(-dx * s + dy * c) - shape.hy
    outside = np.hypot(np.maximum(lx, 0.0), np.maximum(ly, 0.0))
    return outside + np.minimum(np.maximum(lx, ly), 0.0)


def shape_aabb(shape: Shape) -> tuple[float, float, float, float]:
    if isinstance(shape, CylinderShape):
        r = shape.radius
        return shape.cx - r, shape.cy - r, shape.cx + r, shape.cy + r
    c, s = abs(math.cos(shape.yaw)), abs(math.sin(shape.yaw))
    ex, ey = shape.hx * c + shape.hy * s, shape.hx * s + shape.hy * c
    return shape.cx - ex, shape.cy - ey, shape.cx + ex, shape.cy + ey


def point_distance(shape: Shape, x: float, y: float) -> float:
    """signed_distance for one point, in plain floats: the same formula without numpy's per-call
    overhead (~50x faster on one point), for checks that loop over shapes."""
    if isinstance(shape, CylinderShape):
        return math.hypot(x - shape.cx, y - shape.cy) - shape.radius
    c, s = math.cos(shape.yaw), math.sin(shape.yaw)
    dx, dy = x - shape.cx, y - shape.cy
    lx, ly = abs(dx * c + dy * s) - shape.hx, abs(-dx * s + dy * c) - shape.hy
    return math.hypot(max(lx, 0.0), max(ly, 0.0)) + min(max(lx, ly), 0.0)


def clearance(world: World, x: float, y: float) -> float:
    """Distance from a point to the nearest static shape (negative inside one)."""
    px, py = np.array([x]), np.array([y])
    return float(min((signed_distance(s, px, py)[0] for s in world.statics), default=math.inf))


# ---------------------------------------------------------------------------- rasterisation


@dataclass(frozen=True)
class Grid:
    """Occupancy grid of the static geometry, ROS conventions: row 0 is the lowest y."""

    data: np.ndarray  # int8 [height, width], 0 free, 100 occupied
    resolution: float
    origin_x: float
    origin_y: float

    @property
    def height(self) -> int:
        return int(self.data.shape[0])

    @property
    def width(self) -> int:
        return int(self.data.shape[1])

    def cell(self, x: float, y: float) -> tuple[int, int]:
        """(row, col) of a world point (may lie outside the grid)."""
        return (int(math.floor((y - self.origin_y) / self.resolution)),
                int(math.floor((x - self.origin_x) / self.resolution)))

    def center(self, row: int | np.ndarray, col: int | np.ndarray) -> tuple[Any, Any]:
        return (self.origin_x + (np.asarray(col) + 0.5) * self.resolution,
                self.origin_y + (np.asarray(row) + 0.5) * self.resolution)


def rasterize(world: World, resolution: float = 0.05) -> Grid:
    """A cell is occupied when a static shape covers its centre's half-cell neighbourhood.

    The test ``signed_distance < resolution / 2`` marks every cell whose centre lies inside a shape
    or within half a cell of it, so a 0.1 m wall is always at least two cells thick and a box with
    edges on cell boundaries covers exactly the cells inside it.
    """
    xmin, ymin, xmax, ymax = world.bounds
    w = int(round((xmax - xmin) / resolution))
    h = int(round((ymax - ymin) / resolution))
    cx = xmin + (np.arange(w) + 0.5) * resolution
    cy = ymin + (np.arange(h) + 0.5) * resolution
    occ = np.zeros((h, w), dtype=bool)
    half = resolution / 2 - 1e-9
    for s in world.statics:
        x0, y0, x1, y1 = shape_aabb(s)
        c0 = max(int(math.floor((x0 - xmin) / resolution)) - 1, 0)
        c1 = min(int(math.ceil((x1 - xmin) / resolution)) + 1, w)
        r0 = max(int(math.floor((y0 - ymin) / resolution)) - 1, 0)
        r1 = min(int(math.ceil((y1 - ymin) / resolution)) + 1, h)
        if c0 >= c1 or r0 >= r1:
            continue
        # a row and a column broadcast against each other: the same values as a meshgrid, without it
        occ[r0:r1, c0:c1] |= signed_distance(s, cx[None, c0:c1], cy[r0:r1, None]) < half
    return Grid(np.where(occ, 100, 0).astype(np.int8), resolution, xmin, ymin)


# ---------------------------------------------------------------------------- loading

_TOP_KEYS = {"name", "bounds", "perimeter", "start", "starts", "wall", "box", "cylinder", "mover"}
_ENTRY_KEYS = {
    "wall": {"from", "to", "thickness"},
    "box": {"center", "size", "yaw"},
    "cylinder": {"center", "radius"},
    "mover": {"shape", "radius", "size", "yaw", "waypoints", "speed", "mode"},
}


def list_worlds() -> list[str]:
    return sorted(p.stem for p in WORLDS_DIR.glob("*.toml"))


def resolve_world(world: str | Path) -> Path:
    """A shipped name ("arena") or a path to a TOML file."""
    p = Path(world)
    if p.suffix == ".toml" or p.exists() or "/" in str(world):
        if not p.is_file():
            raise WorldError(f"{world}: world file not found")
        return p
    shipped = WORLDS_DIR / f"{world}.toml"
    if not shipped.is_file():
        raise WorldError(f"{world}: no such world (shipped: {', '.join(list_worlds())})")
    return shipped


class _Ctx:
    """Builds error messages: '<file>: <entry>: <problem>'."""

    def __init__(self, source: str) -> None:
        self.source = source

    def err(self, entry: str, problem: str) -> WorldError:
        return WorldError(f"{self.source}: {entry}: {problem}")

    def num(self, entry: str, key: str, value: Any, positive: bool = False, nonneg: bool = False) -> float:
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise self.err(entry, f"'{key}' must be a finite number, got {value!r}")
        if positive and value <= 0:
            raise self.err(entry, f"'{key}' must be > 0, got {value!r}")
        if nonneg and value < 0:
            raise self.err(entry, f"'{key}' must be >= 0, got {value!r}")
        return float(value)

    def vec(self, entry: str, key: str, value: Any, n: int, positive: bool = False) -> tuple[float, ...]:
        if not isinstance(value, list) or len(value) != n:
            raise self.err(entry, f"'{key}' must be a list of {n} numbers, got {value!r}")
        return tuple(self.num(entry, key, v, positive=positive) for v in value)

    def require(self, entry: str, table: dict[str, Any], key: str) -> Any:
        if key not in table:
            raise self.err(entry, f"missing '{key}'")
        return table[key]

    def keys(self, entry: str, table: Any, allowed: set[str]) -> None:
        if not isinstance(table, dict):
            raise self.err(entry, f"must be a table, got {table!r}")
        unknown = sorted(set(table) - allowed)
        if unknown:
            raise self.err(entry, f"unknown key '{unknown[0]}' (allowed: {', '.join(sorted(allowed))})")


def load_world(world: str | Path) -> World:
    """Load and validate a world by name, path or ``gen:`` name; raises WorldError (one line) on any problem.

    This is the one place a world name is resolved (the sim, eval, training, planning and the demo
    all come here), so a generated world works wherever a world is named."""
    if isinstance(world, str) and world.startswith(GEN_PREFIX):
        from services.sim.procgen import load_gen  # imports this module: resolved at call time

        return load_gen(world)
    if Path(str(world)).suffix.lower() in (".yaml", ".yml"):  # a map_server map (services/sim/mapworld.py)
        from services.sim.mapworld import load_map_world

        return load_map_world(world)
    path = resolve_world(world)
    source = str(path)
    try:
        size = path.stat().st_size
        if size > WORLD_LIMITS.max_file_bytes:  # refuse before parsing: 10^6 boxes took 491 s, 11.9 GB
            raise WorldError(f"{source}: {size} bytes, over the bound {WORLD_LIMITS.max_file_bytes} for a world file")
        raw = tomllib.loads(path.read_text())
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as e:
        raise WorldError(f"{source}: not valid TOML: {str(e).splitlines()[0]}") from None
    except OSError as e:
        raise WorldError(f"{source}: cannot read: {e.strerror}") from None
    return parse_world(raw, source, default_name=path.stem)


def parse_world(raw: dict[str, Any], source: str = "<world>", default_name: str = "world") -> World:
    ctx = _Ctx(source)
    ctx.keys("top level", raw, _TOP_KEYS)
    name = raw.get("name", default_name)
    if not isinstance(name, str) or not name:
        raise ctx.err("name", f"must be a non-empty string, got {name!r}")
    xmin, ymin, xmax, ymax = ctx.vec("bounds", "bounds", ctx.require("top level", raw, "bounds"), 4)
    if xmax <= xmin or ymax <= ymin:
        raise ctx.err("bounds", f"need xmin < xmax and ymin < ymax, got {[xmin, ymin, xmax, ymax]}")
    bounds = (xmin, ymin, xmax, ymax)
    _check_size(ctx, raw, bounds)
    perimeter = raw.get("perimeter", True)
    if not isinstance(perimeter, bool):
        raise ctx.err("perimeter", f"must be true or false, got {perimeter!r}")

    statics: list[Shape] = []
    labels: list[str] = []
    if perimeter:
        statics += _perimeter(bounds)
        labels += ["perimeter"] * 4
    for kind in ("wall", "box", "cylinder"):
        entries = raw.get(kind, [])
        if not isinstance(entries, list):
            raise ctx.err(kind, f"must be an array of tables ([[{kind}]])")
        for i, t in enumerate(entries):
            entry = f"{kind}[{i}]"
            ctx.keys(entry, t, _ENTRY_KEYS[kind])
            shape = _static_shape(ctx, kind, entry, t)
            _check_inside(ctx, entry, shape, bounds)
            statics.append(shape)
            labels.append(entry)

    movers = []
    entries = raw.get("mover", [])
    if not isinstance(entries, list):
        raise ctx.err("mover", "must be an array of tables ([[mover]])")
    for i, t in enumerate(entries):
        movers.append(_mover(ctx, f"mover[{i}]", t, bounds))

    start = _start(ctx, "start", raw.get("start", [0.0, 0.0, 0.0]))
    starts_raw = raw.get("starts", [])
    if not isinstance(starts_raw, list):
        raise ctx.err("starts", f"must be a list of [x, y, theta], got {starts_raw!r}")
    starts = tuple(_start(ctx, f"starts[{i}]", s) for i, s in enumerate(starts_raw))
    w = World(name, source, bounds, start, tuple(statics), tuple(movers), starts)
    for entry, (x, y, _) in [("start", start)] + [(f"starts[{i}]", s) for i, s in enumerate(starts)]:
        _check_start(ctx, entry, w, labels, x, y)
    return w


def _check_size(ctx: _Ctx, raw: dict[str, Any], bounds: tuple[float, float, float, float]) -> None:
    """World size and entry counts within WORLD_LIMITS, checked before any entry is built.

    Unbounded, bounds of +-1e9 asked for a 298 GiB raster (a traceback, and `agv up` restarted the
    sim forever) and 10^6 boxes took 491 s and 11.9 GB to load."""
    lim = WORLD_LIMITS
    if max(abs(v) for v in bounds) > lim.coord_limit:
        raise ctx.err("bounds", f"{list(bounds)} reaches beyond +-{lim.coord_limit:g} m")
    xmin, ymin, xmax, ymax = bounds
    cells = round((xmax - xmin) / lim.resolution) * round((ymax - ymin) / lim.resolution)
    if cells > lim.max_cells:
        raise ctx.err("bounds", f"{xmax - xmin:g} x {ymax - ymin:g} m makes a {lim.resolution} m map of {cells} cells, "
                                f"over the bound {lim.max_cells}")
    counts = {kind: len(raw[kind]) for kind in ("wall", "box", "cylinder", "mover", "starts")
              if isinstance(raw.get(kind), list)}
    n_static = counts.get("wall", 0) + counts.get("box", 0) + counts.get("cylinder", 0)
    if n_static > lim.max_obstacles:
        raise ctx.err("top level", f"{n_static} walls, boxes and cylinders, over the bound {lim.max_obstacles}")
    if counts.get("mover", 0) > lim.max_movers:
        raise ctx.err("mover", f"{counts['mover']} movers, over the bound {lim.max_movers}")
    if counts.get("starts", 0) > lim.max_starts:
        raise ctx.err("starts", f"{counts['starts']} starts, over the bound {lim.max_starts}")
    for i, m in enumerate(raw.get("mover", []) if "mover" in counts else []):
        wps = m.get("waypoints") if isinstance(m, dict) else None
        if isinstance(wps, list) and len(wps) > lim.max_waypoints:
            raise ctx.err(f"mover[{i}]", f"{len(wps)} waypoints, over the bound {lim.max_waypoints}")


def _start(ctx: _Ctx, entry: str, value: Any) -> tuple[float, float, float]:
    if isinstance(value, list) and len(value) == 2:
        value = [*value, 0.0]
    x, y, th = ctx.vec(entry, entry.split("[")[0], value, 3)
    return x, y, th


def _perimeter(bounds: tuple[float, float, float, float]) -> list[Shape]:
    """Four walls just inside the bounds, so the grid covers them and nothing lies outside."""
    xmin, ymin, xmax, ymax = bounds
    t = PERIMETER_THICKNESS / 2
    cx, cy = (xmin + xmax) / 2, (ymin + ymax) / 2
    hx, hy = (xmax - xmin) / 2, (ymax - ymin) / 2
    return [BoxShape(cx, ymin + t, hx, t), BoxShape(cx, ymax - t, hx, t),
            BoxShape(xmin + t, cy, t, hy), BoxShape(xmax - t, cy, t, hy)]


def _static_shape(ctx: _Ctx, kind: str, entry: str, t: dict[str, Any]) -> Shape:
    if kind == "wall":
        x0, y0 = ctx.vec(entry, "from", ctx.require(entry, t, "from"), 2)
        x1, y1 = ctx.vec(entry, "to", ctx.require(entry, t, "to"), 2)
        thick = ctx.num(entry, "thickness", t.get("thickness", 0.1), positive=True)
        length = math.hypot(x1 - x0, y1 - y0)
        if length < 1e-6:
            raise ctx.err(entry, f"zero-length wall (from == to == {[x0, y0]})")
        return BoxShape((x0 + x1) / 2, (y0 + y1) / 2, length / 2, thick / 2, math.atan2(y1 - y0, x1 - x0))
    if kind == "box":
        cx, cy = ctx.vec(entry, "center", ctx.require(entry, t, "center"), 2)
        sx, sy = ctx.vec(entry, "size", ctx.require(entry, t, "size"), 2, positive=True)
        yaw = ctx.num(entry, "yaw", t.get("yaw", 0.0))
        return BoxShape(cx, cy, sx / 2, sy / 2, yaw)
    cx, cy = ctx.vec(entry, "center", ctx.require(entry, t, "center"), 2)
    r = ctx.num(entry, "radius", ctx.require(entry, t, "radius"), positive=True)
    return CylinderShape(cx, cy, r)


def _check_inside(ctx: _Ctx, entry: str, shape: Shape, bounds: tuple[float, float, float, float]) -> None:
    x0, y0, x1, y1 = shape_aabb(shape)
    xmin, ymin, xmax, ymax = bounds
    if x0 < xmin - BOUNDS_TOL or y0 < ymin - BOUNDS_TOL or x1 > xmax + BOUNDS_TOL or y1 > ymax + BOUNDS_TOL:
        raise ctx.err(entry, f"extends outside the bounds {list(bounds)} "
                             f"(spans x {x0:.3g}..{x1:.3g}, y {y0:.3g}..{y1:.3g})")


def _mover(ctx: _Ctx, entry: str, t: Any, bounds: tuple[float, float, float, float]) -> Mover:
    ctx.keys(entry, t, _ENTRY_KEYS["mover"])
    kind = t.get("shape", "cylinder")
    if kind not in ("cylinder", "box"):
        raise ctx.err(entry, f"'shape' must be \"cylinder\" or \"box\", got {kind!r}")
    wps = ctx.require(entry, t, "waypoints")
    if not isinstance(wps, list) or len(wps) < 1:
        raise ctx.err(entry, f"'waypoints' must be a list of [x, y], got {wps!r}")
    points = tuple(tuple(ctx.vec(entry, f"waypoints[{i}]", p, 2)) for i, p in enumerate(wps))
    speed = ctx.num(entry, "speed", t.get("speed", 0.3), nonneg=True)
    mode = t.get("mode", "pingpong")
    if mode not in ("pingpong", "loop"):
        raise ctx.err(entry, f"'mode' must be \"pingpong\" or \"loop\", got {mode!r}")
    x, y = points[0]
    shape: Shape
    if kind == "cylinder":
        if "size" in t:
            raise ctx.err(entry, "'size' is for box movers; a cylinder takes 'radius'")
        shape = CylinderShape(x, y, ctx.num(entry, "radius", t.get("radius", 0.25), positive=True))
    else:
        if "radius" in t:
            raise ctx.err(entry, "'radius' is for cylinder movers; a box takes 'size'")
        sx, sy = ctx.vec(entry, "size", ctx.require(entry, t, "size"), 2, positive=True)
        shape = BoxShape(x, y, sx / 2, sy / 2, ctx.num(entry, "yaw", t.get("yaw", 0.0)))
    for i, (px, py) in enumerate(points):
        moved = _moved(shape, px, py)
        try:
            _check_inside(ctx, entry, moved, bounds)
        except WorldError:
            raise ctx.err(entry, f"waypoint {i} {[px, py]} puts the mover outside the bounds {list(bounds)}") from None
    return Mover(shape, points, speed, mode)


def _moved(shape: Shape, x: float, y: float) -> Shape:
    if isinstance(shape, CylinderShape):
        return CylinderShape(x, y, shape.radius)
    return BoxShape(x, y, shape.hx, shape.hy, shape.yaw)


ROBOT_RADIUS = 0.2  # DESIGN.md section 4 (also RobotConfig.radius)


def _check_start(ctx: _Ctx, entry: str, w: World, labels: list[str], x: float, y: float) -> None:
    xmin, ymin, xmax, ymax = w.bounds
    if not (xmin < x < xmax and ymin < y < ymax):
        raise ctx.err(entry, f"{[x, y]} lies outside the bounds {list(w.bounds)}")
    for s, label in zip(w.statics, labels):
        d = point_distance(s, x, y)
        if d < ROBOT_RADIUS:
            where = "inside" if d < 0 else f"within the robot radius ({ROBOT_RADIUS} m) of"
            raise ctx.err(entry, f"{[x, y]} is {where} {label}")
