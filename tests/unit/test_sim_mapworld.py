"""agv sim --world site.yaml: a map_server PGM + YAML as static geometry (occupied cells merged into
boxes), its starts, its errors; the sim core's map and lidar on it."""

from __future__ import annotations

import math

import numpy as np
import pytest

from common.grid import load_map_server
from services.sim.mapworld import merge_cells
from services.sim.world import BoxShape, WorldError, load_world, rasterize


def write_map(tmp_path, img: np.ndarray, resolution=0.05, origin=(-1.0, -0.5), extra="", name="site"):
    """A binary PGM (0 = occupied black, 254 free, 205 unknown; row 0 = top) and its YAML."""
    h, w = img.shape
    (tmp_path / f"{name}.pgm").write_bytes(f"P5\n# made by a test\n{w} {h}\n255\n".encode() + img.astype(np.uint8).tobytes())
    y = tmp_path / f"{name}.yaml"
    y.write_text(f"image: {name}.pgm\nresolution: {resolution}\norigin: [{origin[0]}, {origin[1]}, 0.0]\n"
                 f"negate: 0\noccupied_thresh: 0.65\nfree_thresh: 0.196\n{extra}")
    return y


def room(h=40, w=60) -> np.ndarray:
    """A walled room (2 cells thick) with a pillar and an L-shaped wall inside, and an unknown corner."""
    img = np.full((h, w), 254, np.uint8)
    img[:2], img[-2:], img[:, :2], img[:, -2:] = 0, 0, 0, 0
    img[10:16, 20:26] = 0  # a 6 x 6 pillar
    img[25:27, 30:50] = 0  # an L: a row wall ...
    img[18:27, 48:50] = 0  # ... and a column wall
    img[2:6, 2:6] = 205  # unknown
    return img


def cover(rects, shape):
    out = np.zeros(shape, np.int32)
    for r0, c0, r1, c1 in rects:
        out[r0:r1, c0:c1] += 1
    return out


@pytest.mark.parametrize("seed", range(5))
def test_merge_cells_covers_exactly_the_occupied_cells_once(seed):
    occ = np.random.default_rng(seed).random((30, 40)) < 0.3
    rects = merge_cells(occ)
    assert np.array_equal(cover(rects, occ.shape), occ.astype(np.int32))  # every cell once, nothing else
    assert len(rects) < occ.sum()  # merged
    assert merge_cells(np.zeros((3, 3), bool)) == []
    assert merge_cells(np.ones((50, 70), bool)) == [(0, 0, 50, 70)]  # a solid block is one box


def test_a_map_server_map_is_a_world_of_few_boxes_that_rasterises_back_to_the_map(tmp_path):
    y = write_map(tmp_path, room())
    w = load_world(str(y))
    grid = load_map_server(y)
    n_occ = int((grid.data == 100).sum())
    assert all(isinstance(s, BoxShape) and s.yaw == 0 for s in w.statics)
    assert len(w.statics) <= 10 < n_occ  # 4 walls, the pillar, the L (2 boxes): not a body per cell
    assert w.bounds == pytest.approx((-1.0, -0.5, 2.0, 1.5))
    assert w.name == "site" and w.movers == ()
    # the sim's own 0.05 m map of the boxes is the map's occupied cells, cell for cell
    g = rasterize(w, 0.05)
    assert np.array_equal(g.data == 100, grid.data == 100)
    # automatic starts: free, clear of walls and of the unknown corner, 1 m apart
    starts = [w.start_for(i) for i in range(2)]
    assert math.dist(starts[0][:2], starts[1][:2]) >= 1.0
    for x, y_, _ in starts:
        r, c = grid.world_to_cell(x, y_)
        assert grid.data[int(r), int(c)] == 0


def test_the_sim_core_sees_the_map_walls_and_the_other_robot(tmp_path):
    """The pillar spans x 0..0.3, y 0.7..1.0 (image rows 10-15 from the top, columns 20-25)."""
    from services.sim.core import LidarConfig, SimCore

    y = write_map(tmp_path, room(), extra="start: [-0.5, 0.85, 0.0]\n")
    for caster in ("fast", "pybullet"):
        core = SimCore(load_world(str(y)), ("r0", "r1"), lidar=LidarConfig(noise_std=0.0, dropout=0.0, caster=caster))
        try:
            core.reset(0)
            core.reset(0, start=(-0.2, 0.35, 0.0), robot="r1")  # in the open, off r0's forward beam
            assert core.state("r0").pose == pytest.approx((-0.5, 0.85, 0.0))
            rng = core.exact_ranges("r0")
            ang = core.lidar_cfg.angles()
            ahead = int(np.argmin(np.abs(ang)))
            assert rng[ahead] == pytest.approx(0.5, abs=0.03), caster  # the pillar's left face at x = 0
            # the beam toward r1 returns about the distance to it, less its radius
            bearing = math.atan2(0.35 - 0.85, -0.2 + 0.5)
            toward = int(np.argmin(np.abs(ang - bearing)))
            assert rng[toward] == pytest.approx(math.hypot(0.3, 0.5) - 0.2, abs=0.05), caster
        finally:
            core.close()


@pytest.mark.parametrize("edit,needle", [
    (lambda y: y.write_text(y.read_text().replace("image: site.pgm", "image: gone.pgm")), "cannot read"),
    (lambda y: y.write_text(y.read_text().replace("resolution: 0.05\n", "")), "missing 'resolution'"),
    (lambda y: y.write_text(y.read_text() + "start: [0.15, 0.85, 0.0]\n"), "start"),  # inside the pillar
    (lambda y: y.write_text(y.read_text() + "start: [1, oops]\n"), "start"),
    (lambda y: (y.parent / "site.pgm").write_bytes(b"P5\n60 40\n255\n" + b"\0" * 10), "short"),
    (lambda y: y.unlink(), "not found"),
])
def test_bad_maps_are_one_line_world_errors(tmp_path, edit, needle):
    y = write_map(tmp_path, room())
    edit(y)
    with pytest.raises(WorldError, match=needle) as e:
        load_world(str(y))
    assert "\n" not in str(e.value) and "site" in str(e.value)


def test_a_map_with_no_room_for_a_robot_is_refused(tmp_path):
    y = write_map(tmp_path, np.zeros((20, 20), np.uint8))
    with pytest.raises(WorldError, match="no free cell"):
        load_world(str(y))
