"""The mapper's back end: a pose graph over key scans, with loop closure. Pure (numpy + scipy).

What slam_toolbox and Cartographer do on top of scan-to-map matching, in a few hundred lines:

- **Nodes** are key scans, one each ``node_distance`` driven or ``node_angle`` turned. Every scan
  keeps its pose relative to the node before it, so when the nodes move, the whole map can be
  drawn again from every scan at its corrected pose.
- **Sequential edges** tie each node to the one before it: the increment of the mapper's own
  whole-map match (good to a few mm from one node to the next), weighed by that match's point-to-
  line information plus the odometry's, so a direction no surface pins (a corridor's axis) is left
  to the odometry. (No match: the odometry's increment, with the odometry's uncertainty.)
- **Loop edges** tie a node to an old one near it (over ``loop_min_path`` of driving ago) and in
  sight of it (no mapped wall between them: one behind a wall saw that wall's other face, and a
  likelihood field cannot tell the faces apart, so the match would slide by the wall's
  thickness): its scan matched against the scans of the old node and its neighbours alone. A match
  that scores under ``loop_min_score``, lands over ``loop_max_jump`` / ``loop_max_turn`` from the
  prediction or leaves a direction unpinned (its weakest position std over ``loop_max_std``) is
  not used.
- **Optimisation**: Gauss-Newton on SE(2) (Grisetti et al. 2010, "A tutorial on graph-based SLAM",
  eqs. 30-35 for the 2-D error and its Jacobians), the first node held fixed, the normal equations
  sparse (scipy.sparse). The error of an edge (i, j, z) is
      e = t2v(Z^-1 (X_i^-1 X_j)):  e_xy = R_z^T (R_i^T (t_j - t_i) - t_z),  e_th = th_j - th_i - th_z
  and each edge weighs its error by its information matrix; in the second half of the iterations
  the loop edges are also weighed by dynamic covariance scaling (Agarwal et al. 2013), so a loop the
  others disagree with fades. By default it runs once, at the end of a mapping run
  (``Mapper.finalize``), and only when some loop edge disagrees with the poses by
  ``final_residual``: where every loop agrees to a few mm the match tracked the site, and an
  optimisation would only add the loop matches' own noise (1-2 cm, 0.5 degree at worst) to the map.
  ``online`` optimises during the run too, whenever a new loop edge disagrees by
  ``optimize_residual``; on the recorded explorations of issue 17 that did no better, and it moved
  the live pose by centimetres at a time.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy import sparse
from scipy.sparse.linalg import spsolve

Pose = tuple[float, float, float]


@dataclass(frozen=True)
class GraphConfig:
    node_distance: float = 0.3        # m driven between key scans
    node_angle: float = math.radians(20.0)  # ... or turned
    submap_range: float = 6.0         # m: returns past this stay out of the submaps (small grids, fast fields)
    loop_radius: float = 1.5          # m: old nodes this near are loop candidates
    loop_min_path: float = 4.0        # m of driving between a node and a loop candidate
    loop_candidates: int = 5          # the nearest old nodes tried, the first one in sight taken
    loop_submap: int = 3              # the candidate node and this many on each side make its submap
    loop_every: int = 1               # nodes between loop searches
    scans_per_node: int = 0           # scans kept against each node for its submap and for drawing the map again (0: every one, as agv map keeps them)
    loop_min_score: float = 0.55      # the loop match's mean field value
    loop_max_std: float = 0.01        # m: the loop match's position std (its weakest direction) must be under this
    loop_info_scale: float = 1.0      # a loop match's information is worth this share of the ICP's (its score is flat to ~1-2 cm, 0.5 degree)
    loop_max_jump: float = 0.15       # m: a loop match further than this from the prediction is not trusted
    loop_max_turn: float = math.radians(0.6)  # the whole-map match holds the heading to a few tenths of a degree; a loop that turns it more is a poor match
    loop_prior_xy: float = 0.15       # m: the loop match's prior round the prediction (weak: the point is to move it)
    loop_prior_theta: float = math.radians(5.0)
    odom_xy: float = 0.03             # m per m driven: the odometry increment's std (no local match)
    odom_theta: float = math.radians(2.0)  # rad per node
    min_info_std: float = 0.003       # m (and rad): the tightest std an edge may claim
    online: bool = False              # optimise (and redraw) during the run too, not only at the end (Mapper.finalize)
    final_residual: float = 0.02      # m (and rad): at the end, optimise only when a loop edge disagrees this much
    optimize_residual: float = 0.01   # m: online, a loop edge whose error is this big triggers an optimisation
    iterations: int = 20
    robust_phi: float = 1.0           # dynamic covariance scaling of the loop edges (0: off)


@dataclass(frozen=True)
class HeadingPriors:
    """Absolute heading measurements of the nodes, each known modulo ``period`` (a rectilinear
    site's walls give the heading modulo 90 degrees: core.axis_rotation), NaN where a node has
    none; each with the std ``std``, and one further than ``gate`` from its node's heading (at the
    current iteration) left out as an outlier."""

    z: np.ndarray
    std: float
    gate: float
    period: float = math.pi / 2

    def residuals(self, theta: np.ndarray) -> np.ndarray:
        h = self.period / 2
        return np.remainder(np.asarray(theta) - self.z + h, self.period) - h

    def weights_errors(self, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        e = self.residuals(theta)
        ok = np.abs(e) < self.gate  # False where a node has no measurement (NaN)
        return np.where(ok, 1.0 / self.std ** 2, 0.0), np.where(ok, e, 0.0)


def _rot(th: np.ndarray) -> np.ndarray:
    c, s = np.cos(th), np.sin(th)
    return np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)


def relative(a: Pose, b: Pose) -> Pose:
    """a^-1 b: the pose b in a's frame."""
    c, s = math.cos(a[2]), math.sin(a[2])
    dx, dy = b[0] - a[0], b[1] - a[1]
    return c * dx + s * dy, -s * dx + c * dy, math.remainder(b[2] - a[2], 2 * math.pi)


def apply(a: Pose, b: Pose) -> Pose:
    """a b: the pose b (given in a's frame) in a's parent frame."""
    c, s = math.cos(a[2]), math.sin(a[2])
    return a[0] + c * b[0] - s * b[1], a[1] + s * b[0] + c * b[1], math.remainder(a[2] + b[2], 2 * math.pi)


def information(cov: np.ndarray, floor: float) -> np.ndarray:
    """The inverse of a 3 x 3 covariance, its stds held at ``floor`` or more (a match is never
    sure to the millimetre, and a near-singular covariance would pin the graph to one edge)."""
    c = 0.5 * (np.asarray(cov, np.float64) + np.asarray(cov, np.float64).T)
    w, v = np.linalg.eigh(c)
    w = np.maximum(w, floor * floor)
    return (v / w) @ v.T


class PoseGraph:
    def __init__(self) -> None:
        self.poses = np.zeros((0, 3))
        self.ii: list[int] = []
        self.jj: list[int] = []
        self.z: list[Pose] = []
        self.info: list[np.ndarray] = []
        self.loop: list[bool] = []

    def __len__(self) -> int:
        return len(self.poses)

    def add_node(self, pose: Pose) -> int:
        self.poses = np.vstack([self.poses, np.asarray(pose, np.float64)[None]])
        return len(self.poses) - 1

    def add_edge(self, i: int, j: int, z: Pose, info: np.ndarray, loop: bool = False) -> None:
        self.ii.append(i)
        self.jj.append(j)
        self.z.append(tuple(float(a) for a in z))  # type: ignore[arg-type]
        self.info.append(np.asarray(info, np.float64))
        self.loop.append(loop)

    @property
    def n_loops(self) -> int:
        return int(sum(self.loop))

    def errors(self, poses: np.ndarray | None = None) -> np.ndarray:
        """[m, 3] error of every edge (see the module docstring)."""
        X = self.poses if poses is None else poses
        i, j = np.asarray(self.ii, np.int64), np.asarray(self.jj, np.int64)
        z = np.asarray(self.z, np.float64).reshape(-1, 3)
        Ri, Rz = _rot(X[i, 2]), _rot(z[:, 2])
        dt = X[j, :2] - X[i, :2]
        local = np.einsum("mba,mb->ma", Ri, dt)  # R_i^T (t_j - t_i)
        exy = np.einsum("mba,mb->ma", Rz, local - z[:, :2])
        eth = np.remainder(X[j, 2] - X[i, 2] - z[:, 2] + np.pi, 2 * np.pi) - np.pi
        return np.concatenate([exy, eth[:, None]], 1)

    def chi2(self, poses: np.ndarray | None = None) -> float:
        if not self.ii:
            return 0.0
        e = self.errors(poses)
        return float(np.einsum("ma,mab,mb->", e, np.asarray(self.info), e))

    def loop_weights(self, phi: float, errors: np.ndarray | None = None) -> np.ndarray:
        """Dynamic covariance scaling (Agarwal et al. 2013, eq. 14) of each edge: a loop edge with
        chi^2 = e^T O e over ``phi`` counts with s^2, s = min(1, 2 phi / (phi + chi^2)), so a loop
        the other loops and the chain disagree with fades instead of bending the graph; the
        sequential edges keep their full weight (1)."""
        w = np.ones(len(self.ii))
        if phi <= 0 or not self.ii:
            return w
        e = self.errors() if errors is None else errors
        chi = np.einsum("ma,mab,mb->m", e, np.asarray(self.info), e)
        s = np.minimum(1.0, 2 * phi / (phi + chi))
        loop = np.asarray(self.loop, bool)
        w[loop] = s[loop] ** 2
        return w

    def optimize(self, iterations: int = 10, tol: float = 1e-6, robust: float = 0.0,
                 headings: HeadingPriors | None = None) -> float:
        """Gauss-Newton from the current poses, node 0 fixed (``robust`` > 0: the loop edges
        weighed by dynamic covariance scaling with phi = robust, anew each iteration; ``headings``:
        unary heading factors on the nodes as well). Returns the largest move of a node (m)."""
        n = len(self.poses)
        if n < 2 or not self.ii:
            return 0.0
        X0 = self.poses.copy()
        i, j = np.asarray(self.ii, np.int64), np.asarray(self.jj, np.int64)
        z = np.asarray(self.z, np.float64).reshape(-1, 3)
        om0 = np.asarray(self.info)
        Rz_T = np.swapaxes(_rot(z[:, 2]), 1, 2)
        m = len(i)
        for it in range(iterations):
            X = self.poses
            e = self.errors()
            # the robust weights from the second half on: from the chain's poses the good loops of a
            # drifted stretch look like the outliers; from the plain least-squares solution the
            # loops that disagree with the others do
            om = om0 * self.loop_weights(robust if it >= iterations // 2 else 0.0, e)[:, None, None]
            ci, si = np.cos(X[i, 2]), np.sin(X[i, 2])
            RiT = np.stack([np.stack([ci, si], -1), np.stack([-si, ci], -1)], -2)
            dRiT = np.stack([np.stack([-si, ci], -1), np.stack([-ci, -si], -1)], -2)  # d(R_i^T)/d th_i
            dt = X[j, :2] - X[i, :2]
            A = np.zeros((m, 3, 3))
            B = np.zeros((m, 3, 3))
            A[:, :2, :2] = -Rz_T @ RiT
            A[:, :2, 2] = np.einsum("mab,mb->ma", Rz_T @ dRiT, dt)
            A[:, 2, 2] = -1.0
            B[:, :2, :2] = Rz_T @ RiT
            B[:, 2, 2] = 1.0
            # H blocks and b per edge: H_ii = A^T O A, H_ij = A^T O B, H_jj = B^T O B
            AtO, BtO = np.swapaxes(A, 1, 2) @ om, np.swapaxes(B, 1, 2) @ om
            blocks = [(i, i, AtO @ A), (i, j, AtO @ B), (j, i, BtO @ A), (j, j, BtO @ B)]
            rows, cols, vals = [], [], []
            r3 = np.arange(3)
            for a, b, blk in blocks:
                rr = (3 * a)[:, None, None] + r3[None, :, None]
                cc = (3 * b)[:, None, None] + r3[None, None, :]
                rows.append(np.broadcast_to(rr, blk.shape).ravel())
                cols.append(np.broadcast_to(cc, blk.shape).ravel())
                vals.append(blk.ravel())
            H = sparse.coo_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                                  shape=(3 * n, 3 * n)).tocsr()
            g = np.zeros(3 * n)
            np.add.at(g, (3 * i[:, None] + r3).ravel(), np.einsum("mab,mb->ma", AtO, e).ravel())
            np.add.at(g, (3 * j[:, None] + r3).ravel(), np.einsum("mab,mb->ma", BtO, e).ravel())
            if headings is not None:
                # a unary factor e_k = theta_k - z_k (modulo the period) has Jacobian 1 on theta_k
                hw, he = headings.weights_errors(X[:, 2])
                d = np.zeros(3 * n)
                d[2::3] = hw
                H = H + sparse.diags(d).tocsr()
                g[2::3] += hw * he
            # node 0 held fixed: solve for the others only
            dx = np.zeros(3 * n)
            dx[3:] = spsolve(H[3:, 3:].tocsc(), -g[3:])
            step = dx.reshape(n, 3)
            self.poses = X + step
            self.poses[:, 2] = np.remainder(self.poses[:, 2] + np.pi, 2 * np.pi) - np.pi
            if np.abs(step).max() < tol and (robust <= 0 or it >= iterations // 2):
                break
        return float(np.hypot(*(self.poses[:, :2] - X0[:, :2]).T).max())
