"""The 2-D lidar (services/sim/lidar2d.py) against pybullet's rayTestBatch, and against the geometry.

pybullet's ray test is itself exact only to 1 mm: its convex cast stops once the ray point is within
1 mm of a shape (btGjkConvexCast), so it reports a surface up to 1 mm early, and a beam that grazes a
circle or clips a corner by less than that may or may not hit. "Agree" therefore means, per beam:
both give no return, or the ranges are within 1 mm, or pybullet's range lies between the exact ranges
of the same world with every shape grown by 1 mm and shrunk by 1 mm (pybullet saw the surface to
within 1 mm; near tangency that can move the range by centimetres). The exactness of the 2-D cast is
tested on its own, against ``world.signed_distance``.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Iterator, Sequence

import numpy as np
import pytest

from services.sim.core import LidarConfig, SimCore, lidar_noise
from services.sim.env import AgvNavEnv, RewardConfig
from services.sim.lidar2d import Lidar2D
from services.sim.world import (
    BoxShape,
    CylinderShape,
    Mover,
    Shape,
    World,
    WorldError,
    list_worlds,
    load_world,
    parse_world,
    signed_distance,
)

TOL = 1e-3  # m: the agreement asked for, and pybullet's own surface tolerance
PB = LidarConfig(noise_std=0.0, dropout=0.0, caster="pybullet")
FAST = LidarConfig(noise_std=0.0, dropout=0.0, caster="fast")
RADIUS = 0.2


def grown(s: Shape, e: float) -> Shape:
    if isinstance(s, CylinderShape):
        return CylinderShape(s.cx, s.cy, s.radius + e)
    return BoxShape(s.cx, s.cy, s.hx + e, s.hy + e, s.yaw)


def moved(s: Shape, x: float, y: float) -> Shape:
    return dataclasses.replace(s, cx=x, cy=y)


def random_world(rng: np.random.Generator, name: str = "rand") -> World:
    """A world from the TOML schema: walls, yawed boxes, cylinders, box and cylinder movers."""
    w, h = rng.uniform(3.0, 9.0, 2)
    x0, y0 = -w / 2, -h / 2
    raw: dict = {"name": name, "bounds": [x0, y0, x0 + w, y0 + h], "perimeter": bool(rng.random() < 0.8),
                 "wall": [], "box": [], "cylinder": [], "mover": []}

    def pt(margin: float) -> list[float]:
        return [float(rng.uniform(x0 + margin, x0 + w - margin)), float(rng.uniform(y0 + margin, y0 + h - margin))]

    for _ in range(rng.integers(0, 5)):
        a, b = np.array(pt(0.3)), np.array(pt(0.3))
        if np.hypot(*(b - a)) > 0.2:
            raw["wall"].append({"from": a.tolist(), "to": b.tolist(), "thickness": float(rng.uniform(0.05, 0.3))})
    for _ in range(rng.integers(0, 6)):
        raw["box"].append({"center": pt(0.8), "size": rng.uniform(0.1, 1.0, 2).tolist(),
                           "yaw": float(rng.uniform(-math.pi, math.pi))})
    for _ in range(rng.integers(0, 5)):
        raw["cylinder"].append({"center": pt(0.6), "radius": float(rng.uniform(0.05, 0.5))})
    for _ in range(rng.integers(0, 4)):
        wps = [pt(0.8) for _ in range(rng.integers(1, 4))]
        mover = {"waypoints": wps, "speed": float(rng.uniform(0.0, 0.8)), "mode": str(rng.choice(["pingpong", "loop"]))}
        if rng.random() < 0.5:
            mover |= {"shape": "box", "size": rng.uniform(0.2, 0.8, 2).tolist(), "yaw": float(rng.uniform(-3, 3))}
        else:
            mover |= {"shape": "cylinder", "radius": float(rng.uniform(0.1, 0.4))}
        raw["mover"].append(mover)
    for _ in range(200):  # a start the parser accepts (clear of every static shape by the robot radius)
        try:
            return parse_world(raw | {"start": pt(0.3) + [0.0]}, f"<{name}>")
        except WorldError:
            continue
    return random_world(rng, name)


def compose(worlds: Sequence[World], pitch: float) -> tuple[World, list[tuple[float, float]]]:
    """Several worlds in one, each shifted onto its own square of a grid with the given pitch: far
    enough apart that no beam reaches a neighbour, so one pybullet client serves them all."""
    statics: list[Shape] = []
    movers: list[Mover] = []
    offsets = []
    side = math.ceil(math.sqrt(len(worlds)))
    for k, w in enumerate(worlds):
        ox, oy = (k % side) * pitch - (w.bounds[0] + w.bounds[2]) / 2, (k // side) * pitch - (w.bounds[1] + w.bounds[3]) / 2
        offsets.append((ox, oy))
        statics += [moved(s, s.cx + ox, s.cy + oy) for s in w.statics]
        movers += [Mover(moved(m.shape, m.shape.cx + ox, m.shape.cy + oy),
                         tuple((px + ox, py + oy) for px, py in m.waypoints), m.speed, m.mode) for m in w.movers]
    span = (side + 1) * pitch
    first = worlds[0]
    start = (first.start[0] + offsets[0][0], first.start[1] + offsets[0][1], 0.0)
    return World("composed", "<composed>", (-pitch, -pitch, span, span), start, tuple(statics), tuple(movers)), offsets


def clear_of(shapes: Sequence[Shape], x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Distance from each point to the nearest shape (negative inside one)."""
    out = np.full(np.shape(x), np.inf)
    for sh in shapes:
        np.minimum(out, signed_distance(sh, x, y), out=out)
    return out


def free_pose(w: World, rng: np.random.Generator, offset: tuple[float, float] = (0.0, 0.0),
              near: bool = False) -> tuple[float, float, float]:
    """A pose the sim accepts (clear of the statics by the robot radius); with ``near``, within 5 mm
    more of a shape, so that some beams start inside it (rays start 5 mm outside the body)."""
    xmin, ymin, xmax, ymax = w.bounds
    near = near and bool(w.statics)
    for _ in range(100):
        k = 256
        if near:  # candidates just off random shapes' boundaries
            gap = RADIUS + rng.uniform(1e-5, 0.005, k)
            x, y = np.empty(k), np.empty(k)
            for i, j in enumerate(rng.integers(len(w.statics), size=k)):
                sh = w.statics[j]
                if isinstance(sh, CylinderShape):
                    phi = rng.uniform(-math.pi, math.pi)
                    x[i], y[i] = sh.cx + (sh.radius + gap[i]) * math.cos(phi), sh.cy + (sh.radius + gap[i]) * math.sin(phi)
                else:
                    u = float(rng.uniform(-1.0, 1.0))
                    lx, ly = [(sh.hx + gap[i], u * sh.hy), (-sh.hx - gap[i], u * sh.hy),
                              (u * sh.hx, sh.hy + gap[i]), (u * sh.hx, -sh.hy - gap[i])][rng.integers(4)]
                    c, si = math.cos(sh.yaw), math.sin(sh.yaw)
                    x[i], y[i] = sh.cx + lx * c - ly * si, sh.cy + lx * si + ly * c
        else:
            x, y = rng.uniform(xmin, xmax, k), rng.uniform(ymin, ymax, k)
        c = clear_of(w.statics, x, y)
        ok = (c > RADIUS + 1e-6) & (xmin < x) & (x < xmax) & (ymin < y) & (y < ymax)
        if near:
            ok &= c < RADIUS + 0.005
        if ok.any():
            i = int(np.flatnonzero(ok)[0])
            return float(x[i]) + offset[0], float(y[i]) + offset[1], float(rng.uniform(-math.pi, math.pi))
    raise AssertionError(f"{w.name}: no free pose found")


class Bounds:
    """The exact cast of a world, and of the same world grown and shrunk by TOL (the bracket)."""

    def __init__(self, w: World, n_others: int) -> None:
        def caster(e: float) -> Lidar2D:
            return Lidar2D([grown(s, e) for s in w.statics], [grown(m.shape, e) for m in w.movers], FAST.angles(),
                           RADIUS + 0.005, FAST.range_max, n_others, RADIUS + e)

        self.exact, self.lo, self.hi = caster(0.0), caster(TOL), caster(-TOL)
        self.boxes = [s for s in w.statics if isinstance(s, BoxShape)]
        self.box_xy = np.array([(b.cx, b.cy) for b in self.boxes]).reshape(-1, 2)
        self.box_reach = np.array([math.hypot(b.hx, b.hy) for b in self.boxes])
        self.box_movers = [i for i, m in enumerate(w.movers) if isinstance(m.shape, BoxShape)]
        self.movers = w.movers

    def check(self, pb: np.ndarray, core: SimCore, robot: str = "r0") -> tuple[int, int]:
        """Asserts the agreement for one pybullet scan; returns (beams within TOL, beams)."""
        st = core.robots[robot]
        others = [(o.x, o.y) for o in core.robots.values() if o is not st]
        args = (st.x, st.y, st.theta, core.mover_xy, others)
        exact, lo, hi = self.exact.cast(*args), self.lo.cast(*args), self.hi.cast(*args)
        # the grown world's lower bound, for a box: a beam starting within 1 mm of it (either side:
        # pybullet's margin) may be seen at its start
        ang = st.theta + FAST.angles()
        r0 = self.exact.r0
        sx, sy = st.x + r0 * np.cos(ang), st.y + r0 * np.sin(ang)
        near = np.hypot(*(self.box_xy - (st.x, st.y)).T) < self.box_reach + r0 + TOL
        boxes = [b for b, n in zip(self.boxes, near) if n]
        boxes += [moved(self.movers[i].shape, *core.mover_xy[i]) for i in self.box_movers]
        skin = np.zeros(len(ang), bool)
        for b in boxes:
            sd = signed_distance(b, sx, sy)
            skin |= np.abs(sd) <= TOL
        lo = np.where(skin, r0, lo)
        pb = pb.astype(np.float64)
        none = np.isinf(pb) & np.isinf(exact)
        with np.errstate(invalid="ignore"):
            close = np.abs(pb - exact) <= TOL
        within_tol_world = (pb >= lo - 1e-5) & (pb <= hi + 1e-5)
        bad = ~(none | close | within_tol_world)
        assert not bad.any(), (f"{core.world.name} pose {st.pose}: beams {np.flatnonzero(bad)[:8]} "
                               f"pybullet {pb[bad][:4]} exact {exact[bad][:4]} (grown {lo[bad][:4]}, shrunk {hi[bad][:4]})")
        return int((none | close).sum()), len(pb)


def drive(cores: Sequence[SimCore], w: World, rng: np.random.Generator, n: int,
          offset: tuple[float, float] = (0.0, 0.0)) -> Iterator[None]:
    """Puts r0 and r1 of every core at the same n random poses in w (r0 next to a shape every 4th
    time), the movers at random times; yields after each."""
    for i in range(n):
        dt = float(rng.uniform(0.05, 5.0))
        p0, p1 = free_pose(w, rng, offset, near=i % 4 == 3), free_pose(w, rng, offset)
        for core in cores:
            core.advance(dt)  # the robots hold still (zero command); the movers go on
            place(core, "r0", p0)
            if "r1" in core.robots:
                place(core, "r1", p1)
        yield


def place(core: SimCore, robot: str, pose: tuple[float, float, float]) -> None:
    """Moves a robot like ``reset(robot=..., start=pose)`` without its start check: free_pose has
    checked the pose against the shapes around it, and reset would check every shape of a composed
    world again (most of this file's time)."""
    st = core.robots[robot]
    st.x, st.y, st.theta = pose
    st.collided = False
    core._place_robot(st)


def test_casters_agree_on_every_shipped_world():
    rng = np.random.default_rng(0)
    agree = total = 0
    for name in list_worlds():
        w = load_world(name)
        with SimCore(w, robots=("r0", "r1"), lidar=PB) as pb, SimCore(w, robots=("r0", "r1"), lidar=FAST) as fast:
            bounds = Bounds(w, n_others=1)
            for _ in drive((pb, fast), w, rng, 40):
                a, n = bounds.check(pb.scan("r0"), pb)
                agree, total = agree + a, total + n
                # the sim's own fast scan is the exact cast (movers and the other robot included)
                np.testing.assert_array_equal(fast.scan("r0"), bounds.exact.cast(
                    *pb.robots["r0"].pose, pb.mover_xy, [pb.robots["r1"].pose[:2]]).astype(np.float32))
    assert agree / total > 0.99  # outside 1 mm only where a beam grazes a surface


def _composed_check(worlds: list[World], rng: np.random.Generator, poses: int,
                    robots: tuple[str, ...] = ("r0", "r1")) -> tuple[int, int]:
    agree = total = 0
    for k in range(0, len(worlds), 8):
        group = worlds[k:k + 8]
        w, offsets = compose(group, pitch=max(max(g.bounds[2] - g.bounds[0], g.bounds[3] - g.bounds[1]) for g in group) + 25.0)
        with SimCore(w, robots=robots, lidar=PB) as core:
            bounds = Bounds(w, n_others=len(robots) - 1)
            for g, off in zip(group, offsets):
                for _ in drive((core,), g, rng, poses, off):
                    a, n = bounds.check(core.scan("r0"), core)
                    agree, total = agree + a, total + n
    return agree, total


def test_casters_agree_on_random_worlds_with_box_and_round_movers():
    rng = np.random.default_rng(1)
    agree, total = _composed_check([random_world(rng, f"rand{i}") for i in range(48)], rng, poses=5)
    # more grazing beams here (small circles, yawed boxes near the robot) than in the shipped worlds
    assert agree / total > 0.97


def test_casters_agree_on_200_generated_worlds():
    procgen = pytest.importorskip("services.sim.procgen")
    families = procgen.BASE_FAMILIES
    worlds = [procgen.generate(families[i % len(families)], i // len(families), movers=i % 4) for i in range(200)]
    agree, total = _composed_check(worlds, np.random.default_rng(2), poses=3, robots=("r0",))
    assert agree / total > 0.99


def test_every_return_lies_on_a_surface_with_free_space_before_it():
    """Exactness without pybullet: a return is on some shape's boundary (1e-9 m) and the beam is
    outside every shape from r0 up to it; a beam without a return is outside every shape to range_max."""
    rng = np.random.default_rng(3)
    r0, rmax = RADIUS + 0.005, FAST.range_max
    steps = np.arange(r0, rmax, 0.01)
    checked = 0
    for i in range(8):
        w = random_world(rng, f"exact{i}")
        mover_xy = [tuple(rng.uniform(w.bounds[:2], w.bounds[2:])) for _ in w.movers]
        other = free_pose(w, rng)[:2]
        shapes = list(w.statics) + [moved(m.shape, *xy) for m, xy in zip(w.movers, mover_xy)]
        shapes.append(CylinderShape(other[0], other[1], RADIUS))
        caster = Lidar2D(w.statics, [m.shape for m in w.movers], FAST.angles(), r0, rmax, 1, RADIUS)
        for _ in range(3):
            x, y, th = free_pose(w, rng)
            t = caster.cast(x, y, th, mover_xy, [other])
            ang = th + FAST.angles()
            c, s = np.cos(ang), np.sin(ang)
            start_inside = clear_of(shapes, x + r0 * c, y + r0 * s) < 0
            hit = np.isfinite(t) & (t > r0)
            px, py = x + t[hit] * c[hit], y + t[hit] * s[hit]
            on = np.min([np.abs(signed_distance(sh, px, py)) for sh in shapes], axis=0) if hit.any() else np.zeros(0)
            assert (on < 1e-9).all(), f"returns off every surface by {on.max()}"
            # every sample before the return (or to range_max) is outside every shape
            reach = np.where(np.isfinite(t), t, rmax)[:, None]
            gx, gy = x + steps * c[:, None], y + steps * s[:, None]
            before = (steps < reach - 1e-9) & ~start_inside[:, None]
            sd = clear_of(shapes, gx, gy)
            assert (sd[before] > -1e-9).all(), "a beam passed through a shape"
            checked += int(hit.sum())
    assert checked > 3000


def test_beams_starting_inside_a_shape_follow_pybullet():
    """A beam starts 5 mm outside the body, so next to a shape some beams start inside it. pybullet
    then reports a circle at the start (r0) for a beam heading towards its centre and nothing for one
    heading away, and no box seen from inside (beyond its 1 mm margin); the 2-D cast does the same."""
    raw = {"bounds": [-3.0, -3.0, 3.0, 3.0], "perimeter": False, "start": [0.0, 0.0, 0.0],
           "cylinder": [{"center": [0.502, 0.0], "radius": 0.3}],  # 2 mm from the body
           "box": [{"center": [0.0, 0.5015], "size": [2.0, 0.6], "yaw": 0.0}]}  # 1.5 mm from the body
    w = parse_world(raw, "<inside>")
    r0 = RADIUS + 0.005
    with SimCore(w, robots=("r0", "r1"), lidar=PB) as pb, SimCore(w, robots=("r0", "r1"), lidar=FAST) as fast:
        bounds = Bounds(w, n_others=1)
        for th in (0.0, 0.7, math.pi / 2, 2.0, math.pi, -1.3, 1.2):
            for core in (pb, fast):
                core.reset(start=(0.0, 0.0, th))
                core.reset(robot="r1", start=(-2.0, -2.0, 0.0))
            bounds.check(pb.scan(), pb)
            r = fast.scan().astype(np.float64)
            ang = th + FAST.angles()
            sx, sy = r0 * np.cos(ang), r0 * np.sin(ang)
            in_circle = np.hypot(sx - 0.502, sy) < 0.3
            inward = np.cos(ang) * (0.502 - sx) - np.sin(ang) * sy > 0  # d . (centre - start)
            np.testing.assert_array_equal(r[in_circle & inward], np.float32(r0))
            assert (r[in_circle & ~inward] > 0.3).all()
            # from inside the box nothing (nor the box) is seen along the beams that go up into it
            in_box = (sy > 0.2015) & (np.sin(ang) > 0.9)
            assert np.isinf(r[in_box]).all()
            if th == 0.0:  # (a valid pose never has a beam start inside a circle heading out)
                assert (in_circle & inward).sum() >= 2 and in_box.sum() >= 2


def test_noise_and_dropout_are_the_same_for_both_casters():
    noisy = dict(noise_std=0.02, dropout=0.1)
    w = load_world("arena_dynamic")
    cores = [SimCore(w, lidar=LidarConfig(**noisy, caster="pybullet"), seed=4),
             SimCore(w, lidar=LidarConfig(**noisy, caster="fast"), seed=4), SimCore(w, lidar=PB), SimCore(w, lidar=FAST)]
    try:
        for _ in range(5):
            for core in cores:
                core.step(0.3, 0.4)
            a, b, ea, eb = (core.scan().astype(np.float64) for core in cores)
            both = np.isfinite(ea) & np.isfinite(eb)  # both exact casts see something
            # the same beams dropped, and the same noise on the others
            np.testing.assert_array_equal(np.isinf(a)[both], np.isinf(b)[both])
            assert 10 < np.isinf(a)[both].sum() < 80
            kept = both & np.isfinite(a)
            np.testing.assert_allclose((a - ea)[kept], (b - eb)[kept], atol=1e-5)
            assert 0.01 < float((a - ea)[kept].std()) < 0.03
    finally:
        for core in cores:
            core.close()
    # the one sensor model: inf stays inf, returns are clipped at range_min, beyond range_max is inf
    ranges = np.array([np.inf, 0.15, 3.0, 9.9999, 10.5])
    out = lidar_noise(ranges, np.random.default_rng(0), LidarConfig(noise_std=0.0, dropout=0.0), 0.2)
    assert out.dtype == np.float32
    np.testing.assert_array_equal(out, np.array([np.inf, 0.2, 3.0, 9.9999, np.inf], np.float32))


def test_the_caster_is_a_sim_option():
    with pytest.raises(ValueError, match="caster"):
        LidarConfig(caster="gpu")
    assert LidarConfig().caster == "fast"
    e = AgvNavEnv("arena", lidar="pybullet")
    assert e.core.lidar2d is None and e.lidar_cfg.caster == "pybullet"
    e.close()
    e = AgvNavEnv("arena", lidar={"caster": "fast"})
    assert e.core.lidar2d is not None
    e.close()


def test_agv_sim_takes_the_caster():
    from typer.testing import CliRunner

    from services.cli import app

    res = CliRunner().invoke(app, ["sim", "--lidar", "gpu", "--world", "arena"])
    assert res.exit_code == 2 and "--lidar must be fast or pybullet" in res.output, res.output


class EagerCore(SimCore):
    """Moves pybullet's bodies at once, as the sim did before it synced them only where read."""

    def _place_robot(self, st) -> None:
        super()._place_robot(st)
        self._sync_all()

    def _place_movers(self) -> None:
        super()._place_movers()
        self._sync_all()


# a wall ahead of the start and two movers across it: random drives hit all three
SWEPT = {"bounds": [-2.0, -2.0, 2.0, 2.0], "start": [0.0, 0.0, 0.0],
         "box": [{"center": [1.3, 0.0], "size": [0.3, 1.6], "yaw": 0.4}],
         "mover": [{"shape": "cylinder", "radius": 0.3, "waypoints": [[0.5, -1.5], [0.5, 1.5]], "speed": 0.25},
                   {"shape": "box", "size": [0.5, 0.4], "yaw": 0.3, "waypoints": [[-1.5, 0.3], [1.5, 0.3]], "speed": 0.6}]}


def _episodes(caster: str, steps: int) -> list[tuple]:
    # close calls do not end an episode here: only contacts (or the time limit) do
    env = AgvNavEnv(parse_world(SWEPT, "<swept>"), max_steps=80, lidar=caster,
                    reward=RewardConfig(collision_count=10**9))
    rng = np.random.default_rng(5)
    out = [tuple(env.reset(seed=5)[0])]
    for _ in range(steps):
        obs, r, term, trunc, info = env.step(rng.uniform(env.action_space.low, env.action_space.high))
        out.append((tuple(obs), r, term, trunc, info.get("collided_with")))
        if term or trunc:
            out.append(tuple(env.reset()[0]))
    env.close()
    return out


@pytest.mark.parametrize("caster", ["pybullet", "fast"])
def test_bodies_synced_only_where_read_change_no_transition(monkeypatch, caster):
    """A seeded run gives the same transitions whether pybullet's bodies follow every pose at once
    or only before a contact test or a ray test reads them (with the fast caster, only contacts do)."""
    lazy = _episodes(caster, 250)
    monkeypatch.setattr("services.sim.env.SimCore", EagerCore)
    eager = _episodes(caster, 250)
    assert lazy == eager
    hit = {t[4] for t in lazy if len(t) == 5}
    assert {"static", "mover[0]", "mover[1]"} <= hit  # contacts with walls and both movers were in it


def test_the_lidar_plane_cuts_every_shape_in_its_footprint():
    """The 2-D cast assumes the lidar's plane crosses every box (floor to OBSTACLE_HEIGHT) and holds
    the centre of every round shape (spheres at PLANE_Z): a lidar mounted above the boxes, or boxes
    lower than it, would need heights in the cast."""
    from services.sim.core import PLANE_Z, _z
    from services.sim.world import OBSTACLE_HEIGHT

    assert 0.0 < PLANE_Z < OBSTACLE_HEIGHT
    assert _z(CylinderShape(0.0, 0.0, 0.3)) == PLANE_Z
