"""An exact 2-D lidar for 2.5-D worlds: the scan of :class:`SimCore` without pybullet's ray test.

Every world here is 2.5-D (services/sim/core.py): boxes and walls are prisms from the floor to
``OBSTACLE_HEIGHT``; cylinders, round movers and robots are spheres centred in the lidar plane
``PLANE_Z``. That plane cuts each shape in exactly its 2-D footprint (a rotated rectangle, or a circle
of the shape's radius), so a beam in the plane hits what its 2-D ray hits, and the scan is a 2-D
problem with a closed-form answer per beam and shape:

- a box (walls and the perimeter are boxes too): the slab method in the box's own frame. Per axis the
  beam is inside the slab |local| <= h between a near and a far distance; it is inside the box between
  the larger near distance (the entry) and the smaller far one (the exit). This is the ray-segment test
  against the box's four edges, two parallel edges at a time;
- a circle: the smaller root of |c + t d - C|^2 = R^2.

pybullet's ray-test conventions are kept, so both casters give the same numbers: a beam runs from
``r0`` (just outside the own body) to ``range_max``; a shape whose interior holds the beam's start is
not seen (pybullet reports no hit from inside a convex shape, it only sees entries); a range is the
distance from the robot centre.

The static geometry is packed into arrays once per world; movers and other robots are written into
their rows before each cast. All beams against all shapes is then one dense [beams, shapes]
computation (a few dozen numpy calls whatever the number of shapes), after dropping the shapes that
lie out of range or behind a fan of at most 180 degrees.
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


class Lidar2D:
    """Casts one robot's beams against the statics, the movers and the other robots of a world.

    ``angles`` are the beam angles in the robot frame; ``r0`` is where a beam starts (from the robot
    centre) and ``range_max`` where it ends. ``movers`` are the movers' shapes (box or cylinder) in
    world order; their positions are given per cast. ``n_others`` robots of ``robot_radius`` (the
    other robots of a multi-robot world) are given per cast too.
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
        # box edges: the statics' first, then the box movers' (whose offsets and ends move per cast)
        all_boxes = boxes + [movers[i] for i in self._mover_box]  # type: ignore[misc]
        self._n, self._reach, self._ends_local = _edges(all_boxes)
        self._ne_static = 4 * len(boxes)
        self._off = self._reach.copy()
        self._ends = self._ends_local.copy()
        self._move_edges(0, np.array([(b.cx, b.cy) for b in all_boxes], np.float64).reshape(-1, 2))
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

    def _move_edges(self, first: int, centres: np.ndarray) -> None:
        """Put the boxes whose edges start at edge ``first`` at ``centres`` [boxes, 2]."""
        c4 = np.repeat(centres, 4, axis=0)  # each box's centre, once per edge
        self._off[first:] = self._reach[first:] + (self._n[first:] * c4).sum(axis=1)
        self._ends[first:] = self._ends_local[first:] + c4[:, None, :]

    # ------------------------------------------------------------------ per cast
    def _place(self, movers_xy: Sequence[tuple[float, float]], others_xy: Sequence[tuple[float, float]]) -> None:
        if self._mover_box:
            self._move_edges(self._ne_static, np.array([movers_xy[i] for i in self._mover_box], np.float64))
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
        ct, st = math.cos(theta), math.sin(theta)
        d = np.array([[ct, -st], [st, ct]]) @ self._dirs  # [2, beams]: world-frame directions
        t = self._edges_hit(x, y, ct, st, d) if self._off.size else np.full(d.shape[1], _NO_HIT)
        if self._cR2.size:
            np.minimum(t, self._circles_hit(x, y, d), out=t)
        t[t > self.range_max] = _NO_HIT
        return t

    def _edges_hit(self, x: float, y: float, ct: float, st: float, d: np.ndarray) -> np.ndarray:
        """Nearest box entry per beam (inf if none): ray-segment tests against the box edges that face
        the robot, all beams x all such edges at once.

        A beam from outside a convex box enters it through an edge whose outward normal faces the
        robot centre, so only those (one or two per box) are tested; a box around the robot centre
        has none (pybullet does not see a shape from inside either). A beam d hits such an edge iff
        it points into the wedge between the edge's ends a, b (cross(a, d) >= 0 and cross(d, b) >= 0),
        at t = gap / (d . -n), gap being the robot centre's distance from the edge's line."""
        c = np.array([x, y])
        gap = self._n @ c - self._off
        rel = self._ends - c  # [edges, 2 ends, 2]
        keep = (gap > 0.0) & (gap <= self.range_max)
        if self._front_only:  # an edge with both ends behind the robot is out of every beam's way
            h = np.array([ct, st])
            keep &= (rel @ h).max(axis=1) > 0.0
        idx = np.flatnonzero(keep)
        if not idx.size:
            return np.full(d.shape[1], _NO_HIT)
        m = idx.size
        a, b = rel[idx, 0], rel[idx, 1]
        w = np.empty((3 * m, 2))
        # rows d . w: 1/t for the line (-n / gap), cross(a, d) = (-a_y, a_x) . d, cross(d, b) = (b_y, -b_x) . d
        np.divide(self._n[idx], -gap[idx, None], out=w[:m])
        w[m:2 * m, 0], w[m:2 * m, 1] = -a[:, 1], a[:, 0]
        w[2 * m:, 0], w[2 * m:, 1] = b[:, 1], -b[:, 0]
        u = w @ d  # [3 edges, beams]
        inv_t = u[:m]
        # within the wedge and entered at or after r0 (1/t <= 1/r0: else the start is inside the box)
        ok = (np.minimum(u[m:2 * m], u[2 * m:]) >= 0.0) & (inv_t <= 1.0 / self.r0)
        best = np.where(ok, inv_t, 0.0).max(axis=0)  # the nearest entry has the largest 1/t
        with np.errstate(divide="ignore"):
            return 1.0 / best  # 1/0 = inf: no edge

    def _circles_hit(self, x: float, y: float, d: np.ndarray) -> np.ndarray:
        """Nearest circle entry per beam (inf if none): the smaller root of |c + t d - C|^2 = R^2."""
        q = self._cxy - np.array([x, y])  # circle centres from the robot centre [circles, 2]
        b = q @ d  # [circles, beams]: d . q, the closest approach along the beam
        cq = (q * q).sum(axis=1) - self._cR2
        with np.errstate(invalid="ignore"):
            root = np.sqrt(b * b - cq[:, None])  # NaN where the beam's line misses the circle
        enter = b - root
        # NaN compares False: a miss. An entry before r0 is a circle behind the start or around it
        ok = enter >= self.r0
        hit = np.where(ok, enter, _NO_HIT)
        if (cq < self._inside_cq).any():
            # some circle may hold a beam's start. From inside, pybullet's cast reports a hit at its
            # start (r0) for a beam heading towards the centre and nothing for one heading out; so
            # does this: the start is inside when enter < r0 < leave, and heads inward when r0 < b
            inside = ~ok & (b + root > self.r0) & (b > self.r0)
            hit[inside] = self.r0
        return hit.min(axis=0)
