"""A ROS map_server map (YAML + PGM/PNG) as a sim world: its occupied cells become static boxes.

``agv sim --world site.yaml`` (and ``agv up --world site.yaml``) load the map with
``common.grid.load_map_server`` (trinary, as map_server reads it: thresholds, ``negate``, the image's
top row at the highest y) and hand pybullet and the lidar axis-aligned boxes, not one body per cell:
each row's runs of occupied cells, merged with the same run in the rows above into one rectangle
(:func:`merge_cells`). Free and unknown cells are empty space; the bounds are the map's extent, and
no perimeter is added (the map's own walls bound it).

Starts: the YAML may add ``start: [x, y, theta]`` (map_server ignores keys it does not know). Without
one, and for the robots after the first, the starts are the free cells farthest from any occupied or
unknown cell, at least 1 m apart, facing +x: a fleet fits in any map with room for it.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from common.bounds import WORLD_LIMITS
from common.grid import OCCUPIED, UNKNOWN, GridMap, _parse_simple_yaml, load_map_server
from services.sim.world import ROBOT_RADIUS, BoxShape, World, WorldError, clearance

MAP_SUFFIXES = (".yaml", ".yml")
N_STARTS = 8  # robots a map world has starts for (more: start_for's spot beside the last)
START_SPACING = 1.0  # m between automatic starts


def is_map_path(world: object) -> bool:
    return isinstance(world, (str, Path)) and Path(str(world)).suffix.lower() in MAP_SUFFIXES


def merge_cells(occ: np.ndarray) -> list[tuple[int, int, int, int]]:
    """Rectangles (row0, col0, row1, col1), ends exclusive, that together cover exactly the True
    cells of ``occ`` without overlap: each row's runs, each grown over the rows above while the
    same run (same columns) goes on. A wall along the rows is one box, a solid block one box."""
    occ = np.asarray(occ, bool)
    h, w = occ.shape
    out: list[tuple[int, int, int, int]] = []
    open_: dict[tuple[int, int], int] = {}  # run (c0, c1) -> first row
    for r in range(h + 1):
        runs: set[tuple[int, int]] = set()
        if r < h:
            row = np.concatenate([[False], occ[r], [False]])
            edges = np.flatnonzero(row[1:] != row[:-1])
            runs = set(zip(edges[0::2].tolist(), edges[1::2].tolist(), strict=True))
        for run in [k for k in open_ if k not in runs]:
            out.append((open_.pop(run), run[0], r, run[1]))
        for run in runs:
            open_.setdefault(run, r)
    return sorted(out)


def _starts(grid: GridMap, n: int) -> list[tuple[float, float, float]]:
    """The free cells farthest from anything not free, greedily at least START_SPACING apart."""
    from scipy.ndimage import distance_transform_edt

    free = grid.data == 0
    if not free.any():
        return []
    dist = distance_transform_edt(free) * grid.resolution
    order = np.argsort(-dist, axis=None, kind="stable")
    picked: list[tuple[float, float, float]] = []
    for flat in order[: 200_000]:
        r, c = divmod(int(flat), grid.width)
        if dist[r, c] < ROBOT_RADIUS + grid.resolution:
            break
        x, y = (float(v) for v in grid.cell_to_world(r, c))
        if all(math.hypot(x - px, y - py) >= START_SPACING for px, py, _ in picked):
            picked.append((x, y, 0.0))
            if len(picked) == n:
                break
    return picked


def load_map_world(path: str | Path) -> World:
    """The world of a map_server YAML; WorldError (one line: the file and the problem) on any problem."""
    path = Path(path)
    source = str(path)
    if not path.is_file():
        raise WorldError(f"{source}: map file not found")
    try:
        meta = _parse_simple_yaml(path.read_text())
        grid = load_map_server(path)
    except (ValueError, OSError, UnicodeDecodeError) as e:
        msg = str(e)
        raise WorldError(msg if msg.startswith(source) else f"{source}: {msg}") from None
    lim = WORLD_LIMITS
    xmin, ymin, xmax, ymax = grid.bounds
    if max(abs(v) for v in grid.bounds) > lim.coord_limit:
        raise WorldError(f"{source}: the map spans {[xmin, ymin, xmax, ymax]}, beyond +-{lim.coord_limit:g} m")
    cells = round((xmax - xmin) / lim.resolution) * round((ymax - ymin) / lim.resolution)
    if cells > lim.max_cells:
        raise WorldError(f"{source}: {xmax - xmin:g} x {ymax - ymin:g} m makes a {lim.resolution} m map of "
                         f"{cells} cells, over the bound {lim.max_cells}")
    res, (ox, oy) = grid.resolution, grid.origin
    rects = merge_cells(grid.data == OCCUPIED)
    if len(rects) > lim.max_obstacles:
        raise WorldError(f"{source}: {len(rects)} boxes after merging the occupied cells, over the bound "
                         f"{lim.max_obstacles}")
    statics = tuple(BoxShape(ox + (c0 + c1) * res / 2, oy + (r0 + r1) * res / 2, (c1 - c0) * res / 2,
                             (r1 - r0) * res / 2) for r0, c0, r1, c1 in rects)
    auto = _starts(grid, N_STARTS)
    given = meta.get("start")
    if given is not None:
        if (not isinstance(given, list) or len(given) not in (2, 3)
                or not all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in given)):
            raise WorldError(f"{source}: start: must be [x, y] or [x, y, theta], got {given!r}")
        start = (float(given[0]), float(given[1]), float(given[2]) if len(given) == 3 else 0.0)
        auto = [s for s in auto if math.hypot(s[0] - start[0], s[1] - start[1]) >= START_SPACING]
    elif auto:
        start = auto.pop(0)
    else:
        raise WorldError(f"{source}: no free cell {ROBOT_RADIUS} m clear of obstacles and unknown space for a robot")
    world = World(path.stem, source, (xmin, ymin, xmax, ymax), start, statics, (), tuple(auto[: N_STARTS - 1]))
    x, y, _ = start
    if not (xmin < x < xmax and ymin < y < ymax):
        raise WorldError(f"{source}: start: {[x, y]} lies outside the map {[xmin, ymin, xmax, ymax]}")
    r, c = grid.world_to_cell(x, y)
    if grid.data[int(r), int(c)] == UNKNOWN or clearance(world, x, y) < ROBOT_RADIUS:
        raise WorldError(f"{source}: start: {[x, y]} is in unknown space or within the robot radius "
                         f"({ROBOT_RADIUS} m) of an occupied cell")
    return world
