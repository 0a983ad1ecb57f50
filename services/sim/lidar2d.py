"""An exact 2-D lidar for 2.5-D worlds: the scan of :class:`SimCore` without pybullet's ray test.

Every world here is 2.5-D (services/sim/core.py): boxes and walls are prisms from the floor to
``OBSTACLE_HEIGHT``; cylinders, round movers and robots are spheres centred in the lidar plane
``PLANE_Z`` (0 < PLANE_Z < OBSTACLE_HEIGHT: a test holds it). That plane cuts each shape in exactly
its 2-D footprint (a rotated rectangle, or a circle of the shape's radius), so a beam in the plane
hits what its 2-D ray hits, and the scan has a closed-form answer per beam and shape:

- a box (walls and the perimeter are boxes too): ray-segment tests against the edges that face the
  robot (a beam from outside enters a convex box through one of them): the beam hits an edge iff it
  points between the edge's two ends, at gap / cos(angle to the normal);
- a circle: the smaller root of |c + t d - C|^2 = R^2.

pybullet's ray-test conventions are kept, so both casters give the same numbers: a beam runs from
``r0`` (just outside the own body) to ``range_max``; a range is the distance from the robot centre;
a beam whose start lies inside a shape sees no box from inside, and sees a circle at r0 if it heads
towards the circle's centre (nothing if it heads out), as pybullet's convex cast does. pybullet itself
places a surface only to within 1 mm (its cast stops once within 1 mm: btGjkConvexCast), which moves
a grazing beam's range by more; tests/unit/test_lidar2d.py holds both to that.

The static geometry is packed into arrays once per world; movers and other robots are written into
their rows before each cast. A cast is then a few dozen numpy calls whatever the number of shapes:
every beam against every edge worth testing (not behind the robot, facing it) and every circle.
:class:`LidarBatch` casts several robots' scans at once, each in its own world.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from services.sim.world import BoxShape, CylinderShape, Shape

_NO_HIT = math.inf


def _edges(boxes: Sequence[BoxShape]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The four edges of each box, as seen from outside: outward normal n [e, 2], offset
    n . p over the edge [e] from the box centre, and the end points a, b [e, 2, 2] (relative to the
    box centre) in the order that puts b counterclockwise of a for any viewer on the outer side."""
    yaw = np.array([b.yaw for b in boxes], np.float64)
    hx = np.array([b.hx for b in boxes], np.float64)
    hy = np.array([b.hy for b in boxes], np.float64)
    c, s = np.cos(yaw), np.sin(yaw)
    # per box: +x, -x, +y, -y faces; their normals, reach along the normal and half-length
    n = np.stack([np.stack([c, s], -1), np.stack([-c, -s], -1), np.stack([-s, c], -1), np.stack([s, -c], -1)], 1)
    reach = np.stack([hx, hx, hy, hy], 1)
    half = np.stack([hy, hy, hx, hx], 1)
    n, reach, half = n.reshape(-1, 2), reach.reshape(-1), half.reshape(-1)
    # t = (ny, -nx) is n turned clockwise: a viewer on the +n side sees r n + h t counterclockwise
    # from r n - h t
    t = np.stack([n[:, 1], -n[:, 0]], 1)
    mid = reach[:, None] * n
    ends = np.stack([mid - half[:, None] * t, mid + half[:, None] * t], 1)
    return n, reach, ends


_ROT = np.array([-1.0, 1.0])  # (v_y, v_x) * _ROT = rot(v)


def _rot(v: np.ndarray) -> np.ndarray:
    """v turned 90 degrees counterclockwise: (-v_y, v_x), so that cross(v, d) = rot(v) . d."""
    return np.stack([-v[..., 1], v[..., 0]], -1)


class Lidar2D:
    """Casts one robot's beams against the statics, the movers and the other robots of a world.

    ``angles`` are the beam angles in the robot frame; ``r0`` is where a beam starts (from the robot
    centre) and ``range_max`` where it ends. ``movers`` are the movers' shapes (box or cylinder) in
    world order; their positions are given per cast. ``n_others`` robots of ``robot_radius`` (the
    other robots of a multi-robot world) are given per cast too.

    Box edges are kept as the rows a cast multiplies the beam directions with: ``_q[0]`` the outward
    normal n, ``_q[1]`` rot(a) and ``_q[2]`` -rot(b) for the end points a, b, and ``_off`` = n . a.
    From a robot at c, rot(a - c) . d = cross(a - c, d) and (-rot(b - c)) . d = cross(d, b - c), so
    one subtraction of rot(c) and one matrix product give every test of every edge.
    """

    def __init__(self, statics: Sequence[Shape], movers: Sequence[Shape], angles: np.ndarray,
                 r0: float, range_max: float, n_others: int = 0, robot_radius: float = 0.2) -> None:
        self.angles = np.asarray(angles, np.float64)
        if self.angles.ndim != 1 or not self.angles.size:
            raise ValueError("angles must be a non-empty 1-D array")
        self.r0, self.range_max = float(r0), float(range_max)
        if not 0.0 < self.r0 < self.range_max:
            raise ValueError(f"need 0 < r0 < range_max, got {r0}, {range_max}")
        # [2, beams]: the beam directions in the robot frame, rotated per cast
        self._dirs = np.stack([np.cos(self.angles), np.sin(self.angles)])
        # a fan within the open front half-plane (LidarConfig's 180 degrees: +-89.75) lets a cast
        # skip every edge that lies behind the robot
        self._front_only = float(np.abs(self.angles).max()) < math.pi / 2
        boxes = [s for s in statics if isinstance(s, BoxShape)]
        circles = [s for s in statics if isinstance(s, CylinderShape)]
        if len(boxes) + len(circles) != len(statics):
            raise TypeError("statics must be BoxShape or CylinderShape")
        self._mover_box = [i for i, m in enumerate(movers) if isinstance(m, BoxShape)]
        self._mover_circle = [i for i, m in enumerate(movers) if isinstance(m, CylinderShape)]
        if len(self._mover_box) + len(self._mover_circle) != len(movers):
            raise TypeError("movers must be BoxShape or CylinderShape")
        # box edges: the statics' (in place) first, then the box movers' (about their centres, moved
        # per cast)
        all_boxes: list[BoxShape] = boxes + [movers[i] for i in self._mover_box]  # type: ignore[misc]
        n, reach, ends = _edges(all_boxes)
        centre4 = np.repeat(np.array([(b.cx, b.cy) for b in boxes] + [(0.0, 0.0)] * len(self._mover_box),
                                     np.float64).reshape(-1, 2), 4, axis=0)
        a, b = ends[:, 0] + centre4, ends[:, 1] + centre4
        self._q = np.stack([n, _rot(a), -_rot(b)])  # [3, edges, 2]
        self._off = reach + (n * centre4).sum(axis=1)
        self._ne_static = 4 * len(boxes)
        self._q_mover = self._q[:, self._ne_static:].copy()  # the box movers' rows about their centres
        self._off_mover = self._off[self._ne_static:].copy()
        self._edge_mover = np.repeat(np.arange(len(self._mover_box)), 4)  # mover box of each mover edge
        self._box_xy = np.zeros((len(self._mover_box), 2))
        # circles: statics, then the round movers, then the other robots
        radii = [c.radius for c in circles] + [movers[i].radius for i in self._mover_circle]  # type: ignore[union-attr]
        radii += [float(robot_radius)] * int(n_others)
        self._cxy = np.zeros((len(radii), 2))
        if circles:
            self._cxy[:len(circles)] = [(c.cx, c.cy) for c in circles]
        R = np.array(radii, np.float64)
        self._cR2 = R * R
        # |q|^2 - R^2 below this: the circle may hold a beam's start (|q + r0 d| < R needs |q| < R + r0)
        self._inside_cq = self.r0 * (self.r0 + 2.0 * R)
        self._nc_static = len(circles)
        self._nc_movers = len(self._mover_circle)
        self.n_others = int(n_others)

    # ------------------------------------------------------------------ per cast
    def _place(self, movers_xy: Sequence[tuple[float, float]], others_xy: Sequence[tuple[float, float]]) -> None:
        if self._mover_box:
            self._box_xy[:] = [movers_xy[i] for i in self._mover_box]
            c = self._box_xy[self._edge_mover]  # [edges, 2]: each mover edge's box centre
            rc = c[:, ::-1] * _ROT  # rot(c)
            k = self._ne_static
            np.add(self._q_mover[1], rc, out=self._q[1, k:])  # rot(a + c) = rot(a) + rot(c)
            np.subtract(self._q_mover[2], rc, out=self._q[2, k:])
            np.add(self._off_mover, (self._q_mover[0] * c).sum(axis=1), out=self._off[k:])
        k = self._nc_static
        if self._mover_circle:
            self._cxy[k:k + self._nc_movers] = [movers_xy[i] for i in self._mover_circle]
        k += self._nc_movers
        if len(others_xy) != self.n_others:
            raise ValueError(f"expected {self.n_others} other robots, got {len(others_xy)}")
        if self.n_others:
            self._cxy[k:] = others_xy

    def cast(self, x: float, y: float, theta: float, movers_xy: Sequence[tuple[float, float]] = (),
             others_xy: Sequence[tuple[float, float]] = ()) -> np.ndarray:
        """Ranges (float64, from the robot centre) of one scan from pose (x, y, theta); inf where a
        beam has no return within [r0, range_max]. No noise: see ``core.lidar_noise``."""
        self._place(movers_xy, others_xy)
        return _finish([self._products(x, y, theta)], self.r0, self.range_max)[0]

    def _products(self, x: float, y: float, theta: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """This robot's share of a cast, its matrix products: [3, m, beams] rows 1/t, cross(a - c, d)
        and cross(d, b - c) for the m box edges worth testing, and for the circles d . q [circles,
        beams], |q|^2 - R^2 and the threshold below which a start may lie inside.

        A beam from outside a convex box enters it through an edge whose outward normal faces the
        robot centre c, so only those (one or two per box) are tested; a box around the robot centre
        has none (pybullet does not see a shape from inside either). A beam d hits such an edge iff
        it points into the wedge between the edge's ends a, b (cross(a - c, d) >= 0 and
        cross(d, b - c) >= 0), at t = gap / (d . -n), gap being c's distance from the edge's line;
        the nearest has the largest 1/t = d . (-n / gap)."""
        ct, st = math.cos(theta), math.sin(theta)
        d = np.array([[ct, -st], [st, ct]]) @ self._dirs  # [2, beams]: world-frame directions
        c = np.array([x, y])
        q = self._q
        if self._off.size:
            gap = q[0] @ c - self._off
            keep = gap > 0.0
            if self._front_only:
                # an edge with both ends behind the robot (a . h and b . h below c . h) is out of
                # every beam's way: with rh = rot(h), a . h = rot(a) . rh and b . h = -(-rot(b)) . rh
                f = q[1:] @ np.array([-st, ct])
                ch = x * ct + y * st
                keep &= (f[0] > ch) | (f[1] < -ch)
            idx = np.flatnonzero(keep)
            w = q[:, idx] - np.array([[[0.0, 0.0]], [[-y, x]], [[y, -x]]])  # -n, rot(a - c), -rot(b - c)
            w[0] /= -gap[idx, None]
            u = (w.reshape(3 * idx.size, 2) @ d).reshape(3, idx.size, d.shape[1])
        else:
            u = np.zeros((3, 0, d.shape[1]))
        qc = self._cxy - c  # circle centres from the robot centre
        return u, qc @ d, (qc * qc).sum(axis=1) - self._cR2, self._inside_cq


class LidarBatch:
    """One cast for several robots, each in its own world (a :class:`Lidar2D` each, sharing the beam
    geometry). Each robot's matrix products are its own (the same operands as a cast of its own, so
    the same bits); all that follows (the tests, the nearest hit per beam) runs once for all of
    them, on their products padded to one array."""

    def __init__(self, casters: Sequence[Lidar2D]) -> None:
        if not casters:
            raise ValueError("need at least one caster")
        first = casters[0]
        for c in casters[1:]:
            if not (np.array_equal(c.angles, first.angles) and c.r0 == first.r0 and c.range_max == first.range_max):
                raise ValueError("every robot's lidar must have the same beams, r0 and range_max")
        self.casters = list(casters)
        self.r0, self.range_max = first.r0, first.range_max

    def cast(self, poses: np.ndarray, movers_xy: Sequence[Sequence[tuple[float, float]]],
             others_xy: Sequence[Sequence[tuple[float, float]]] | None = None,
             robots: Sequence[int] | None = None) -> np.ndarray:
        """[robots, beams] ranges from poses [robots, 3] (x, y, theta), each robot with its world's
        movers (and other robots) where they are now; ``robots`` picks which casters (default all)."""
        which = range(len(self.casters)) if robots is None else robots
        parts = []
        for k, (i, (x, y, th)) in enumerate(zip(which, np.asarray(poses, np.float64).tolist(), strict=True)):
            c = self.casters[i]
            c._place(movers_xy[k], others_xy[k] if others_xy is not None else ())
            parts.append(c._products(x, y, th))
        if not parts:
            return np.zeros((0, self.casters[0].angles.size))
        return _finish(parts, self.r0, self.range_max)


def _finish(parts: Sequence[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]], r0: float, rmax: float) -> np.ndarray:
    """[robots, beams] ranges from each robot's products (Lidar2D._products), padded to one array:
    an edge row of 0 (1/t = 0) and a circle with d . q = 0, |q|^2 - R^2 = 1 (no real root) hit
    nothing. Elementwise, so a robot's ranges do not depend on who else is in the batch."""
    n, beams = len(parts), parts[0][0].shape[2]
    m, k = max(p[0].shape[1] for p in parts), max(p[1].shape[0] for p in parts)
    if n == 1:
        u, b, cq, inside_cq = (a[None] for a in parts[0])
    else:
        u = np.zeros((n, 3, m, beams))
        b = np.zeros((n, k, beams))
        cq = np.ones((n, k))
        inside_cq = np.full((n, k), -np.inf)
        for i, (ui, bi, cqi, ini) in enumerate(parts):
            u[i, :, :ui.shape[1]] = ui
            b[i, :bi.shape[0]] = bi
            cq[i, :cqi.size] = cqi
            inside_cq[i, :ini.size] = ini
    t = np.full((n, beams), _NO_HIT)
    if m:
        inv_t = u[:, 0]
        # within the wedge, and entered at or after r0 (1/t <= 1/r0: else the start is inside the box)
        ok = (np.minimum(u[:, 1], u[:, 2]) >= 0.0) & (inv_t <= 1.0 / r0)
        best = np.where(ok, inv_t, 0.0).max(axis=1)
        with np.errstate(divide="ignore"):
            t = 1.0 / best  # 1/0 = inf: no edge
    if k:
        # circles: the smaller root of |c + t d - C|^2 = R^2, t = b - sqrt(b^2 - cq) with b = d . q
        with np.errstate(invalid="ignore"):
            root = np.sqrt(b * b - cq[..., None])  # NaN where the beam's line misses the circle
        enter = b - root
        # NaN compares False: a miss. An entry before r0 is a circle behind the start or around it
        ok = enter >= r0
        hit = np.where(ok, enter, _NO_HIT)
        if (cq < inside_cq).any():
            # some circle may hold a beam's start. From inside, pybullet's cast reports a hit at
            # its start (r0) for a beam heading towards the centre and nothing for one heading out;
            # so does this: the start is inside when enter < r0 < leave, and heads inward when r0 < b
            inside = ~ok & (b + root > r0) & (b > r0)
            hit[inside] = r0
        np.minimum(t, hit.min(axis=1), out=t)
    t[t > rmax] = _NO_HIT
    return t
