"""`agv map`'s explorer with a mover: it gets out of the way of one driving at it (the sim counts a
mover driving into a robot at rest as a collision), and the cells the mover crossed end free in the
map, not as a trail of obstacles. Odometry and lidar noise on, as `agv map` runs."""

from __future__ import annotations

import numpy as np

from common.grid import FREE, OCCUPIED

# the mover runs through the start: at the look-round turn it comes straight at the robot, which
# without the guard stands turning until it is hit (at 5.4 s); the box gives the matcher a corner
LANE = """
name = "lane"
bounds = [-2.0, -2.5, 2.5, 2.5]
perimeter = true
start = [0.0, 0.0, 0.0]
[[box]]
center = [1.6, 1.3]
size = [0.5, 0.5]
[[mover]]
shape = "cylinder"
radius = 0.2
waypoints = [[0.0, 2.0], [0.0, -2.0]]
speed = 0.3
mode = "pingpong"
"""


def test_explorer_gets_out_of_a_movers_way_and_maps_its_lane_free(tmp_path):
    from services.stack.mapping import ExploreConfig, Explorer

    world = tmp_path / "lane.toml"
    world.write_text(LANE)
    ex = Explorer(str(world), ExploreConfig(max_time=16.0))  # the mover passes the start at ~5 s
    try:
        res = ex.run()
    finally:
        ex.close()
    assert res.outcome != "collision", res.collided_with
    assert res.shielded > 0  # the shield moved it, not luck
    start = np.asarray(res.truth_poses[0][:2])
    assert max(np.hypot(*(np.asarray(p[:2]) - start)) for p in res.truth_poses) > 0.3  # it left the lane
    # the lane the mover ran down past the robot (x = 0, y from 1.0 to -1.0): no ghost obstacle,
    # and seen free
    g = res.grid
    ys = np.arange(-1.0, 1.0, g.resolution)
    r, c = g.world_to_cell(np.zeros_like(ys), ys)
    ok = g.in_bounds(r, c)
    cells = g.data[r[ok].astype(int), c[ok].astype(int)]
    assert ok.all() and not (cells == OCCUPIED).any()
    assert (cells == FREE).mean() > 0.9
    assert res.scores.iou > 0.8


def test_cells_a_mover_stood_in_are_cleared_by_the_free_rays_that_cross_them_later():
    from services.mapper.core import LogOddsGrid, MapperConfig

    cfg = MapperConfig()
    g = LogOddsGrid(cfg, center=(0.0, 0.0), size=6.0)
    angles = np.linspace(-0.3, 0.3, 61)
    wall = np.full(61, 2.0)             # a wall 2 m ahead ...
    mover = wall.copy()
    mover[25:36] = 1.0                   # ... and a mover standing in front of part of it
    for _ in range(30):                  # long enough to be saturated (l_max)
        g.integrate((0.0, 0.0, 0.0), mover, angles)
    r, c = g.cell(1.0 + cfg.hit_depth, 0.0)
    assert g.L[int(r), int(c)] == cfg.l_max
    n = 0
    while g.trinary()[int(r), int(c)] != FREE:  # it has gone: the beams run on to the wall
        g.integrate((0.0, 0.0, 0.0), wall, angles)
        n += 1
        assert n <= 15
    # l_max down to the free threshold at l_free per scan: 13 scans, 1.3 s at the lidar's 10 Hz
    assert n == int(np.ceil((cfg.l_max - cfg.l_free_thresh) / -cfg.l_free))
    assert g.trinary()[g.cell(2.0 + cfg.hit_depth, 0.0)] == OCCUPIED
