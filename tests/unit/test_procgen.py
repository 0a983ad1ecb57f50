"""Generated worlds (services/sim/procgen.py): determinism, validity over 1,000 seeds, each family's
parameter ranges measured on the geometry, refusal of bad input, gen: names, benchmark seeds.

Validity is checked independently of the generator's own check: exact signed distances from the
world's shapes at the centres of a 0.05 m lattice, a point free where the robot's disc plus 2.5 cm
clears everything, and 4-connected flood fill, so every point of a path between two free centres
(0.05 m apart) clears the statics by the robot radius."""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest
from scipy import ndimage

from services.sim import procgen as pg
from services.sim.world import (
    ROBOT_RADIUS,
    BoxShape,
    CylinderShape,
    World,
    WorldError,
    load_world,
    point_distance,
    shape_aabb,
    signed_distance,
)

LATTICE = 0.05
NEED = ROBOT_RADIUS + LATTICE / 2  # centre clearance such that the segment to a neighbour clears 0.2 m


def lattice_clearance(world: World, cap: float = NEED + 0.05) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Exact clearance (capped) to the statics at lattice centres: (clear [H, W], xs, ys)."""
    xmin, ymin, xmax, ymax = world.bounds
    xs = xmin + (np.arange(int(round((xmax - xmin) / LATTICE))) + 0.5) * LATTICE
    ys = ymin + (np.arange(int(round((ymax - ymin) / LATTICE))) + 0.5) * LATTICE
    clear = np.full((len(ys), len(xs)), cap)
    for s in world.statics:
        x0, y0, x1, y1 = shape_aabb(s)
        c0, c1 = np.searchsorted(xs, [x0 - cap, x1 + cap])
        r0, r1 = np.searchsorted(ys, [y0 - cap, y1 + cap])
        if c0 < c1 and r0 < r1:
            d = signed_distance(s, xs[None, c0:c1], ys[r0:r1, None])
            np.minimum(clear[r0:r1, c0:c1], d, out=clear[r0:r1, c0:c1])
    return clear, xs, ys


def reachable_from_start(world: World) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    clear, xs, ys = lattice_clearance(world)
    labels, _ = ndimage.label(clear >= NEED)  # 4-connected
    r, c = int(np.argmin(abs(ys - world.start[1]))), int(np.argmin(abs(xs - world.start[0])))
    assert labels[r, c], f"{world.name}: the start's lattice point is not free"
    return labels == labels[r, c], xs, ys


def on_lattice(mask: np.ndarray, xs: np.ndarray, ys: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Whether each point's nearest lattice centre (or a 4-neighbour: a goal is a 5 cm cell centre,
    the lattice is the same grid) lies in the mask."""
    c = np.clip(np.searchsorted(xs, pts[:, 0]) - 1, 0, len(xs) - 1)
    r = np.clip(np.searchsorted(ys, pts[:, 1]) - 1, 0, len(ys) - 1)
    hits = np.zeros(len(pts), bool)
    for dr, dc in ((0, 0), (0, 1), (1, 0), (1, 1), (0, -1), (-1, 0)):
        rr, cc = np.clip(r + dr, 0, len(ys) - 1), np.clip(c + dc, 0, len(xs) - 1)
        near = (abs(xs[cc] - pts[:, 0]) <= LATTICE) & (abs(ys[rr] - pts[:, 1]) <= LATTICE)
        hits |= near & mask[rr, cc]
    return hits


def exact_clearance(world: World, x: float, y: float) -> float:
    return min(point_distance(s, float(x), float(y)) for s in world.statics)


def own_statics(world: World) -> tuple:
    return world.statics[4:]  # the first four are the perimeter


# ---------------------------------------------------------------------------- determinism


@pytest.mark.parametrize("family", pg.FAMILIES)
def test_same_seed_same_world_other_seed_other_world(family):
    pg._generate.cache_clear()
    a = [pg.generate(family, s, movers=2) for s in range(6)]
    pg._generate.cache_clear()  # built again from nothing, not read from the cache
    b = [pg.generate(family, s, movers=2) for s in range(6)]
    assert a == b
    assert len({w.statics for w in a}) == 6  # the layouts differ, not only the movers
    assert pg.generate(family, 3) != pg.generate(family, 3, movers=1)


def test_movers_do_not_change_the_layout_and_a_given_parameter_keeps_the_seed():
    still, moving = pg.generate("warehouse", 5), pg.generate("warehouse", 5, movers=3)
    assert still.statics == moving.statics and len(moving.movers) == 3 and not still.movers
    a, b = pg.generate_info("warehouse", 5), pg.generate_info("warehouse", 5, aisle=1.5)
    assert b.params.aisle == 1.5 and dataclasses.replace(a.params, aisle=1.5) == b.params


def test_mixed_is_a_family_chosen_by_the_seed():
    chosen = {pg.generate_info("mixed", s).family for s in range(24)}
    assert chosen == set(pg.BASE_FAMILIES)
    g = pg.generate_info("mixed", 7)
    assert g.world.statics == pg.generate(g.family, 7).statics and g.world.name == "gen:mixed:seed=7"


# ---------------------------------------------------------------------------- validity


def _check_world(i: int) -> None:
    """The i-th of the 1,000 pairs: start clear of every shape, goals drawn by valid_goals reachable
    by the robot, movers away from the start and on free space."""
    families = pg.FAMILIES
    family = families[i % len(families)]
    seed = int(i * 7919 % 10_000) if i % 10 else pg.BENCHMARK_SEED_MIN + i
    g = pg.generate_info(family, seed, movers=i % 5)
    w = g.world
    sx, sy, _ = w.start
    assert exact_clearance(w, sx, sy) >= pg.START_CLEARANCE - 1e-9, g.name
    assert g.reachable >= pg.MIN_REACHABLE, g.name
    mask, xs, ys = reachable_from_start(w)
    goals = pg.valid_goals(w, 4, np.random.default_rng(i))
    assert on_lattice(mask, xs, ys, goals).all(), (g.name, goals[~on_lattice(mask, xs, ys, goals)])
    for m in w.movers:  # movers never come near the start, and run through free space
        path = np.asarray(m.waypoints)
        assert np.hypot(*(path - [sx, sy]).T).min() >= ROBOT_RADIUS + m.shape.radius, g.name
        assert all(exact_clearance(w, x, y) >= m.shape.radius for x, y in m.waypoints), g.name


def _failed_worlds(indices: list[int]) -> list[str]:
    """_check_world on each index: what failed, one line each (a worker's answer, so no raise)."""
    failed = []
    for i in indices:
        try:
            _check_world(i)
        except AssertionError as e:
            failed.append(f"pair {i}: {e}")
    return failed


def test_every_world_is_valid_over_1000_seeds():
    """Start clear of every shape, and goals drawn by valid_goals reachable by the robot, over
    1,000 (family, seed) pairs: the four families and mixed, with 0-4 movers, seeds spread from 0
    up into the benchmark range. Half the pairs are checked in a spawned process while this one
    checks the other half (each pair on its own, so the split changes nothing but the wall time)."""
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    with ProcessPoolExecutor(1, mp_context=multiprocessing.get_context("spawn")) as pool:
        theirs = pool.submit(_failed_worlds, list(range(1, 1000, 2)))
        failed = _failed_worlds(list(range(0, 1000, 2))) + theirs.result(timeout=600)
    assert not failed, failed[:10]


def test_valid_goals_and_starts_are_deterministic_and_keep_their_distance():
    w = pg.generate("office", 4)
    a = pg.valid_goals(w, 50, np.random.default_rng(1), min_distance=3.0)
    b = pg.valid_goals(w, 50, np.random.default_rng(1), min_distance=3.0)
    assert np.array_equal(a, b) and a.shape == (50, 2)
    assert (np.hypot(a[:, 0] - w.start[0], a[:, 1] - w.start[1]) >= 3.0).all()
    starts = pg.valid_starts(w, 20, np.random.default_rng(2))
    mask, xs, ys = reachable_from_start(w)
    assert starts.shape == (20, 3) and on_lattice(mask, xs, ys, starts[:, :2]).all()
    assert all(exact_clearance(w, x, y) >= ROBOT_RADIUS for x, y, _ in starts)
    # a shipped world works too: the goals come from its start's free space
    arena = load_world("arena")
    mask, xs, ys = reachable_from_start(arena)
    assert on_lattice(mask, xs, ys, pg.valid_goals(arena, 20, np.random.default_rng(0))).all()


# ---------------------------------------------------------------------------- parameter ranges


def _boxes(world: World) -> list[BoxShape]:
    return [s for s in own_statics(world) if isinstance(s, BoxShape)]


def test_warehouse_aisles_rows_and_pallets_are_in_range():
    for seed in range(25):
        g = pg.generate_info("warehouse", seed)
        p, w = g.params, g.world
        boxes = set(_boxes(w))
        racks = [BoxShape(cx, cy, L / 2, D / 2) for cx, cy, L, D in g.features["racks"]]
        assert set(racks) <= boxes and len(racks) == p.rows * (p.cross + 1)
        assert all(3.0 <= 2 * r.hx <= 8.0 and 0.5 <= 2 * r.hy <= 1.2 for r in racks)
        # measured: the free gap between neighbouring rack rows, per column of racks
        for cx in {r.cx for r in racks}:
            col = sorted((r for r in racks if r.cx == cx), key=lambda r: r.cy)
            gaps = [(b.cy - b.hy) - (a.cy + a.hy) for a, b in zip(col, col[1:])]
            assert all(abs(gap - p.aisle) < 1e-5 for gap in gaps) and 0.8 <= p.aisle <= 1.6
        assert len(g.features["pallets"]) <= p.pallets <= 6 and 2 <= p.rows <= 6 and 0 <= p.cross <= 2
    for aisle in (0.8, 0.9, 1.0, 1.6):
        g = pg.generate_info("warehouse", 3, aisle=aisle)
        ys = sorted({(cy, D) for _, cy, _, D in g.features["racks"]})
        assert all(abs((b - db / 2) - (a + da / 2) - aisle) < 1e-5 for (a, da), (b, db) in zip(ys, ys[1:]))


def test_clutter_room_size_and_counts_are_in_range():
    for seed in range(25):
        g = pg.generate_info("clutter", seed)
        w = g.world
        xmin, ymin, xmax, ymax = w.bounds
        assert 6.0 <= xmax - xmin <= 10.0 and xmax - xmin == ymax - ymin
        shapes = own_statics(w)
        assert 5 <= len(shapes) <= 20 and len(shapes) == g.params.n
        for s in shapes:
            if isinstance(s, CylinderShape):
                assert 0.1 <= s.radius <= 0.35
            else:
                assert 0.2 <= 2 * s.hx <= 1.0 and 0.2 <= 2 * s.hy <= 1.0
        assert {isinstance(s, BoxShape) and s.yaw != 0.0 for s in shapes} >= {True}
    dense = pg.generate("clutter", 1, size=6, density=0.5)
    assert len(own_statics(dense)) == 18  # round(0.5 * 36), within 5..20
    assert len(own_statics(pg.generate("clutter", 1, n=20))) == 20


def test_corridor_width_turns_junctions_and_dead_ends():
    for seed in range(20):
        g = pg.generate_info("corridor", seed)
        w, width = g.world, g.params.width
        xs, ys = g.features["xs"], g.features["ys"]
        # measured on the shapes: half the width to the walls at the middle of every corridor...
        for (i, j), (k, m) in g.features["edges"]:
            mid = ((xs[i] + xs[k]) / 2, (ys[j] + ys[m]) / 2)
            assert exact_clearance(w, *mid) == pytest.approx(width / 2, abs=1e-5), (g.name, mid)
        # ...and nowhere more room than at a crossing's centre (w / sqrt 2 to the corners)
        clear, _, _ = lattice_clearance(w, cap=1.2)
        assert clear.max() <= width / math.sqrt(2) + 1e-5, (g.name, clear.max(), width)
        assert 0.8 <= width <= 1.5 and abs(exact_clearance(w, *w.start[:2]) - width / 2) < 1e-5
        assert g.features["dead_ends"], g.name
        axes: dict[tuple, set] = {}
        for a, b in g.features["edges"]:
            for n in (tuple(a), tuple(b)):
                axes.setdefault(n, set()).add("x" if a[1] == b[1] else "y")
        assert any(v == {"x", "y"} for v in axes.values()), g.name  # a turn (or a T)
    assert any(pg.generate_info("corridor", s).features["junctions"] for s in range(5))


def test_office_doorways_are_0_8_to_1_0_m_and_join_every_room():
    for seed in range(20):
        g = pg.generate_info("office", seed)
        w = g.world
        assert 8.0 <= w.bounds[2] - w.bounds[0] <= 14.0
        doors = g.features["doors"]
        assert len(doors) == len(g.features["rooms"]) - 1  # one per split: a tree of rooms
        walls = [b for b in _boxes(w) if min(b.hx, b.hy) * 2 == pytest.approx(pg.WALL)]
        for x, y, axis, width in doors:
            assert 0.8 <= width <= 1.0
            # measured: the opening between the two wall pieces on either side of the doorway
            if axis == "y":
                on = [b for b in walls if b.cx == x and b.hx < b.hy]
                above = min(b.cy - b.hy for b in on if b.cy > y)
                below = max(b.cy + b.hy for b in on if b.cy < y)
            else:
                on = [b for b in walls if b.cy == y and b.hy < b.hx]
                above = min(b.cx - b.hx for b in on if b.cx > x)
                below = max(b.cx + b.hx for b in on if b.cx < x)
            assert above - below == pytest.approx(width, abs=1e-5), (g.name, x, y)
        mask, xs, ys = reachable_from_start(w)
        centres = np.array([((x0 + x1) / 2, (y0 + y1) / 2) for x0, y0, x1, y1 in g.features["rooms"]])
        clear_centres = np.array([exact_clearance(w, x, y) >= NEED for x, y in centres])
        assert on_lattice(mask, xs, ys, centres[clear_centres]).all(), g.name
        assert all(min(x1 - x0, y1 - y0) >= g.params.room - 1e-9 for x0, y0, x1, y1 in g.features["rooms"])


@pytest.mark.parametrize("family", pg.BASE_FAMILIES)
def test_movers_count_speed_and_mode_are_in_range(family):
    for seed in range(6):
        n = seed % 5
        w = pg.generate(family, seed, movers=n)
        assert len(w.movers) == n
        assert all(0.2 <= m.speed <= 0.6 and m.mode in ("pingpong", "loop") and 2 <= len(m.waypoints) <= 4
                   for m in w.movers)
    assert {m.speed for m in pg.generate(family, 1, movers=4, speed=0.35).movers} == {0.35}


# ---------------------------------------------------------------------------- bad input


BAD = [
    (("warehouse",), {"aisle": 0.5}, "aisle=0.5 is outside 0.8..1.6"),
    (("warehouse",), {"aisle": 1.7}, "aisle=1.7 is outside 0.8..1.6"),
    (("warehouse",), {"length": 9}, "length=9 is outside 3..8"),
    (("warehouse",), {"rows": 2.5}, "rows must be a whole number"),
    (("clutter",), {"n": 25}, "n=25 is outside 5..20"),
    (("clutter",), {"size": 5}, "size=5 is outside 6..10"),
    (("clutter",), {"n": 6, "density": 0.1}, "give n or density, not both"),
    (("corridor",), {"width": 0.7}, "width=0.7 is outside 0.8..1.5"),
    (("office",), {"door": 1.2}, "door=1.2 is outside 0.8..1"),
    (("office",), {"movers": 5}, "movers=5 is outside 0..4"),
    (("clutter",), {"speed": 0.1}, "speed=0.1 is outside 0.2..0.6"),
    (("clutter",), {"aisle": 1.0}, "unknown parameter 'aisle'"),
    (("mixed",), {"aisle": 1.0}, "unknown parameter 'aisle'"),
    (("forest",), {}, "unknown family 'forest'"),
    (("clutter", -1), {}, "seed must be a whole number"),
]


@pytest.mark.parametrize("args,params,fragment", BAD)
def test_out_of_range_or_unknown_parameters_are_refused_with_one_line(args, params, fragment):
    with pytest.raises(pg.GenError) as e:
        pg.generate(*args, **params)
    assert fragment in str(e.value) and "\n" not in str(e.value)


@pytest.mark.parametrize("name,fragment", [
    ("gen:", "no family"),
    ("gen:warehouse:aisle", "is not key=value"),
    ("gen:warehouse:aisle=wide", "is not a number"),
    ("gen:warehouse:seed=1.5", "seed must be a whole number"),
    ("gen:warehouse:seed=1:seed=2", "'seed' given twice"),
    ("gen:warehouse:aisle=0.3", "aisle=0.3 is outside 0.8..1.6"),
    ("gen:tundra:seed=1", "unknown family 'tundra'"),
])
def test_bad_gen_names_are_world_errors(name, fragment):
    with pytest.raises(WorldError) as e:
        load_world(name)
    assert fragment in str(e.value) and "\n" not in str(e.value)


# ---------------------------------------------------------------------------- names, TOML, seeds


def test_gen_names_are_canonical_and_resolve_to_the_generated_world():
    spec = pg.parse_gen_name("gen:warehouse:pallets=2:aisle=1:seed=12")  # any order, ints for floats
    assert spec.name == "gen:warehouse:seed=12:aisle=1.0:pallets=2" == pg.gen_name("warehouse", 12, pallets=2, aisle=1.0)
    assert load_world("gen:warehouse:seed=12:aisle=1.0") == pg.generate("warehouse", 12, aisle=1.0)
    assert load_world("gen:clutter") == pg.generate("clutter", 0)  # seed 0 unless given
    assert load_world("gen:clutter").name == "gen:clutter:seed=0"


def test_toml_written_and_loaded_again_is_the_same_world(tmp_path):
    for name in ("gen:warehouse:seed=12:aisle=1.0:movers=2", "gen:clutter:seed=3", "gen:corridor:seed=4:movers=1",
                 "gen:office:seed=5", "gen:mixed:seed=9:movers=3"):
        spec = pg.parse_gen_name(name)
        g = pg.generate_info(spec.family, spec.seed, **dict(spec.params))
        path = tmp_path / "w.toml"
        path.write_text(pg.world_to_toml(g))
        back = load_world(str(path))
        assert dataclasses.replace(back, source=g.world.source) == g.world, name


def test_benchmark_seeds_are_refused_for_training():
    first = pg.BENCHMARK_SEED_MIN
    pg.check_training_seed(first - 1)
    assert not pg.is_benchmark_seed(first - 1) and pg.is_benchmark_seed(first)
    with pytest.raises(pg.GenError, match="reserved for the benchmark"):
        pg.check_training_seed(first)
    with pytest.raises(pg.GenError, match="reserved for the benchmark"):
        pg.check_training_world(f"gen:clutter:seed={first + 5}")
    pg.check_training_world("gen:clutter:seed=5")
    pg.check_training_world("arena")
    with pytest.raises(pg.GenError):
        pg.check_training_world("gen:clutter:n=99")


def test_gen_worlds_resolve_in_the_resolvers_the_commands_call(tmp_path):
    """agv eval's scenario loader + world check, agv plan / train global's grid, agv train's env."""
    from services.sim.worldgrid import world_grid
    from services.stack.metrics import load_scenarios

    name = "gen:corridor:seed=2:movers=1"
    grid, start = world_grid(name)
    w = pg.generate("corridor", 2, movers=1)
    assert start == w.start[:2] and grid.width == round((w.bounds[2] - w.bounds[0]) / 0.05)
    goal = pg.valid_goals(w, 1, np.random.default_rng(0))[0]
    f = tmp_path / "s.json"
    f.write_text(json.dumps({"world": name, "time_limit": 5.0,
                             "episodes": [{"start": [*w.start[:2], 0.0], "goal": [float(goal[0]), float(goal[1])], "seed": 0}]}))
    assert load_world(load_scenarios(f).world) == w
