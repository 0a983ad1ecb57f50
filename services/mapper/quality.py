"""How good a built map is against the true one (both GridMaps on the same 0.05 m lattice). Pure.

- ``iou``: occupied-cell IoU over the *observable* region: the true raster's free cells reachable
  from the start (8-connected) and the one-cell ring round them. A range sensor sees the faces of
  obstacles, never their insides (a rack's core, the outer half of a perimeter wall), so cells a
  laser cannot reach take no part; inside the region every cell counts, so a wall mapped a cell
  off, a thickened or a missing face, and false obstacles in free space all lower it.
- ``iou_all``: the same over the whole raster (insides included), for reference.
- ``explored``: the share of the reachable free cells that the map knows (free or occupied).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from common.grid import FREE, OCCUPIED, UNKNOWN, GridMap


@dataclass(frozen=True)
class MapScores:
    iou: float
    iou_all: float
    explored: float
    reachable_m2: float
    known_m2: float


def on_lattice(built: GridMap, like: GridMap) -> np.ndarray:
    """``built``'s data on ``like``'s cells (unknown where ``built`` does not reach)."""
    res = like.resolution
    if abs(built.resolution - res) > 1e-9:
        raise ValueError(f"resolutions differ: {built.resolution} vs {res}")
    dc = int(round((built.origin[0] - like.origin[0]) / res))
    dr = int(round((built.origin[1] - like.origin[1]) / res))
    out = np.full(like.data.shape, UNKNOWN, np.int8)
    h, w = like.data.shape
    bh, bw = built.data.shape
    r0, r1 = max(dr, 0), min(dr + bh, h)
    c0, c1 = max(dc, 0), min(dc + bw, w)
    if r0 < r1 and c0 < c1:
        out[r0:r1, c0:c1] = built.data[r0 - dr:r1 - dr, c0 - dc:c1 - dc]
    return out


def reachable_free(truth: GridMap, start_xy: tuple[float, float]) -> np.ndarray:
    free = truth.data == FREE
    labels, _ = ndimage.label(free, np.ones((3, 3), bool))
    r, c = truth.world_to_cell(start_xy[0], start_xy[1])
    lab = labels[int(r), int(c)] if truth.in_bounds(r, c) else 0
    return labels == lab if lab else np.zeros_like(free)


def observable(reach: np.ndarray) -> np.ndarray:
    """The cells ``iou`` counts: the reachable free cells and the one-cell ring round them."""
    return ndimage.binary_dilation(reach, np.ones((3, 3), bool))


def score_map(built: GridMap, truth: GridMap, start_xy: tuple[float, float]) -> MapScores:
    data = on_lattice(built, truth)
    reach = reachable_free(truth, start_xy)
    region = observable(reach)
    m_occ, t_occ = data == OCCUPIED, truth.data == OCCUPIED

    def iou(mask: np.ndarray) -> float:
        a, b = m_occ & mask, t_occ & mask
        union = int((a | b).sum())
        return float((a & b).sum()) / union if union else 1.0

    cell = truth.resolution ** 2
    n_reach = int(reach.sum())
    known = int((reach & (data != UNKNOWN)).sum())
    return MapScores(iou=iou(region), iou_all=iou(np.ones_like(region)),
                     explored=known / n_reach if n_reach else 0.0,
                     reachable_m2=n_reach * cell, known_m2=known * cell)
