"""Frontier detection and choice on hand-made partial maps; the map scores."""

from __future__ import annotations

import numpy as np

from common.grid import FREE, OCCUPIED, UNKNOWN, GridMap
from services.mapper.frontier import FrontierConfig, frontier_mask, frontiers, sees
from services.mapper.quality import observable, reachable_free, score_map


def test_frontier_cells_are_free_cells_next_to_unknown():
    d = np.full((5, 6), UNKNOWN, np.int8)
    d[1:4, 0:3] = FREE
    d[2, 3] = OCCUPIED
    m = frontier_mask(d)
    # free cells with an unknown 4-neighbour: the free block's rim that touches unknown
    expected = np.zeros_like(m)
    expected[1, 0:3] = expected[3, 0:3] = True
    expected[2, 2] = False  # its right neighbour is occupied, up/down free
    expected[1:4, 2] = True
    expected[2, 2] = False
    assert np.array_equal(m, expected)


def room(w: int = 60, h: int = 40) -> np.ndarray:
    d = np.full((h, w), UNKNOWN, np.int8)
    d[1:h - 1, 1:w - 1] = FREE
    d[0, :] = d[-1, :] = OCCUPIED
    d[:, 0] = d[:, -1] = OCCUPIED
    return d


def test_nearest_reachable_frontier_first_and_walls_block():
    d = room()
    d[:, 30] = OCCUPIED            # a wall splits the room, with a door at rows 12..28 (0.8 m)
    d[12:29, 30] = FREE
    d[5:15, 45:55] = UNKNOWN       # unknown pockets: one in the right half, one in the left
    d[25:35, 5:12] = UNKNOWN
    g = GridMap(d, 0.05, (0.0, 0.0))
    fs = frontiers(g, (0.5, 0.5), FrontierConfig(margin=0.0))
    assert len(fs) == 2
    assert fs[0].centroid[0] < 1.5 < fs[1].centroid[0]  # the left pocket is nearer
    assert fs[0].distance < fs[1].distance
    # closing the door leaves the right pocket unreachable
    d2 = d.copy()
    d2[12:29, 30] = OCCUPIED
    fs2 = frontiers(GridMap(d2, 0.05, (0.0, 0.0)), (0.5, 0.5), FrontierConfig(margin=0.0))
    assert len(fs2) == 1 and fs2[0].centroid[0] < 1.5
    # a blacklisted goal is not offered again: the pocket's next goal, further on, is
    fs3 = frontiers(g, (0.5, 0.5), FrontierConfig(margin=0.0), blacklist=[fs[0].goal])
    assert all(np.hypot(f.goal[0] - fs[0].goal[0], f.goal[1] - fs[0].goal[1]) >= 0.4 for f in fs3)


def test_goal_sees_its_frontier():
    d = room()
    assert sees(d, (10, 10), (10, 40))
    d[5:15, 25] = OCCUPIED
    assert not sees(d, (10, 10), (10, 40))


def test_no_frontier_when_the_map_is_closed():
    g = GridMap(room(), 0.05, (0.0, 0.0))
    assert frontiers(g, (1.0, 1.0)) == []


def test_scores_of_a_perfect_and_a_shifted_map():
    truth = GridMap(room(), 0.05, (0.0, 0.0))
    s = score_map(truth, truth, (1.0, 1.0))
    assert s.iou == 1.0 and s.explored == 1.0
    shifted = GridMap(np.roll(room(), 1, axis=1), 0.05, (0.0, 0.0))
    assert score_map(shifted, truth, (1.0, 1.0)).iou < 0.7
    half = room()
    half[:, 30:] = UNKNOWN
    assert 0.45 < score_map(GridMap(half, 0.05, (0.0, 0.0)), truth, (1.0, 1.0)).explored < 0.55


def test_goals_keep_off_the_avoid_discs():
    d = room()
    d[5:15, 45:55] = UNKNOWN
    g = GridMap(d, 0.05, (0.0, 0.0))
    cfg = FrontierConfig(margin=0.0)
    f0 = frontiers(g, (0.5, 0.5), cfg)[0]
    # a mover's lane through that goal: the cluster's goal moves off the lane by the margin
    lane = np.array([[f0.goal[0], y, 0.2] for y in np.arange(0.2, 1.8, 0.1)])
    fs = frontiers(g, (0.5, 0.5), cfg, avoid=lane)
    assert len(fs) == 1 and abs(fs[0].centroid[0] - f0.centroid[0]) < 1e-9
    assert np.min(np.hypot(lane[:, 0] - fs[0].goal[0], lane[:, 1] - fs[0].goal[1]) - lane[:, 2]) >= cfg.avoid_margin


def test_observable_is_the_reachable_free_cells_and_their_ring() -> None:
    """A 7 x 7 raster: a 1-cell wall round a 5 x 5 room with a solid 3 x 3 block in its middle.
    The reachable free cells are the room's 16-cell ring; the observable region adds the walls and
    the block's outer cells round them, not the block's centre, which a laser never sees."""
    data = np.full((7, 7), OCCUPIED, np.int8)
    data[1:6, 1:6] = FREE
    data[2:5, 2:5] = OCCUPIED
    truth = GridMap(data, 0.05, (0.0, 0.0))
    reach = reachable_free(truth, (0.075, 0.075))  # cell (1, 1)
    assert reach.sum() == 16
    seen = observable(reach)
    assert not seen[3, 3] and seen[2, 2] and seen[0, 0] and seen[6, 3]
    assert seen.sum() == 48  # every cell but the block's centre
