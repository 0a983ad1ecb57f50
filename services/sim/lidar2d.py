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
        self._inv_r0 = 1.0 / self.r0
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
        ct, st = math.cos(theta), math.sin(theta)
        d = np.array([[ct, -st], [st, ct]]) @ self._dirs  # [2, beams]: world-frame directions
        t = self._edges_hit(x, y, ct, st, d)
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
        it points into the wedge between the edge's ends a, b (cross(a - c, d) >= 0 and
        cross(d, b - c) >= 0), at t = gap / (d . -n), gap being the robot centre's distance from the
        edge's line; the nearest has the largest 1/t = d . (-n / gap)."""
        q = self._q
        gap = q[0] @ np.array([x, y]) - self._off
        keep = gap > 0.0
        if self._front_only:
            # an edge with both ends behind the robot (a . h and b . h below c . h) is out of every
            # beam's way: with rh = rot(h), a . h = rot(a) . rh and b . h = -(-rot(b)) . rh
            f = q[1:] @ np.array([-st, ct])
            ch = x * ct + y * st
            keep &= (f[0] > ch) | (f[1] < -ch)
        idx = np.flatnonzero(keep)
        if not idx.size:
            return np.full(d.shape[1], _NO_HIT)
        m = idx.size
        w = q[:, idx] - np.array([[[0.0, 0.0]], [[-y, x]], [[y, -x]]])  # [3, m, 2]: -n, rot(a - c), -rot(b - c)
        w[0] /= -gap[idx, None]
        u = w.reshape(3 * m, 2) @ d  # [3 m, beams]: 1/t, cross(a - c, d), cross(d, b - c)
        inv_t = u[:m]
        # within the wedge, and entered at or after r0 (1/t <= 1/r0: else the start is inside the box)
        ok = (np.minimum(u[m:2 * m], u[2 * m:]) >= 0.0) & (inv_t <= self._inv_r0)
        best = np.where(ok, inv_t, 0.0).max(axis=0)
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
