"""Frontier exploration's pure logic (Yamauchi 1997, as explore_lite / m-explore do it): on a
partial trinary map, frontiers are free cells with an unknown 4-neighbour; 8-connected frontier
cells form clusters; the explorer drives to the nearest reachable cluster. No zenoh, no sim.

A cluster's goal is the reachable cell (on the cost map the planner plans on: robot radius + margin
inflation, unknown blocked) within ``view_radius`` of the cluster that is the fewest metres of
shortest path from the robot: the robot need not stand on the frontier to see past it, and a
frontier in a gap narrower than the robot is still looked at from its mouth. Clusters under
``min_cells`` are noise; goals already tried without the frontier going away are left out (the
caller keeps that list). Goals within ``avoid_margin`` of an ``avoid`` disc (the explorer passes the
lanes movers were seen in) are left out too: a robot that stops there to look is in a mover's way.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from common.grid import FREE, UNKNOWN, CostMap, GridMap

_FOUR = np.array([[0, 1, 0], [1, 1, 1], [0, 1, 0]], bool)
_EIGHT = np.ones((3, 3), bool)


@dataclass(frozen=True)
class FrontierConfig:
    min_cells: int = 10          # a cluster smaller than this (0.5 m of frontier) is noise
    view_radius: float = 0.8     # m: a goal may lie this far from its cluster
    robot_radius: float = 0.2
    margin: float = 0.1          # inflation = robot radius + margin (the planner's own may be wider)
    blacklist_radius: float = 0.4  # m: a goal within this of a failed one is not tried again
    min_distance: float = 0.3    # m: goals nearer than this to the robot are skipped (it has looked round)
    max_candidates: int = 200    # goal cells tried per cluster for a line of sight (40 gave up on a
                                 # frontier seen down a narrow gap: gen:corridor width 1.4 ended 26 % explored)
    avoid_margin: float = 0.5    # m a goal keeps from an avoid disc's edge (robot radius + the mover shield's margin + 0.18)


@dataclass(frozen=True)
class Frontier:
    goal: tuple[float, float]    # where to drive (a reachable cell centre)
    centroid: tuple[float, float]
    size: int                    # cells
    distance: float              # m of shortest path from the robot to the goal


def frontier_mask(data: np.ndarray) -> np.ndarray:
    """Free cells with an unknown 4-neighbour."""
    unknown = data == UNKNOWN
    return (data == FREE) & ndimage.binary_dilation(unknown, _FOUR)


def frontiers(grid: GridMap, robot_xy: tuple[float, float], cfg: FrontierConfig = FrontierConfig(),
              blacklist: list[tuple[float, float]] | None = None, cost: CostMap | None = None,
              avoid: np.ndarray | None = None) -> list[Frontier]:
    """Reachable frontier clusters, nearest first; ``avoid``: discs [k, 3] (x, y, radius) goals keep
    ``avoid_margin`` from."""
    mask = frontier_mask(grid.data)
    if not mask.any():
        return []
    labels, n = ndimage.label(mask, _EIGHT)
    cm = cost or CostMap(grid, cfg.robot_radius, cfg.margin, unknown_is_obstacle=True)
    dist = _distance_from(cm, robot_xy)
    if dist is None:
        return []
    reach = np.isfinite(dist)
    k = max(int(math.ceil(cfg.view_radius / grid.resolution)), 1)
    yy, xx = np.mgrid[-k:k + 1, -k:k + 1]
    disk = xx * xx + yy * yy <= k * k
    sizes = ndimage.sum_labels(mask, labels, np.arange(1, n + 1))
    objs = ndimage.find_objects(labels)
    out: list[Frontier] = []
    bl = np.asarray(blacklist or [], np.float64).reshape(-1, 2)
    av = np.zeros((0, 3)) if avoid is None else np.asarray(avoid, np.float64).reshape(-1, 3)
    h, w = mask.shape
    for i, sl in enumerate(objs, start=1):
        if sl is None or sizes[i - 1] < cfg.min_cells:
            continue
        r0, r1 = max(sl[0].start - k, 0), min(sl[0].stop + k, h)
        c0, c1 = max(sl[1].start - k, 0), min(sl[1].stop + k, w)
        sub = labels[r0:r1, c0:c1] == i
        near = ndimage.binary_dilation(sub, disk) & reach[r0:r1, c0:c1]
        if not near.any():
            continue
        d = np.where(near, dist[r0:r1, c0:c1], np.inf)
        rr, cc = np.nonzero(sub)
        cx, cy = grid.cell_to_world(rr.mean() + r0, cc.mean() + c0)
        # candidate goals nearest first, past the blacklisted ones, those too near the robot and
        # those that do not see the cluster (a cell in front of an obstacle, the frontier behind it)
        order = np.argsort(d, axis=None)
        tried = 0
        for idx in order[: int(near.sum())]:
            gr, gc = divmod(int(idx), d.shape[1])
            if d[gr, gc] < cfg.min_distance:
                continue
            gx, gy = grid.cell_to_world(gr + r0, gc + c0)
            if len(bl) and np.min(np.hypot(bl[:, 0] - gx, bl[:, 1] - gy)) < cfg.blacklist_radius:
                continue
            if len(av) and np.min(np.hypot(av[:, 0] - gx, av[:, 1] - gy) - av[:, 2]) < cfg.avoid_margin:
                continue
            tried += 1
            if tried > cfg.max_candidates:
                break
            j = int(np.argmin((rr - gr) ** 2 + (cc - gc) ** 2))
            if not sees(grid.data, (gr + r0, gc + c0), (int(rr[j]) + r0, int(cc[j]) + c0)):
                continue
            out.append(Frontier((float(gx), float(gy)), (float(cx), float(cy)), int(sizes[i - 1]), float(d[gr, gc])))
            break
    out.sort(key=lambda f: f.distance)
    return out


def sees(data: np.ndarray, a: tuple[int, int], b: tuple[int, int]) -> bool:
    """True when the cells from a to b (DDA, both ends included) are all free: b is in view of a."""
    n = max(abs(b[0] - a[0]), abs(b[1] - a[1]))
    if n == 0:
        return True
    t = np.arange(n + 1) / n
    r = np.floor(a[0] + t * (b[0] - a[0]) + 0.5).astype(np.int64)
    c = np.floor(a[1] + t * (b[1] - a[1]) + 0.5).astype(np.int64)
    return bool((data[r, c] == FREE).all())


def _distance_from(cm: CostMap, xy: tuple[float, float]) -> np.ndarray | None:
    """Shortest-path metres from the robot to every cell; a robot inside the inflation (beside a
    wall) starts from the nearest free cell."""
    g = cm.grid
    r, c = g.world_to_cell(xy[0], xy[1])
    r, c = int(r), int(c)
    if not g.in_bounds(r, c) or cm.blocked[r, c]:
        free = np.argwhere(~cm.blocked)
        if not len(free):
            return None
        j = int(np.argmin((free[:, 0] - r) ** 2 + (free[:, 1] - c) ** 2))
        if math.hypot(free[j, 0] - r, free[j, 1] - c) * g.resolution > 1.0:
            return None
        r, c = int(free[j, 0]), int(free[j, 1])
    return cm.distance_field(goal_cell=(r, c))
