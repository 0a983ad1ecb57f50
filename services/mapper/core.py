"""The mapper's pure logic: a log-odds occupancy grid built from laser scans, correlative scan
matching of each scan against the map built so far, and the odometry-drift correction. No zenoh.

**Occupancy grid** (as gmapping / slam_toolbox keep it): each cell holds the log-odds
L = log(p / (1 - p)) of being occupied, 0 = unknown. Per scan, at the pose the scan was taken
from, every beam with a return marks its end cell with ``l_occ`` and the cells the beam crossed on
the way with ``l_free`` (each cell at most once per scan; a cell that is some beam's end is not also
freed by another beam), then L is clamped to [l_min, l_max] so the map stays able to change. The
cells a beam crosses are those of the integer DDA from the robot's cell to the end cell (the end
cell excluded; from the robot's true position, so that between cell centres it is the set
Bresenham's algorithm draws). A return is marked ``hit_depth`` (half a cell) into its obstacle along
the surface normal from its neighbouring returns: a surface on a cell boundary then marks the cell
of the obstacle it belongs to, not the free cell in front of it, even when seen at a grazing angle.
Each cell also keeps the mean of its returns' hit and surface points: the matcher aligns to the
former, and a face that lies a margin inside a neighbouring cell marks that cell too (6 mm in the
live map; at the end of a run fitted to where the site's faces lie against the lattice:
``lattice_margin``). Beams without a return (inf / NaN: a dropout or
nothing within range) say nothing. The grid grows, in whole cells on the 0.05 m lattice, whenever a
scan reaches past its edge. As a map it is trinary with map_server's thresholds: p > 0.65 occupied,
p < 0.196 free, else unknown.

**Scan matching** (correlative, Olson 2009, as slam_toolbox and Cartographer's real-time matcher):
the map's occupied cells give a likelihood field f = exp(-d^2 / 2 sigma^2), d the distance to the
nearest occupied cell (scipy.ndimage.distance_transform_edt). A search over (dx, dy, dtheta) around
the predicted pose scores each candidate by the mean of f at the scan's end points: first on a
coarse lattice (whole cells, 1 degree; integer lookups of a padded field), searched by branch and
bound (a 3 x 3 max-pooled field bounds each block of candidates, blocks are opened best bound
first until none can beat the best score found), then a point-to-line ICP refinement from the best
candidate against each occupied cell's mean hit point (pairs from the distance transform's nearest-
cell indices; normals from the occupancy's structure tensor), which recovers what the 0.05 m / 1 degree lattice cannot. The covariance is the spread
of the lattice scores round the best: candidates weighted by exp(k (s - s_best)) give a weighted
covariance of their offsets, plus the lattice's own quantisation (step^2 / 12). A match with too
few points, a map with too few occupied cells, or a best score under ``min_score`` is not trusted:
the prediction stands, with a covariance that grows with the distance driven unmatched.

The refinement weighs the odometry's prediction as a prior (2 cm, 2 degrees per scan, the points
counted as correlated), so a direction the scan does not pin (a corridor's axis) keeps the
prediction's value instead of drifting with the map's quantisation.

**Drift correction**: the mapper keeps the correction T (map <- odom); the prediction for a scan is
T * odom, the match turns it into the estimate E, and T becomes E * odom^-1, so the odometry's drift
is taken out at every matched scan and the estimate between scans follows the odometry.

**Loop closure** (``loop_closure``, services/mapper/graph.py): every key scan is a node of a pose
graph, tied to the one before by this match's increment and to old nodes in sight by matches
against their scans alone; ``finalize`` optimises the graph and draws the map again from every scan
at its node's corrected pose. The live pose is this module's (the graph corrects the map after the
fact, unless ``GraphConfig.online``).

**The site's axes** (``site_axes``, at the end of a run): most buildings are rectilinear, and a
scan of one gives its own heading modulo 90 degrees, with no reference to the map and so no drift
(``axis_rotation``: the rotation that lines its returns up with two perpendicular axes). Where the
graph's headings disagree with these measurements by more than their noise explains (a maze's
corridors, each drifting the heading a little more), they go into one more optimisation as unary
heading factors (graph.HeadingPriors) and the map is drawn again.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace

import numpy as np
from scipy import ndimage

from common.geometry import compose_pose as compose
from common.geometry import inverse_pose as inverse
from common.geometry import wrap_angle as wrap
from common.grid import FREE, OCCUPIED, UNKNOWN, GridMap
from services.mapper.graph import GraphConfig, HeadingPriors, PoseGraph, apply, information, relative


def logit(p: float) -> float:
    return math.log(p / (1.0 - p))


@dataclass(frozen=True)
class HeadingFilterConfig:
    """A Kalman filter on [heading, drift] (the gyro-like bias of wheel odometry's heading, rad/s)
    that predicts each scan's heading from the odometry with its drift taken out, and takes the
    scan match as its measurement. Its predicted variance is the match's heading prior, so the
    match corrects the heading only as far as its own information outweighs the odometry's."""

    drift: float = 0.0                       # rad/s: the drift to start from (the first pass's fit)
    drift_std: float = math.radians(0.02)    # rad/s: ... and its std
    drift_walk: float = math.radians(0.01)   # rad/s per sqrt(s): how fast the drift itself may change
    heading_noise: float = math.radians(0.016)  # rad per scan, the odometry's heading noise driving straight
    turn_noise: float = 0.04                 # ... and per rad turned (2 sigma of 2 % velocity error)


@dataclass(frozen=True)
class SiteAxesConfig:
    """The site's axes as a heading reference at the end of a run (Mapper._site_axes, axis_rotation)."""

    window: float = math.radians(2.0)   # searched +- round the node's heading
    step: float = math.radians(0.05)
    bin: float = 0.01                   # m: the projections' histogram
    min_points: int = 40                # returns in the scan
    min_peak: float = 1.15              # the best rotation's sharpness over the window's median: a clear peak, or none
    min_nodes: int = 20                 # nodes measured, else nothing is done
    trigger: float = math.radians(0.25)  # the 90th percentile of |heading - measurement| that calls for it (the measurements' own p90 is ~0.15 degrees)
    std: float = math.radians(0.5)      # a measurement's weight (weak: the chain keeps the node-to-node detail, the axes the long run)
    gate: float = math.radians(1.0)     # a measurement further than this from its node is an outlier (a skewed box)
    iterations: int = 10
    # once the axes have corrected the headings, every scan is matched again with its heading held
    # to its corrected one within this std (about the axes' own error per scan); 0: not done
    # (Mapper._remap_at_headings)
    remap_theta: float = math.radians(0.05)


@dataclass(frozen=True)
class MapperConfig:
    resolution: float = 0.05
    # log-odds per observation: a hit p = 0.7, a pass p = 0.4 (gmapping / OctoMap's usual values)
    l_occ: float = 0.85
    l_free: float = -0.4
    l_min: float = -2.0           # clamping (OctoMap's 0.12 / 0.97): the map can still change
    l_max: float = 3.5
    occupied_thresh: float = 0.65  # map_server's trinary thresholds
    free_thresh: float = 0.196
    max_range: float = 9.5        # m: returns at or past this are not used
    hit_depth: float = 0.025      # m: a return marks the point this far into its obstacle
    surface_cells: bool = True    # the map marks cells an obstacle's face only partly covers (LogOddsGrid.surface_cells)
    surface_margin: float = 0.006  # m: ... when their mean face lies this far inside it (the live map's; at 4 mm the warehouse's racks, on cell boundaries, gained cells under ~8 mm pose error)
    fit_surface_margin: bool = True  # at the end of a mapping run (Mapper.finalize) the margin is fitted to the map's faces (lattice_margin)
    normal_gap: float = 0.6       # m: neighbouring returns this near (and in line) give a return its surface normal
    normal_fit: int = 0           # beams either side fitted by a line for a return's normal, where it fits (0: the +-1 chord only)
    normal_rms: float = 0.015     # m: ... the fit's rms off its line under this (a straight face: the range noise, 10 mm)
    final_normal_fit: int = 10    # normal_fit for the final map (Mapper.finalize), drawn again at the final poses; 0: not done
    grow_margin: float = 2.0      # m of room added when a scan reaches past the grid
    # scan matching
    sigma: float = 0.05           # m, the fine likelihood field
    sigma_coarse: float = 0.10    # m, the coarse search's field (wider: a coarse candidate is off by up to half a step)
    linear_window: float = 0.25   # m, +- around the prediction
    angular_window: float = math.radians(6.0)
    angular_step: float = math.radians(1.0)
    refine_iterations: int = 8    # ICP steps after the coarse search
    icp_reject: float = 0.08      # m: ICP pairs further apart are outliers
    icp_reject_first: float = 0.2  # m: ... in the first iteration (then /2, /3, ... down to icp_reject)
    icp_sigma: float = 0.02       # m: the std of a point's distance to its line
    prior_xy: float = 0.02        # m: the prediction's std per scan (the odometry's increment is good to ~1 mm)
    prior_theta: float = math.radians(2.0)
    icp_correlation: float = 10.0  # points per independent one, for the prior's weight
    beam_stride: int = 2          # every n-th beam for matching
    min_points: int = 30
    min_occupied: int = 40        # occupied cells in the map before matching is attempted
    min_score: float = 0.35       # mean fine-field value at the best pose, else the prediction stands
    key_distance: float = 0.0     # m: a scan goes into the map when the pose moved this far since the last (0: every scan)
    key_angle: float = 0.0        # rad ... or turned this much
    field_every: int = 3          # scans: the likelihood field catches up with the map at most this often
    spread_gain: float = 40.0     # k of the covariance weights exp(k (s - s_best))
    unmatched_growth: float = 0.05  # std (m, and rad per m) added per metre driven without a match
    # the back end (services/mapper/graph.py): key scans in a pose graph, loop closure, the map
    # drawn again from every scan at its corrected pose when an optimisation moves the nodes
    loop_closure: bool = True
    graph: GraphConfig = GraphConfig()
    # at the end of a run (Mapper.finalize), the scans mapped again with the odometry's heading drift
    # taken out by a Kalman filter (HeadingFilter), the more self-consistent map kept. It keeps every
    # scan until then: agv map turns it on, the long-running mapper node leaves it off
    second_pass: bool = False
    heading_filter: HeadingFilterConfig | None = None  # on in the second pass: the live map runs without
    site_axes: SiteAxesConfig | None = SiteAxesConfig()  # at the end of a run (finalize); None: off

    @property
    def l_occ_thresh(self) -> float:
        return logit(self.occupied_thresh)

    @property
    def l_free_thresh(self) -> float:
        return logit(self.free_thresh)


# ---------------------------------------------------------------------------- 2-D poses
# compose, inverse and wrap are common/geometry.py's (the pose correction of the nodes uses the same)


# ---------------------------------------------------------------------------- ray tracing
def trace_cells(r0, c0, r1, c1) -> tuple[np.ndarray, np.ndarray]:
    """The cells of the DDA along each beam from (r0, c0) to (r1, c1), in continuous cell
    coordinates (cell (i, j) covers rows [i, i+1) and columns [j, j+1)): one sample per step along
    the major axis, at k / n of the way for k = 0 .. n-1, n = ceil(major extent), each sample's
    cell. Between cell centres (i + 0.5, j + 0.5) these are Bresenham's cells (the minor coordinate
    rounded half up), the end cell excluded; from a point inside a cell the samples stay on the
    true ray, so a beam that passes under an obstacle's edge does not free the edge's cells (a
    centre-to-centre line may be half a cell off the ray). All beams at once: (rows, cols)
    concatenated beam after beam."""
    r0, c0, r1, c1 = (np.asarray(a, np.float64).ravel() for a in (r0, c0, r1, c1))
    dr, dc = r1 - r0, c1 - c0
    n = np.ceil(np.maximum(np.abs(dr), np.abs(dc)) - 1e-9).astype(np.int64)
    n = np.maximum(n, 0)
    total = int(n.sum())
    if total == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    beam = np.repeat(np.arange(len(n)), n)
    start = np.cumsum(n) - n
    t = (np.arange(total) - start[beam]) / n[beam]
    rows = np.floor(r0[beam] + t * dr[beam] + 1e-9).astype(np.int64)
    cols = np.floor(c0[beam] + t * dc[beam] + 1e-9).astype(np.int64)
    return rows, cols


# ---------------------------------------------------------------------------- scan end points
def fitted_normals(px: np.ndarray, py: np.ndarray, ok: np.ndarray, idx: np.ndarray, k: int, gap: float,
                    rms: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Surface normals of the returns ``idx`` from a total-least-squares line through the 2k + 1
    returns round each (beams idx - k .. idx + k, every one valid and within ``gap`` per beam of the
    middle one): (has, nx, ny), has where the line fits them within ``rms`` (a straight face, not an
    edge or a corner). The sign is not fixed.

    Why: the chord between the +-1 neighbours is 17 mm long at 1 m (a 0.5 degree fan) against 10 mm
    of range noise, so its normal is off by tens of degrees, and near a grazing view it flips
    towards the robot. The hit_depth move then puts the mark along the wall, or in the free cell in
    front of it. A line through 21 returns is off by a degree or two."""
    n = len(px)
    off = np.arange(-k, k + 1)
    w = idx[:, None] + off[None, :]
    inside = (w >= 0) & (w < n)
    w = np.clip(w, 0, n - 1)
    X, Y = px[w], py[w]
    d2 = (X - px[idx, None]) ** 2 + (Y - py[idx, None]) ** 2
    good = (inside & ok[w] & (d2 < (gap * np.abs(off)[None, :] + 1e-9) ** 2)).all(axis=1)
    mx, my = X.mean(axis=1, keepdims=True), Y.mean(axis=1, keepdims=True)
    dx, dy = X - mx, Y - my
    sxx, syy, sxy = (dx * dx).mean(1), (dy * dy).mean(1), (dx * dy).mean(1)
    ang = 0.5 * np.arctan2(2 * sxy, sxx - syy)  # the scatter's principal direction: the line's
    nx, ny = -np.sin(ang), np.cos(ang)
    res2 = ((dx * nx[:, None] + dy * ny[:, None]) ** 2).mean(1)
    return good & (res2 < rms * rms), nx, ny


def scan_points(ranges: np.ndarray, angles: np.ndarray, cfg: MapperConfig, range_min: float = 0.0,
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The beams' end points in the robot frame, each moved ``hit_depth`` into its obstacle.

    The surface's normal at a return comes from its two neighbours' returns (when both are within
    ``normal_gap`` of it), or with ``normal_fit`` from a line through the returns round it
    (fitted_normals; the final map's). The point moves along that normal, away from the robot, so a
    wall seen at a grazing angle is marked in its own cells, not half the time in the free cell
    before its face (a move along the ray would barely enter it). Without neighbours it moves along
    the ray.
    Returns (index of the beam, points [k, 2], trace end [k, 2]: where the free cells stop)."""
    r = np.asarray(ranges, np.float64)
    a = np.asarray(angles, np.float64)
    ok = np.isfinite(r) & (r < cfg.max_range) & (r >= range_min)
    idx = np.nonzero(ok)[0]
    if not len(idx):
        return idx, np.zeros((0, 2)), np.zeros((0, 2))
    c, s = np.cos(a), np.sin(a)
    rr = np.where(ok, r, 0.0)
    px, py = rr * c, rr * s
    # neighbours: i - 1 and i + 1, both valid and near
    n = len(r)
    prv, nxt = np.clip(idx - 1, 0, n - 1), np.clip(idx + 1, 0, n - 1)
    gap2 = cfg.normal_gap ** 2
    near_p = ok[prv] & (prv != idx) & ((px[prv] - px[idx]) ** 2 + (py[prv] - py[idx]) ** 2 < gap2)
    near_n = ok[nxt] & (nxt != idx) & ((px[nxt] - px[idx]) ** 2 + (py[nxt] - py[idx]) ** 2 < gap2)
    # on one straight-ish surface: the two halves turn by under 30 degrees (not across an edge)
    ax_, ay_ = px[idx] - px[prv], py[idx] - py[prv]
    bx_, by_ = px[nxt] - px[idx], py[nxt] - py[idx]
    straight = ax_ * bx_ + ay_ * by_ > 0.866 * np.hypot(ax_, ay_) * np.hypot(bx_, by_)
    has = near_p & near_n & straight
    tx, ty = px[nxt] - px[prv], py[nxt] - py[prv]
    tn = np.hypot(tx, ty)
    has &= tn > 1e-9
    nx, ny = -ty / np.maximum(tn, 1e-12), tx / np.maximum(tn, 1e-12)
    if cfg.normal_fit:  # a line through the 2k + 1 returns round it where they lie on one, else the chord
        fit, fx, fy = fitted_normals(px, py, ok, idx, cfg.normal_fit, cfg.normal_gap, cfg.normal_rms)
        nx, ny, has = np.where(fit, fx, nx), np.where(fit, fy, ny), has | fit
    nx, ny = np.where(has, nx, c[idx]), np.where(has, ny, s[idx])
    flip = nx * c[idx] + ny * s[idx] < 0  # point the normal away from the robot (into the obstacle)
    nx, ny = np.where(flip, -nx, nx), np.where(flip, -ny, ny)
    d = cfg.hit_depth
    pts = np.stack([px[idx] + d * nx, py[idx] + d * ny], 1)
    end = np.stack([px[idx], py[idx]], 1)
    return idx, pts, end


def axis_sharpness(x: np.ndarray, y: np.ndarray, rotations: np.ndarray, bin_: float) -> np.ndarray:
    """For each rotation, how sharply the points rotated by it project onto the two axes: the sum
    of squared counts of their x and of their y in ``bin_`` bins, each point split between its two
    nearest bins (so the score varies smoothly with the rotation). A wall along an axis puts all
    its points in one or two bins; turned off it by a degree, it spreads them."""
    c, s = np.cos(rotations)[:, None], np.sin(rotations)[:, None]
    out = np.zeros(len(rotations))
    rows = np.arange(len(rotations))[:, None]
    for w in (c * x - s * y, s * x + c * y):
        u = (w - w.min()) / bin_
        q = np.floor(u).astype(np.int64)
        f = u - q
        nb = int(q.max()) + 2
        flat = q + rows * nb
        h = (np.bincount(flat.ravel(), (1.0 - f).ravel(), len(rotations) * nb)
             + np.bincount((flat + 1).ravel(), f.ravel(), len(rotations) * nb))
        out += (h * h).reshape(len(rotations), nb).sum(axis=1)
    return out


def axis_rotation(ranges: np.ndarray, angles: np.ndarray, guess: float, cfg: SiteAxesConfig = SiteAxesConfig(),
                  max_range: float = 9.5) -> float | None:
    """The rotation within ``cfg.window`` of ``guess`` that lines the scan's returns (robot frame)
    up with two perpendicular axes (axis_sharpness, then a parabola through the best step and its
    neighbours); for a scan taken at heading theta in a site whose walls run along the map's axes
    it is theta modulo 90 degrees. None when the scan has too few returns or no clear peak (a
    cluttered or round site)."""
    r = np.asarray(ranges, np.float64)
    a = np.asarray(angles, np.float64)
    ok = np.isfinite(r) & (r < max_range)
    if ok.sum() < cfg.min_points:
        return None
    x, y = r[ok] * np.cos(a[ok]), r[ok] * np.sin(a[ok])
    n = int(round(cfg.window / cfg.step))
    rots = guess + np.arange(-n, n + 1) * cfg.step
    sc = axis_sharpness(x, y, rots, cfg.bin)
    k = int(np.argmax(sc))
    if k == 0 or k == len(sc) - 1 or sc[k] < cfg.min_peak * float(np.median(sc)):
        return None
    den = sc[k - 1] - 2 * sc[k] + sc[k + 1]
    if den >= 0:
        return None
    return float(rots[k] + 0.5 * (sc[k - 1] - sc[k + 1]) / den * cfg.step)


# ---------------------------------------------------------------------------- the grid
def face_offsets(u: np.ndarray, v: np.ndarray, nx: np.ndarray, ny: np.ndarray, res: float,
                 max_tilt: float = math.radians(10.0)) -> tuple[np.ndarray, np.ndarray]:
    """(distances in m from mean surface points at lattice coordinates (u, v), in cells, to the
    nearest lattice line across their face; whether the face's normal (nx, ny) lies within
    ``max_tilt`` of an axis). Only an axis-aligned face can lie on a lattice line."""
    norm = np.hypot(nx, ny)
    along_x = np.abs(nx) >= np.abs(ny)
    axis = (np.maximum(np.abs(nx), np.abs(ny)) > math.cos(max_tilt) * norm) & (norm > 0)
    across = np.where(along_x, u, v)
    frac = across - np.floor(across)
    return np.minimum(frac, 1.0 - frac) * res, axis


def _half_normal(d: np.ndarray, s: float) -> np.ndarray:
    return 2.0 * np.exp(-0.5 * (d / s) ** 2) / (s * math.sqrt(2 * math.pi))


def _fit_offsets(d: np.ndarray, half: float, caps: tuple[float, ...], iterations: int,
                 ) -> tuple[list[float], list[float]]:
    """EM for the offsets ``d`` as half-normals (weights w_i, spreads s_i, each within ``caps[i]``
    and at least the one before it) and a uniform over [0, half] for the rest."""
    k = len(caps)
    w = [0.5 * share for share in ((1.0,) if k == 1 else (0.8, 0.2))]
    s = [cap / 2 for cap in caps]
    for _ in range(iterations):
        dens = [w[i] * _half_normal(d, s[i]) for i in range(k)]
        total = sum(dens) + (1.0 - sum(w)) / half
        for i in range(k):
            resp = dens[i] / total
            w[i] = float(resp.mean())
            spread = math.sqrt(float((resp * d * d).sum()) / max(float(resp.sum()), 1e-12))
            s[i] = min(max(spread, s[i - 1] if i else 1e-4), caps[i])
    return w, s


def lattice_margin(offsets: np.ndarray, res: float, fallback: float, min_faces: int = 30,
                   max_spread: float = 0.004, max_tail: float = 0.012, on_lattice: float = 0.5,
                   iterations: int = 50) -> tuple[float, float, float]:
    """How far inside a cell a face's mean surface point must lie for the map to mark the cell
    (LogOddsGrid.surface_cells), fitted to this map's faces. Returns (margin, w, s), all in m but w.

    The world's raster marks every cell a shape overlaps, so the right call for a face measured t
    inside a cell depends on where faces lie. Some sites sit on the map's lattice (walls on whole
    0.05 m coordinates, as the shipped worlds'): a face on a lattice line overlaps neither cell, and
    its measured offset is the pose's error alone. Elsewhere (a real building, the generated worlds)
    a face lies anywhere in its cell. The distances ``offsets`` of the axis-aligned faces to the
    nearest lattice line are fitted by EM as that mixture: a share w on the lines, their offsets a
    half-normal of std s (at most ``max_spread``), the rest uniform over [0, res / 2]. A face
    measured t inside a cell is then marked where it is more likely inside than not:
        (1 - w) / res * Phi(t / s)  >  w * phi(t; s) + (1 - w) / res * (1 - Phi(t / s)).
    With no faces on the lines (w = 0) that is t > 0: the mean surface point's own cell; with most
    on them, a few s. Under ``min_faces`` faces: ``fallback``.

    Where the lines hold most faces (the one-component fit's w >= ``on_lattice``: a site on the
    lattice), the pose's error is not one half-normal: it is not the same over the whole site (the
    warehouse's on-line faces: most within 2 mm of their line, a fifth 5-12 mm off), so they are
    fitted as two, the second as wide as ``max_tail``, and both enter the rule (w phi(t; s) becomes
    w1 phi(t; s1) + w2 phi(t; s2), w = w1 + w2; s is s1). Elsewhere a wide component would only
    take the uniform's share (a clutter room's faces, fitted two-component, came out 64 % "on the
    lines" with a 16 mm margin, and lost half its map), so the one-component fit stands."""
    from scipy.special import ndtr

    d = np.asarray(offsets, np.float64)
    if len(d) < min_faces:
        return fallback, float("nan"), float("nan")
    half = res / 2
    w, s = _fit_offsets(d, half, (max_spread,), iterations)
    if w[0] >= on_lattice:
        w, s = _fit_offsets(d, half, (max_spread, max_tail), iterations)
    on = sum(w)
    t = np.linspace(0.0, half, 251)
    p_in = ndtr(t / s[0])
    inside = (1.0 - on) / res * p_in
    # an on-line face measured t outward: half of its half-normal, w_i phi(t; s_i)
    outside = sum(wi * _half_normal(t, si) / 2 for wi, si in zip(w, s)) + (1.0 - on) / res * (1.0 - p_in)
    ok = inside > outside
    return (float(t[np.argmax(ok)]) if ok.any() else half), on, s[0]


def axis_aligned_faces(shape: tuple[int, int], r: np.ndarray, c: np.ndarray, u: np.ndarray, v: np.ndarray,
                       tolerance: float = math.radians(5.0), max_flatness: float = 0.15) -> np.ndarray:
    """Whether each face cell (r, c), its mean surface point at lattice coordinates (u, v), lies on
    a face along an axis: the principal direction of the surface points of it and its face
    neighbours (3 x 3) within ``tolerance`` of x or y. A cell whose neighbourhood is no line (a
    corner: the smaller principal spread over ``max_flatness`` of the larger) or has under 3 face
    cells counts as aligned (the margin stands). The returns' own normals are no help here: at a
    grazing angle their mean tilts by 20 degrees or more."""
    grids = [np.zeros(shape) for _ in range(6)]
    for g, val in zip(grids, (np.ones(len(r)), u, v, u * u, u * v, v * v)):
        g[r, c] = val
    box = np.ones((3, 3))
    n, su, sv, suu, suv, svv = (ndimage.convolve(g, box, mode="constant")[r, c] for g in grids)
    k = np.maximum(n, 1)
    mu, mv = su / k, sv / k
    cuu, cuv, cvv = suu / k - mu * mu, suv / k - mu * mv, svv / k - mv * mv
    direction = 0.5 * np.arctan2(2 * cuv, cuu - cvv)
    off_axis = np.abs(np.remainder(direction + math.pi / 4, math.pi / 2) - math.pi / 4)
    mean, spread = (cuu + cvv) / 2, np.sqrt(np.maximum(((cuu - cvv) / 2) ** 2 + cuv * cuv, 0.0))
    flatness = np.sqrt(np.maximum(mean - spread, 0.0) / np.maximum(mean + spread, 1e-12))
    return (n < 3) | (flatness > max_flatness) | (off_axis <= tolerance)


class LogOddsGrid:
    """Log-odds occupancy on a lattice of ``resolution`` (cell (r, c) covers x in
    [ox + c res, ox + (c+1) res), row 0 the lowest y, as common.grid); grows as needed."""

    def __init__(self, cfg: MapperConfig = MapperConfig(), center: tuple[float, float] = (0.0, 0.0),
                 size: float = 4.0) -> None:
        self.cfg = cfg
        res = cfg.resolution
        n = int(math.ceil(size / res))
        self.origin = (math.floor(center[0] / res - n / 2) * res, math.floor(center[1] / res - n / 2) * res)
        self.L = np.zeros((n, n), np.float32)
        # per cell: the sum of the hit points (x, y) and their count, so a cell's obstacle point is
        # where its hits were, not its centre (the matcher's refinement aligns to these)
        # (and, in channels 3-4, the sum of the measured surface points: see surface_cells)
        self.hits = np.zeros((n, n, 5), np.float32)
        self.updates = 0  # scans integrated
        self.margin: float | None = None  # the surface margin once fitted (Mapper.finalize), else the config's
        self.shape_version = 0  # bumps when the grid grows (a field must be rebuilt)
        # grid cells (r0, r1, c0, c1) whose occupied state changed since the field last caught up
        self.dirty: tuple[int, int, int, int] | None = None

    @property
    def shape(self) -> tuple[int, int]:
        return self.L.shape  # type: ignore[return-value]

    def cell(self, x, y) -> tuple[np.ndarray, np.ndarray]:
        res = self.cfg.resolution
        return (np.floor((np.asarray(y, np.float64) - self.origin[1]) / res + 1e-9).astype(np.int64),
                np.floor((np.asarray(x, np.float64) - self.origin[0]) / res + 1e-9).astype(np.int64))

    def ensure(self, xmin: float, ymin: float, xmax: float, ymax: float) -> None:
        """Grow (whole cells, by at least grow_margin) until the box lies inside the grid."""
        res, m = self.cfg.resolution, self.cfg.grow_margin
        h, w = self.L.shape
        ox, oy = self.origin
        pad_l = int(math.ceil((ox - xmin) / res)) if xmin < ox else 0
        pad_b = int(math.ceil((oy - ymin) / res)) if ymin < oy else 0
        pad_r = int(math.ceil((xmax - (ox + w * res)) / res)) if xmax >= ox + w * res else 0
        pad_t = int(math.ceil((ymax - (oy + h * res)) / res)) if ymax >= oy + h * res else 0
        if not (pad_l or pad_b or pad_r or pad_t):
            return
        extra = int(math.ceil(m / res))
        pad_l, pad_b, pad_r, pad_t = (p + extra if p else 0 for p in (pad_l, pad_b, pad_r, pad_t))
        self.L = np.pad(self.L, ((pad_b, pad_t), (pad_l, pad_r)))
        self.hits = np.pad(self.hits, ((pad_b, pad_t), (pad_l, pad_r), (0, 0)))
        self.origin = (ox - pad_l * res, oy - pad_b * res)
        self.shape_version += 1
        self.dirty = None

    def integrate(self, pose: tuple[float, float, float], ranges: np.ndarray, angles: np.ndarray,
                  range_min: float = 0.0) -> int:
        """One scan from ``pose`` (x, y, theta; beam angles in the robot frame): hits marked, the
        cells on the way freed, clamped. Returns the number of beams used."""
        cfg = self.cfg
        idx, pts, end = scan_points(ranges, angles, cfg, range_min)
        if not len(idx):
            return 0
        x, y, th = pose
        c, s = math.cos(th), math.sin(th)
        hx, hy = x + c * pts[:, 0] - s * pts[:, 1], y + s * pts[:, 0] + c * pts[:, 1]
        ex, ey = x + c * end[:, 0] - s * end[:, 1], y + s * end[:, 0] + c * end[:, 1]
        self.ensure(min(hx.min(), x), min(hy.min(), y), max(hx.max(), x), max(hy.max(), y))
        hr, hc = self.cell(hx, hy)
        rr, rc = self.cell(x, y)
        res = cfg.resolution
        u0, v0 = (x - self.origin[0]) / res, (y - self.origin[1]) / res
        # free cells up to the measured point (its own cell excluded: it may be the hit's)
        fr, fc = trace_cells(np.full(len(hx), v0), np.full(len(hx), u0),
                             (ey - self.origin[1]) / res, (ex - self.origin[0]) / res)
        # a window round the scan: the masks cost its size, not the map's
        r_lo, r_hi = int(min(hr.min(), rr)), int(max(hr.max(), rr)) + 1
        c_lo, c_hi = int(min(hc.min(), rc)), int(max(hc.max(), rc)) + 1
        win = self.L[r_lo:r_hi, c_lo:c_hi]
        free = np.zeros(win.shape, bool)
        free[fr - r_lo, fc - c_lo] = True
        hit = np.zeros(win.shape, bool)
        hit[hr - r_lo, hc - c_lo] = True
        free &= ~hit
        thr = cfg.l_occ_thresh
        was = win > thr
        win[free] += cfg.l_free
        win[hit] += cfg.l_occ
        np.clip(win, cfg.l_min, cfg.l_max, out=win)
        np.add.at(self.hits, (hr, hc), np.stack([hx, hy, np.ones_like(hx), ex, ey], 1).astype(np.float32))
        changed = np.nonzero(was != (win > thr))
        if len(changed[0]):
            box = (r_lo + int(changed[0].min()), r_lo + int(changed[0].max()) + 1,
                   c_lo + int(changed[1].min()), c_lo + int(changed[1].max()) + 1)
            d = self.dirty
            self.dirty = box if d is None else (min(d[0], box[0]), max(d[1], box[1]), min(d[2], box[2]), max(d[3], box[3]))
        self.updates += 1
        return int(len(idx))

    def take_dirty(self) -> tuple[int, int, int, int] | None:
        d, self.dirty = self.dirty, None
        return d

    # --- views -----------------------------------------------------------------------------
    def hit_points(self, mask: np.ndarray | None = None) -> np.ndarray:
        """[k, 2] mean hit point of each occupied cell (or of the cells of ``mask``)."""
        m = self.occupied() if mask is None else mask
        h = self.hits[m]
        n = np.maximum(h[:, 2:3], 1.0)
        return (h[:, :2] / n).astype(np.float64)

    def occupied(self) -> np.ndarray:
        return self.L > self.cfg.l_occ_thresh

    def free(self) -> np.ndarray:
        return self.L < self.cfg.l_free_thresh

    def _faces(self, min_hits: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The occupied cells with ``min_hits`` returns or more: their (rows, cols), the mean
        surface point of each in lattice coordinates (u, v, in cells), and their count."""
        h = self.hits
        r, c = np.nonzero(self.occupied() & (h[..., 2] >= min_hits))
        n = h[r, c, 2]
        res = self.cfg.resolution
        return r, c, (h[r, c, 3] / n - self.origin[0]) / res, (h[r, c, 4] / n - self.origin[1]) / res, n

    def surface_cells(self, min_hits: int = 4, margin: float | None = None) -> np.ndarray:
        """Cells an obstacle only partly covers: where an occupied cell's mean measured surface
        point (the mean of many returns: a few mm, where one return is +-1 cm) lies in a
        neighbouring cell, at least ``margin`` inside it, that cell holds the obstacle's face too
        (a face 1-2 cm into a cell, which the marks half a cell behind it step over). The margin
        fitted at the end of a run (``self.margin``, lattice_margin) is about faces on lattice
        lines, which only an axis-aligned face can be: a tilted face's cells take none
        (axis_aligned_faces)."""
        occ = self.occupied()
        out = np.zeros(occ.shape, bool)
        r, c, u, v, _ = self._faces(min_hits)
        if not len(r):
            return out
        if margin is None:
            margin = (self.cfg.surface_margin if self.margin is None
                      else np.where(axis_aligned_faces(occ.shape, r, c, u, v), self.margin, 0.0))
        sc, sr = np.floor(u).astype(np.int64), np.floor(v).astype(np.int64)
        inside = np.minimum(np.minimum(u - sc, sc + 1 - u), np.minimum(v - sr, sr + 1 - v)) * self.cfg.resolution >= margin
        moved = ((sr != r) | (sc != c)) & inside & (np.abs(sr - r) <= 1) & (np.abs(sc - c) <= 1)
        ok = moved & (sr >= 0) & (sr < occ.shape[0]) & (sc >= 0) & (sc < occ.shape[1])
        out[sr[ok], sc[ok]] = True
        return out & ~occ

    def fitted_margin(self, min_hits: int = 4) -> float:
        """The surface margin fitted to this map's axis-aligned faces (lattice_margin; the live
        ``surface_margin`` where too few are mapped)."""
        r, c, u, v, n = self._faces(min_hits)
        h, res = self.hits, self.cfg.resolution
        # the mean hit point lies hit_depth behind the mean surface point, along the face's normal
        nx = h[r, c, 0] / n - (u * res + self.origin[0])
        ny = h[r, c, 1] / n - (v * res + self.origin[1])
        off, axis = face_offsets(u, v, nx, ny, res)
        return lattice_margin(off[axis], res, self.cfg.surface_margin)[0]

    def trinary(self) -> np.ndarray:
        data = np.full(self.L.shape, UNKNOWN, np.int8)
        data[self.free()] = FREE
        data[self.occupied()] = OCCUPIED
        if self.cfg.surface_cells:
            data[self.surface_cells()] = OCCUPIED
        return data

    def to_grid(self, crop: bool = True, margin: int = 2) -> GridMap:
        """The trinary map as a GridMap, by default cropped to the known cells (+ margin)."""
        data = self.trinary()
        ox, oy = self.origin
        if crop:
            known = np.nonzero(data != UNKNOWN)
            if len(known[0]):
                r0 = max(int(known[0].min()) - margin, 0)
                r1 = min(int(known[0].max()) + margin + 1, data.shape[0])
                c0 = max(int(known[1].min()) - margin, 0)
                c1 = min(int(known[1].max()) + margin + 1, data.shape[1])
                data = data[r0:r1, c0:c1]
                ox, oy = ox + c0 * self.cfg.resolution, oy + r0 * self.cfg.resolution
        return GridMap(np.ascontiguousarray(data), self.cfg.resolution, (ox, oy))


# ---------------------------------------------------------------------------- scan matching
@dataclass(frozen=True)
class Match:
    pose: tuple[float, float, float]
    cov: np.ndarray          # 3 x 3 (x, y, theta)
    score: float             # mean fine-field value of the end points at ``pose`` (0..1)
    matched: bool            # False: the prediction was kept (see min_score & co.)
    n_points: int


class LikelihoodField:
    """exp(-d^2 / 2 sigma^2) of the map's occupied cells, fine and coarse, padded by the search
    window so that integer lookups never leave the array. ``update`` redoes only a window round the
    cells whose occupancy changed: distances past ``reach`` cells leave the field at ~0, so the
    window's distance transform needs only the occupancy within ``reach`` of it."""

    def __init__(self, grid: LogOddsGrid) -> None:
        cfg = grid.cfg
        self.cfg = cfg
        self.res = res = cfg.resolution
        self.reach = int(math.ceil(4 * cfg.sigma_coarse / res)) + 1  # field(reach) < 4e-4
        self.pad = int(math.ceil(cfg.linear_window / res)) + 4
        p = self.pad
        h, w = grid.shape
        self.occ = np.zeros((h + 2 * p, w + 2 * p), bool)
        self.coarse = np.zeros(self.occ.shape, np.float32)
        self.pooled = np.zeros(self.occ.shape, np.float32)
        self.fgg = np.zeros(self.occ.shape + (3,), np.float32)  # fine value, d/dx, d/dy (per metre)
        # per cell: the nearest occupied cell (padded row, col; from the distance transform), and per
        # occupied cell the normal of its surface (the occupancy's structure tensor): the ICP's pairs
        self.near = np.zeros(self.occ.shape + (2,), np.int32)
        self.normal = np.zeros(self.occ.shape + (2,), np.float32)
        self.grid = grid
        self.origin = (grid.origin[0] - p * res, grid.origin[1] - p * res)
        self.shape_version = grid.shape_version
        self.n_occupied = 0
        self.update(grid, (0, h, 0, w))

    def update(self, grid: LogOddsGrid, box: tuple[int, int, int, int]) -> None:
        """Recompute the field over the grid cells box = (r0, r1, c0, c1) (+ reach round them)."""
        cfg, p, k = self.cfg, self.pad, self.reach
        H, W = self.occ.shape
        r0, r1, c0, c1 = box
        self.occ[p + r0:p + r1, p + c0:p + c1] = grid.occupied()[r0:r1, c0:c1]
        self.n_occupied = int(np.count_nonzero(self.occ))
        # output window O (padded coordinates), input window I = O + reach
        o0, o1 = max(p + r0 - k, 0), min(p + r1 + k, H)
        q0, q1 = max(p + c0 - k, 0), min(p + c1 + k, W)
        i0, i1, j0, j1 = max(o0 - k, 0), min(o1 + k, H), max(q0 - k, 0), min(q1 + k, W)
        occ = self.occ[i0:i1, j0:j1]
        if occ.any():
            dd, ind = ndimage.distance_transform_edt(~occ, return_indices=True)
            d = dd[o0 - i0:o1 - i0, q0 - j0:q1 - j0] * self.res
            self.near[o0:o1, q0:q1, 0] = ind[0, o0 - i0:o1 - i0, q0 - j0:q1 - j0] + i0
            self.near[o0:o1, q0:q1, 1] = ind[1, o0 - i0:o1 - i0, q0 - j0:q1 - j0] + j0
            # structure tensor of the occupancy: its main direction is the surface normal
            f = occ.astype(np.float32)
            gx, gy = ndimage.sobel(f, 1), ndimage.sobel(f, 0)
            jxx = ndimage.gaussian_filter(gx * gx, 1.0)
            jyy = ndimage.gaussian_filter(gy * gy, 1.0)
            jxy = ndimage.gaussian_filter(gx * gy, 1.0)
            ang = 0.5 * np.arctan2(2 * jxy, jxx - jyy)[o0 - i0:o1 - i0, q0 - j0:q1 - j0]
            self.normal[o0:o1, q0:q1, 0] = np.cos(ang)
            self.normal[o0:o1, q0:q1, 1] = np.sin(ang)
        else:
            d = np.full((o1 - o0, q1 - q0), np.inf)
        d2 = d * d
        self.coarse[o0:o1, q0:q1] = np.exp(-d2 / (2 * cfg.sigma_coarse ** 2))
        self.fgg[o0:o1, q0:q1, 0] = np.exp(-d2 / (2 * cfg.sigma ** 2))
        # the gradient and the 3 x 3 pooled bound read one cell round: redo them one cell wider
        g0, g1, h0, h1 = max(o0 - 1, 0), min(o1 + 1, H), max(q0 - 1, 0), min(q1 + 1, W)
        e0, e1, f0, f1 = max(g0 - 1, 0), min(g1 + 1, H), max(h0 - 1, 0), min(h1 + 1, W)
        fine = self.fgg[e0:e1, f0:f1, 0]  # one more cell round: central differences at the window's edge too
        if fine.shape[0] > 1 and fine.shape[1] > 1:
            gy, gx = np.gradient(fine, self.res)
            self.fgg[g0:g1, h0:h1, 1] = gx[g0 - e0:g1 - e0, h0 - f0:h1 - f0]
            self.fgg[g0:g1, h0:h1, 2] = gy[g0 - e0:g1 - e0, h0 - f0:h1 - f0]
        self.pooled[g0:g1, h0:h1] = ndimage.maximum_filter(self.coarse[max(g0 - 1, 0):g1 + 1, max(h0 - 1, 0):h1 + 1],
                                                           size=3, mode="constant")[g0 - max(g0 - 1, 0):g1 - max(g0 - 1, 0),
                                                                                     h0 - max(h0 - 1, 0):h1 - max(h0 - 1, 0)]

    def _corners(self, x: np.ndarray, y: np.ndarray):
        H, W = self.coarse.shape
        u = (x - self.origin[0]) * (1.0 / self.res) - 0.5
        v = (y - self.origin[1]) * (1.0 / self.res) - 0.5
        # points past the padding (far off the map) read its border, where the field is ~0
        u = np.minimum(np.maximum(u, 0.0), W - 1.001)
        v = np.minimum(np.maximum(v, 0.0), H - 1.001)
        c0, r0 = u.astype(np.int64), v.astype(np.int64)
        return r0, c0, u - c0, v - r0

    def value(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """The fine field, bilinear between cell centres."""
        r0, c0, fu, fv = self._corners(x, y)
        a = self.fgg[..., 0]
        return ((a[r0, c0] * (1 - fu) + a[r0, c0 + 1] * fu) * (1 - fv)
                + (a[r0 + 1, c0] * (1 - fu) + a[r0 + 1, c0 + 1] * fu) * fv)

    def bilinear(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Fine field value and gradient at world points (cell centres are the samples)."""
        r0, c0, fu, fv = self._corners(x, y)
        F = self.fgg
        fu, fv = fu[:, None], fv[:, None]
        out = (F[r0, c0] * (1 - fu) + F[r0, c0 + 1] * fu) * (1 - fv) + (F[r0 + 1, c0] * (1 - fu) + F[r0 + 1, c0 + 1] * fu) * fv
        return out[:, 0], out[:, 1], out[:, 2]


class ScanMatcher:
    """Coarse search by branch and bound over the lattice (whole cells x angular steps), then
    point-to-line ICP on the mean hit points; the covariance from the score spread round the best."""

    def __init__(self, cfg: MapperConfig = MapperConfig()) -> None:
        self.cfg = cfg
        self.k = int(round(cfg.linear_window / cfg.resolution))
        na = int(round(cfg.angular_window / cfg.angular_step))
        self._dth = np.arange(-na, na + 1) * cfg.angular_step
        # blocks of B x B cells: the bound of a block is the score on the B x B max-pooled field
        self.B = 3
        centres = np.arange(-self.k + 1, self.k, self.B)
        if centres[-1] + 1 < self.k:
            centres = np.append(centres, centres[-1] + self.B)
        br, bc = np.meshgrid(centres, centres, indexing="ij")
        self._blk_r, self._blk_c = br.ravel(), bc.ravel()
        d = np.arange(-1, 2)
        ir, ic = np.meshgrid(d, d, indexing="ij")
        self._in_r, self._in_c = ir.ravel(), ic.ravel()
        s = np.arange(-2, 3)
        sr, sc = np.meshgrid(s, s, indexing="ij")
        self._sp_r, self._sp_c = sr.ravel(), sc.ravel()
        self._lam = 0.5
        self.evaluated = 0  # candidates scored at full resolution in the last match (for tests / bench)

    def _cells(self, fieldmap: LikelihoodField, pose, px, py, dth):
        """Flat indices [n_theta, n] of the points' cells (the padded field) for each angle; points
        off the map go to a corner cell of the padding (a zero of the field)."""
        x0, y0, th0 = pose
        H, W = fieldmap.coarse.shape
        th = th0 + dth
        c, s = np.cos(th)[:, None], np.sin(th)[:, None]
        col = np.floor((x0 + c * px - s * py - fieldmap.origin[0]) / fieldmap.res).astype(np.int64)
        row = np.floor((y0 + s * px + c * py - fieldmap.origin[1]) / fieldmap.res).astype(np.int64)
        m = self.k + 2
        inside = (row >= m) & (row < H - m) & (col >= m) & (col < W - m)
        return np.where(inside, row * W + col, m * W + m), th

    def match(self, fieldmap: LikelihoodField, pose: tuple[float, float, float], points: np.ndarray) -> Match:
        """Best pose near ``pose`` for the scan's end points ``points`` ([n, 2], robot frame)."""
        cfg = self.cfg
        n = len(points)
        self.evaluated = 0
        if n < cfg.min_points or fieldmap.n_occupied < cfg.min_occupied:
            return Match(pose, np.zeros((3, 3)), 0.0, False, n)
        x0, y0, _ = pose
        res = fieldmap.res
        W = fieldmap.coarse.shape[1]
        px, py = points[:, 0], points[:, 1]
        flat, th = self._cells(fieldmap, pose, px, py, self._dth)
        coarse, pooled = fieldmap.coarse.ravel(), fieldmap.pooled.ravel()
        # bounds of every (angle, block); then blocks in bound order until none can beat the best
        boff = self._blk_r * W + self._blk_c
        bounds = np.stack([pooled[f[:, None] + boff[None, :]].mean(axis=0) for f in flat])
        order = np.argsort(bounds, axis=None)[::-1]
        inner = self._in_r * W + self._in_c
        best_s, best = -1.0, (0, 0, 0)
        for idx in order[:64]:
            i, j = divmod(int(idx), bounds.shape[1])
            if bounds[i, j] <= best_s:
                break
            sc = coarse[flat[i][:, None] + (boff[j] + inner)[None, :]].mean(axis=0)
            self.evaluated += len(inner)
            m = int(np.argmax(sc))
            if sc[m] > best_s:
                best_s, best = float(sc[m]), (i, int(self._blk_r[j] + self._in_r[m]), int(self._blk_c[j] + self._in_c[m]))
        i, dr, dc = best
        bx, by, bth = x0 + dc * res, y0 + dr * res, float(th[i])
        cov = self._spread(fieldmap, (bx, by, bth), px, py, best_s)
        est, s_ref, c_ref = self._refine(fieldmap, np.array([bx, by, bth]), px, py, pose)
        if (bx, by, bth) != tuple(pose):
            # also from the prediction itself: where the scan pins the pose weakly (a wall alone,
            # a turn in place) the lattice's best can sit a step off, in a basin of its own; the
            # one with the lower ICP cost wins
            est2, s2, c2 = self._refine(fieldmap, np.asarray(pose, np.float64), px, py, pose)
            if c2 < c_ref:
                est, s_ref = est2, s2
        if s_ref < cfg.min_score:
            return Match(pose, cov, s_ref, False, n)
        return Match((float(est[0]), float(est[1]), wrap(float(est[2]))), cov, s_ref, True, n)

    def _spread(self, fieldmap: LikelihoodField, best, px, py, best_s: float) -> np.ndarray:
        """Weighted covariance of the lattice candidates round the best (+-2 cells, +-2 steps),
        weights exp(k (s - s_best)), plus the lattice's own quantisation."""
        cfg = self.cfg
        res = fieldmap.res
        W = fieldmap.coarse.shape[1]
        dth = np.arange(-2, 3) * cfg.angular_step
        flat, _ = self._cells(fieldmap, best, px, py, dth)
        off = self._sp_r * W + self._sp_c
        coarse = fieldmap.coarse.ravel()
        sc = np.stack([coarse[f[:, None] + off[None, :]].mean(axis=0) for f in flat]).astype(np.float64)
        wgt = np.exp(cfg.spread_gain * (sc - max(best_s, float(sc.max()))))
        wgt /= wgt.sum()
        D = np.stack([np.broadcast_to(self._sp_c[None, :] * res, sc.shape).ravel(),
                      np.broadcast_to(self._sp_r[None, :] * res, sc.shape).ravel(),
                      np.broadcast_to(dth[:, None], sc.shape).ravel()])
        mean = D @ wgt.ravel()
        D = D - mean[:, None]
        cov = (D * wgt.ravel()) @ D.T
        return cov + np.diag([res ** 2 / 12, res ** 2 / 12, cfg.angular_step ** 2 / 12])

    def _refine(self, fieldmap: LikelihoodField, est: np.ndarray, px, py,
                prior: tuple[float, float, float] | None = None) -> tuple[np.ndarray, float, float]:
        """Point-to-line ICP (Gauss-Newton) of the end points against the map's mean hit points
        (each point paired with the nearest occupied cell, from the distance transform; pairs
        further than ``icp_reject`` dropped), from the best coarse candidate, with the prediction
        as a prior (std ``prior_xy`` / ``prior_theta``): along a direction the scan does not pin
        (a long wall seen alone) the odometry's prediction stands. Returns (pose, fine field score,
        ICP cost); a refinement that raised the cost is undone."""
        cfg = self.cfg
        if prior is None:
            prior = (float(est[0]), float(est[1]), float(est[2]))
        pr = np.asarray(prior, np.float64)
        # the prior's weight in the units of the points' squared distances; the points' errors are
        # not independent (one map, one quantisation), so they count as fewer (icp_correlation)
        w_prior = (np.array([1 / cfg.prior_xy ** 2, 1 / cfg.prior_xy ** 2, 1 / cfg.prior_theta ** 2])
                   * cfg.icp_sigma ** 2 * cfg.icp_correlation)

        def score(e) -> float:
            c, s = math.cos(e[2]), math.sin(e[2])
            return float(fieldmap.value(e[0] + c * px - s * py, e[1] + s * px + c * py).mean())

        start = est.copy()
        if fieldmap.n_occupied < 3:
            return start, score(start), math.inf

        def pairs(e, reject: float):
            return self._pairs(fieldmap, e, px, py, reject)

        def cost(e) -> float:
            """The objective: truncated point-to-line distances^2 (outliers at the cap) plus the
            prior's term, per point. Where the scan does not pin a direction, the prior decides."""
            ok, qx, qy, bx, by, nrm = pairs(e, cfg.icp_reject)
            r2 = np.full(len(qx), cfg.icp_reject ** 2)
            r2[ok] = np.minimum((nrm[ok, 0] * (qx[ok] - bx[ok]) + nrm[ok, 1] * (qy[ok] - by[ok])) ** 2, r2[ok])
            dev = np.asarray(e, np.float64) - pr
            dev[2] = wrap(float(dev[2]))
            return float((r2.sum() + (w_prior * dev * dev).sum()) / max(len(qx), 1))

        for it in range(cfg.refine_iterations):
            reject = max(cfg.icp_reject, cfg.icp_reject_first / (1 + it))  # wide first (a 1 degree lattice error is 9 cm at 5 m), then tight
            ok, qx, qy, bx, by, nrm = pairs(est, reject)
            if int(ok.sum()) < cfg.min_points:
                break
            nx, ny = nrm[ok, 0], nrm[ok, 1]
            ax, ay = qx[ok], qy[ok]
            # point-to-line, linearised in the rotation about the pose: r = n . (q + dth x (q - p) + t - b)
            Jt = -nx * (ay - est[1]) + ny * (ax - est[0])
            J = np.stack([nx, ny, Jt], 1)
            r = nx * (ax - bx[ok]) + ny * (ay - by[ok])
            dev = est - pr
            dev[2] = wrap(float(dev[2]))
            Hm = J.T @ J + np.diag(w_prior)
            step = -np.linalg.solve(Hm, J.T @ r + w_prior * dev)
            est = est + step
            if reject <= cfg.icp_reject and abs(step[0]) < 1e-4 and abs(step[1]) < 1e-4 and abs(step[2]) < 1e-4:
                break
        c0, c1 = cost(start), cost(est)
        if c1 > c0:  # diverged: keep where it started
            est, c1 = start, c0
        return est, score(est), c1

    @staticmethod
    def _pairs(fieldmap: LikelihoodField, e, px, py, reject: float):
        """(ok, points x, y, their pair's x, y, normals) for the pose e: each point paired with the
        mean hit point of its nearest occupied cell; pairs over ``reject`` apart not ok."""
        hits = fieldmap.grid.hits
        p = fieldmap.pad
        H, W = fieldmap.coarse.shape
        inv = 1.0 / fieldmap.res
        ox, oy = fieldmap.origin
        c, s = math.cos(e[2]), math.sin(e[2])
        qx = e[0] + c * px - s * py
        qy = e[1] + s * px + c * py
        col = np.minimum(np.maximum(((qx - ox) * inv).astype(np.int64), 0), W - 1)
        row = np.minimum(np.maximum(((qy - oy) * inv).astype(np.int64), 0), H - 1)
        nr, nc = fieldmap.near[row, col, 0], fieldmap.near[row, col, 1]
        hr = np.minimum(np.maximum(nr - p, 0), hits.shape[0] - 1)
        hc = np.minimum(np.maximum(nc - p, 0), hits.shape[1] - 1)
        hp = hits[hr, hc]
        cnt = np.maximum(hp[:, 2], 1.0)
        bx, by = hp[:, 0] / cnt, hp[:, 1] / cnt
        ok = (hp[:, 2] > 0) & ((qx - bx) ** 2 + (qy - by) ** 2 < reject * reject)
        return ok, qx, qy, bx, by, fieldmap.normal[nr, nc]

    def information(self, fieldmap: LikelihoodField, pose, points: np.ndarray) -> tuple[np.ndarray, int]:
        """The point-to-line ICP's information about ``pose`` (J^T J / sigma^2, the points counted
        as ``icp_correlation`` to one) and the number of pairs: along a direction no surface faces
        (a corridor's axis) it is ~0, so a pose graph leaves that direction to the other edges."""
        cfg = self.cfg
        ok, qx, qy, _, _, nrm = self._pairs(fieldmap, pose, points[:, 0], points[:, 1], cfg.icp_reject)
        nx, ny = nrm[ok, 0], nrm[ok, 1]
        J = np.stack([nx, ny, -nx * (qy[ok] - pose[1]) + ny * (qx[ok] - pose[0])], 1)
        return J.T @ J / (cfg.icp_sigma ** 2 * cfg.icp_correlation), int(ok.sum())


# ---------------------------------------------------------------------------- the mapper
@dataclass(frozen=True)
class Estimate:
    """The corrected pose of one scan (what the node publishes as a PoseEstimate)."""

    stamp: float
    x: float
    y: float
    theta: float
    cov: np.ndarray
    matched: bool
    score: float


@dataclass
class Timing:
    """Per-scan seconds of the last update (the benchmark reads them)."""

    match: float = 0.0
    integrate: float = 0.0
    fields: float = 0.0
    graph: float = 0.0  # the back end: a node, its edges, a loop search, an optimisation and redraw


@dataclass(frozen=True)
class _Node:
    """What a key scan keeps for the graph's matches."""

    points: np.ndarray       # matching points (robot frame)
    odom: tuple[float, float, float]
    path: float              # m driven when it was taken


@dataclass
class Mapper:
    """Scans + odometry in, the map and the corrected pose out (see the module docstring)."""

    cfg: MapperConfig = field(default_factory=MapperConfig)
    match_scans: bool = True  # False: map at the odometry pose (a baseline, and for tests)
    clock: Callable[[], float] = time.perf_counter  # what ``timing`` is measured with (the bench: thread CPU time)

    def __post_init__(self) -> None:
        self.grid: LogOddsGrid | None = None
        self.matcher = ScanMatcher(self.cfg)
        self.correction = (0.0, 0.0, 0.0)  # T: map <- odom
        self._field: LikelihoodField | None = None
        self._since_field = 0
        self._last_key: tuple[float, float, float] | None = None
        self.n_keys = 0
        self._unmatched = 0.0  # m driven since the last trusted match
        self._last_pred: tuple[float, float, float] | None = None
        self.last: Estimate | None = None
        self.timing = Timing()
        self.n_matched = 0
        self.n_scans = 0
        self.graph = PoseGraph()
        self._nodes: list[_Node] = []
        self._node_scans: list[list[int]] = []  # per node, its scans' indices in _scans
        self._scans: list[tuple[int, tuple[float, float, float], np.ndarray, np.ndarray, float]] = []
        self._path = 0.0  # m driven (the estimates)
        self._loop_matcher = ScanMatcher(replace(self.cfg, prior_xy=self.cfg.graph.loop_prior_xy,
                                                 prior_theta=self.cfg.graph.loop_prior_theta))
        self._pending_loops = 0  # loop edges since the last optimisation
        self.n_optimized = 0
        self.n_rebuilt = 0
        self._log: list[tuple] = []  # every scan as update() got it, and its estimate's heading (second_pass)
        self._filter: HeadingFilter | None = (HeadingFilter(self.cfg.heading_filter)
                                              if self.cfg.heading_filter is not None else None)
        self.second_pass_kept = False  # finalize took the second pass's map
        self.consistency_scores: tuple[float, float] | None = None  # (first, second pass)
        self.axes_residual: float | None = None  # rad: the p90 of |node heading - site-axes measurement| (finalize)
        self.axes_applied = False  # finalize optimised the graph with the site's axes
        self.headings_remapped = False  # ... and then mapped every scan again at the corrected headings
        self.normals_fitted = False  # finalize drew the final map with fitted normals (final_normal_fit)
        self.grid_before_remap: LogOddsGrid | None = None  # the map that remapping replaced (for its score)

    def reset(self) -> None:
        self.__post_init__()

    def pose_of(self, odom: tuple[float, float, float]) -> tuple[float, float, float]:
        """The corrected pose of an odometry pose (between scans: the latest correction)."""
        return compose(self.correction, odom)

    def points(self, ranges: np.ndarray, angles: np.ndarray, range_min: float = 0.0) -> np.ndarray:
        """End points (robot frame, hit_depth into their obstacle, as the map marks them: see
        scan_points) of every ``beam_stride``-th beam, for matching."""
        idx, pts, _ = scan_points(ranges, angles, self.cfg, range_min)
        return pts[idx % self.cfg.beam_stride == 0]

    def update(self, stamp: float, odom: tuple[float, float, float], ranges: np.ndarray,
               angles: np.ndarray, range_min: float = 0.0) -> Estimate:
        raw_odom = odom
        if self._filter is not None:
            # the odometry with the filter's drift taken out; its heading variance is the match's prior
            odom = self._filter.predict(stamp, odom)
            self.matcher.cfg = replace(self.cfg, prior_theta=self._filter.heading_std)
        est = self._update(stamp, odom, ranges, angles, range_min)
        if self.cfg.second_pass:
            self._log.append((stamp, raw_odom, np.asarray(ranges), np.asarray(angles), range_min, est.theta))
        return est

    def _update(self, stamp: float, odom: tuple[float, float, float], ranges: np.ndarray,
                angles: np.ndarray, range_min: float = 0.0) -> Estimate:
        cfg = self.cfg
        pred = self.pose_of(odom)
        if self.grid is None:
            self.grid = LogOddsGrid(cfg, (odom[0], odom[1]))
        moved = math.hypot(pred[0] - self._last_pred[0], pred[1] - self._last_pred[1]) if self._last_pred else 0.0
        t0 = self.clock()
        m: Match | None = None
        pts: np.ndarray | None = None
        if self.match_scans and self.grid.updates > 0:
            self._since_field += 1
            if self._field is None or self._field.shape_version != self.grid.shape_version:
                self.grid.take_dirty()
                self._field = LikelihoodField(self.grid)
                self._since_field = 0
            elif self.grid.dirty is not None and self._since_field >= cfg.field_every:
                self._field.update(self.grid, self.grid.take_dirty())
                self._since_field = 0
            t1 = self.clock()
            self.timing.fields = t1 - t0
            pts = self.points(ranges, angles, range_min)
            m = self.matcher.match(self._field, pred, pts)
        else:
            self.timing.fields = 0.0
        t2 = self.clock()
        self.timing.match = t2 - t0
        if m is not None and m.matched:
            est, cov = m.pose, m.cov
            self._unmatched = 0.0
            self.n_matched += 1
            if self._filter is not None and self._field is not None and pts is not None:
                info, _ = self.matcher.information(self._field, est, pts)
                self._filter.correct(wrap(est[2] - pred[2]), info, cfg.prior_xy)
        else:
            self._unmatched += moved
            g = cfg.unmatched_growth * self._unmatched
            base = m.cov if m is not None and m.cov.any() else np.diag([(cfg.resolution / 2) ** 2] * 2 +
                                                                          [(cfg.angular_step / 2) ** 2])
            est, cov = pred, base + np.diag([g * g, g * g, g * g])
        self.correction = compose(est, inverse(odom))
        lk = self._last_key
        keyed = False
        if (lk is None or math.hypot(est[0] - lk[0], est[1] - lk[1]) >= cfg.key_distance
                or abs(wrap(est[2] - lk[2])) >= cfg.key_angle):
            # a key scan: into the map. Between key scans the map stays as it is, so small errors of
            # the matches in between do not go into the map and come back as the next reference
            self.grid.integrate(est, ranges, angles, range_min)
            self._last_key = est
            self.n_keys += 1
            keyed = True
        t3 = self.clock()
        self.timing.integrate = t3 - t2
        if cfg.loop_closure and keyed:
            self._graph_step(est, odom, ranges, angles, range_min, moved, bool(m is not None and m.matched), pts)
        self.timing.graph = self.clock() - t3
        self._last_pred = est
        self.n_scans += 1
        self.last = Estimate(stamp, est[0], est[1], est[2], np.asarray(cov, np.float64),
                             bool(m is not None and m.matched), float(m.score) if m is not None else 0.0)
        return self.last

    def map(self, crop: bool = True) -> GridMap | None:
        return None if self.grid is None else self.grid.to_grid(crop)

    # --- the back end (services/mapper/graph.py) ------------------------------------------------
    def _graph_step(self, est, odom, ranges, angles, range_min: float, moved: float, matched: bool,
                    pts: np.ndarray | None) -> None:
        """A scan that went into the map: a new node when the pose moved far enough since the last
        one (its sequential edge, every ``loop_every``-th a loop search), and the scan kept against
        its node for drawing the map again."""
        gc = self.cfg.graph
        self._path += moved
        g = self.graph
        if not len(g) or self._node_due(est):
            k = g.add_node(est)
            if pts is None:
                pts = self.points(ranges, angles, range_min)
            self._nodes.append(_Node(pts, tuple(odom), self._path))  # type: ignore[arg-type]
            self._node_scans.append([])
            if k > 0:
                self._sequential_edge(k, est, matched)
                if k % gc.loop_every == 0 and self._loop_edge(k, est) and gc.online:
                    self._optimize_if_needed()
        k = len(g) - 1
        if gc.scans_per_node and len(self._node_scans[k]) >= gc.scans_per_node:
            # a robot standing still makes no new node, and its scans would pile up on this one
            # for as long as it stands (the long-running mapper node keeps a few per node)
            return
        self._scans.append((k, relative(tuple(g.poses[k]), est), np.asarray(ranges, np.float64),
                            np.asarray(angles), range_min))
        self._node_scans[k].append(len(self._scans) - 1)

    def _node_due(self, est) -> bool:
        gc = self.cfg.graph
        last = self.graph.poses[-1]
        return (math.hypot(est[0] - last[0], est[1] - last[1]) >= gc.node_distance
                or abs(wrap(est[2] - last[2])) >= gc.node_angle)

    def _submap(self, nodes: list[int]) -> LikelihoodField:
        """The likelihood field of the scans of ``nodes`` alone (every scan kept against them, at
        the nodes' current poses; returns past ``submap_range`` left out)."""
        X = self.graph.poses
        g = LogOddsGrid(self.cfg, (float(X[nodes[0], 0]), float(X[nodes[0], 1])))
        far = self.cfg.graph.submap_range
        for n in nodes:
            for i in self._node_scans[n]:
                _, rel, ranges, angles, range_min = self._scans[i]
                g.integrate(apply(tuple(X[n]), rel), np.where(ranges <= far, ranges, np.inf), angles, range_min)
        return LikelihoodField(g)

    def _sequential_edge(self, k: int, est, matched: bool) -> None:
        """Node k from node k - 1: the whole-map match's increment (which holds to a few mm: it
        matches against everything mapped), weighed by that match's ICP information plus the
        odometry's; with no match, the odometry's increment."""
        gc = self.cfg.graph
        X = self.graph.poses
        a, b = self._nodes[k - 1].odom, self._nodes[k].odom
        std = max(gc.odom_xy * math.hypot(b[0] - a[0], b[1] - a[1]), gc.min_info_std)
        odom_info = np.diag([1 / std ** 2, 1 / std ** 2, 1 / gc.odom_theta ** 2])
        if matched and self._field is not None:
            info, _ = self.matcher.information(self._field, est, self._nodes[k].points)
            cov = np.linalg.inv(info + odom_info)
            self.graph.add_edge(k - 1, k, relative(tuple(X[k - 1]), est), information(cov, gc.min_info_std))
        else:
            self.graph.add_edge(k - 1, k, relative(a, b), odom_info)

    def _loop_edge(self, k: int, est, path: float | None = None) -> bool:
        """Node k against the scans of the nearest old node (over ``loop_min_path`` ago) and its
        neighbours; the edge only when the match is good and pins every direction."""
        gc = self.cfg.graph
        X = self.graph.poses[:k]
        now = self._path if path is None else path
        old = np.array([n.path for n in self._nodes[:k]]) <= now - gc.loop_min_path
        if not old.any():
            return False
        d = np.hypot(X[:, 0] - est[0], X[:, 1] - est[1])
        d[~old] = np.inf
        # the nearest old node in sight: one behind a wall saw that wall's other face, and a
        # likelihood field cannot tell faces apart (the match would slide by the wall's thickness)
        for j in np.argsort(d)[:gc.loop_candidates]:
            j = int(j)
            if d[j] > gc.loop_radius:
                return False
            if self._in_sight(tuple(X[j]), est):
                break
        else:
            return False
        nodes = [n for n in range(j - gc.loop_submap, j + gc.loop_submap + 1) if 0 <= n < k and old[n]]
        field_ = self._submap(nodes)
        m = self._loop_matcher.match(field_, est, self._nodes[k].points)
        if not m.matched or m.score < gc.loop_min_score:
            return False
        if (math.hypot(m.pose[0] - est[0], m.pose[1] - est[1]) > gc.loop_max_jump
                or abs(wrap(m.pose[2] - est[2])) > gc.loop_max_turn):
            return False
        info = self._edge_information(field_, m.pose, k)
        if 1.0 / math.sqrt(max(np.linalg.eigvalsh(info[:2, :2]).min(), 1e-12)) > gc.loop_max_std:
            return False  # a direction the old scans do not pin (a corridor's axis)
        self.graph.add_edge(j, k, relative(tuple(X[j]), m.pose), info * gc.loop_info_scale, loop=True)
        self._pending_loops += 1
        return True

    def _in_sight(self, a, b) -> bool:
        """No occupied cell of the map on the segment between the positions a and b."""
        g = self.grid
        assert g is not None
        res = self.cfg.resolution
        r, c = trace_cells([(a[1] - g.origin[1]) / res], [(a[0] - g.origin[0]) / res],
                           [(b[1] - g.origin[1]) / res], [(b[0] - g.origin[0]) / res])
        ok = (r >= 0) & (r < g.shape[0]) & (c >= 0) & (c < g.shape[1])
        return not bool((g.L[r[ok], c[ok]] > self.cfg.l_occ_thresh).any())

    def _edge_information(self, field_: LikelihoodField, pose, k: int) -> np.ndarray:
        """The match's information (ScanMatcher.information), no std under ``min_info_std``."""
        info, _ = self.matcher.information(field_, pose, self._nodes[k].points)
        cov = np.linalg.inv(info + np.eye(3) * 1e-2)  # ~10 m / 10 rad where nothing pins it
        return information(cov, self.cfg.graph.min_info_std)

    def _optimize_if_needed(self, final: bool = False) -> None:
        """Optimise when loop edges disagree with the poses: online, the newest edges by
        ``optimize_residual``; at the end (``final``), any loop edge by ``final_residual`` (where
        every loop agrees with the poses to a few mm, the match tracked the site and an
        optimisation would only add the loop matches' own noise to the map). Then draw the map
        again and move the live pose along."""
        gc = self.cfg.graph
        if not self._pending_loops:
            return
        e = self.graph.errors()
        if final:
            e = e[np.asarray(self.graph.loop, bool)]
            limit = gc.final_residual
        else:
            e, limit = e[-3:], gc.optimize_residual
        if np.hypot(e[:, 0], e[:, 1]).max() < limit and np.abs(e[:, 2]).max() < limit:
            return
        before = tuple(self.graph.poses[-1])
        moved = self.graph.optimize(gc.iterations, robust=gc.robust_phi)
        self._pending_loops = 0
        self.n_optimized += 1
        if moved < 1e-3:
            return
        after = tuple(self.graph.poses[-1])
        self.correction = compose(compose(after, inverse(before)), self.correction)
        self._rebuild()

    def _rebuild(self, cfg: MapperConfig | None = None) -> None:
        """The grid drawn again from every scan at its node's optimised pose (marked as ``cfg``
        says; this mapper's own by default)."""
        X = self.graph.poses
        grid = LogOddsGrid(cfg or self.cfg, (float(X[0, 0]), float(X[0, 1])))
        for k, rel, ranges, angles, range_min in self._scans:
            grid.integrate(apply(tuple(X[k]), rel), ranges, angles, range_min)
        grid.shape_version = (self.grid.shape_version + 1) if self.grid is not None else 0
        self.grid = grid
        self._field = None
        self.n_rebuilt += 1

    def finalize(self) -> None:
        """The end of a mapping run: one optimisation over the loop edges still pending (those
        whose error was too small to trigger one), the map drawn again; the second pass
        (``second_pass``); the site's axes as heading factors (``site_axes``) and, where they
        corrected the headings, every scan mapped again at them (``_remap_at_headings``); the map
        drawn once more with fitted surface normals (``final_normal_fit``); and the surface margin
        fitted to the map's faces (``fit_surface_margin``)."""
        if self.cfg.loop_closure and len(self.graph):
            self._optimize_if_needed(final=True)
        if self.cfg.second_pass and self.match_scans and len(self._log) >= 50:
            self._second_pass()
        if self.cfg.site_axes is not None and self.cfg.loop_closure and self.match_scans:
            self._site_axes(self.cfg.site_axes)
            if self.axes_applied and self.cfg.site_axes.remap_theta > 0:
                self._remap_at_headings(self.cfg.site_axes.remap_theta)
        if self.cfg.final_normal_fit and self.grid is not None and self._whole_log:
            # the final map's marks along fitted normals (fitted_normals); the live map keeps the
            # +-1 chord, so the exploration does not change with it
            self._rebuild(replace(self.cfg, normal_fit=self.cfg.final_normal_fit))
            self.normals_fitted = True
        if self.cfg.fit_surface_margin and self.grid is not None:
            # over the whole site's faces: where they lie against the lattice (lattice_margin). The
            # live map keeps the fixed margin, so the exploration does not change with the fit
            self.grid.margin = self.grid.fitted_margin()

    def _site_axes(self, ac: SiteAxesConfig) -> None:
        """Each node's heading modulo 90 degrees from its own scan (axis_rotation), the axes'
        direction in the map from them, weighed toward node 0; when the graph's headings disagree with
        them by ``trigger`` (their p90), one more optimisation with them as heading factors, and the
        map drawn again."""
        g = self.graph
        if len(g) < ac.min_nodes:
            return
        z = np.full(len(g), np.nan)
        for k, scans in enumerate(self._node_scans):
            if not scans:
                continue
            _, rel, ranges, angles, _ = self._scans[scans[0]]
            p = axis_rotation(ranges, angles, float(g.poses[k, 2] + rel[2]), ac, self.cfg.max_range)
            if p is not None:
                z[k] = p - rel[2]  # the node's own heading, less the axes' direction
        ok = np.isfinite(z)
        if ok.sum() < ac.min_nodes:
            return
        # the axes' direction in the map's frame (node 0's, held fixed): every node's measurement
        # against its heading, weighed by how closely the chain ties that heading to node 0's, as
        # a joint fit would: a measurement's variance plus one edge's per node between them. Node
        # 0's scans alone miss by up to 0.3 degree where they see little (gen:warehouse:seed=3:
        # 0.901 -> 0.785); the plain mean over the nodes keeps the mean heading the drift left
        # (gen:corridor:seed=1: 0.842 -> 0.795)
        k = np.arange(len(g))[ok]
        w = 1.0 / (ac.std ** 2 + (self.cfg.graph.min_info_std ** 2) * k)
        axes = float(np.angle((w * np.exp(4j * (g.poses[ok, 2] - z[ok]))).sum()) / 4)
        priors = HeadingPriors(z + axes, ac.std, ac.gate)
        res = np.abs(priors.residuals(g.poses[:, 2]))
        self.axes_residual = float(np.percentile(res[np.isfinite(res)], 90))
        if self.axes_residual < ac.trigger:
            return
        g.optimize(ac.iterations, robust=self.cfg.graph.robust_phi, headings=priors)
        self.axes_applied = True
        self._rebuild()

    def fitted_drift(self) -> float:
        """The odometry's heading drift (rad/s) over the run: the least-squares slope of the
        odometry's heading minus the estimate's, against time."""
        t = np.array([r[0] for r in self._log])
        d = np.unwrap(np.array([r[1][2] - r[5] for r in self._log]))
        if len(t) < 2 or np.ptp(t) <= 0:
            return 0.0
        return float(np.polyfit(t - t[0], d, 1)[0])

    def scan_poses(self) -> np.ndarray:
        """[n, 3]: every kept scan's pose, at its node's current (optimised) pose."""
        X = self.graph.poses
        return np.array([apply(tuple(X[k]), rel) for k, rel, *_ in self._scans]).reshape(-1, 3)

    def consistency(self, every: int = 5) -> float:
        """How well the map explains its own scans: the mean fine likelihood-field value of every
        ``every``-th kept scan's points at its final pose (higher: walls drawn once, not smeared or
        doubled by a drifted pose). Needs loop_closure (the scans kept against their nodes)."""
        if self.grid is None or not self._scans:
            return 0.0
        f = LikelihoodField(self.grid)
        vals = []
        for (_, _, ranges, angles, range_min), (x, y, th) in zip(self._scans[::every], self.scan_poses()[::every]):
            pts = self.points(ranges, angles, range_min)
            if len(pts):
                c, s = math.cos(th), math.sin(th)
                vals.append(float(f.value(x + c * pts[:, 0] - s * pts[:, 1], y + s * pts[:, 0] + c * pts[:, 1]).mean()))
        return float(np.mean(vals)) if vals else 0.0

    @property
    def _whole_log(self) -> bool:
        """Every logged scan kept against its node (agv map's mapper), so the log can be mapped again
        and the map drawn from all of it; the long-running node keeps a few scans per node."""
        return bool(self._log) and len(self._log) == len(self._scans)

    def _pass_config(self, **changes) -> MapperConfig:
        """The config of a pass over the log inside finalize: this one's, less finalize's own steps
        (they run once, on the pass that is kept)."""
        return replace(self.cfg, second_pass=False, fit_surface_margin=False, site_axes=None, final_normal_fit=0,
                       **changes)

    def _second_pass(self) -> None:
        """Map every scan again with the heading filter, started from the drift this run's
        estimates show, and keep whichever map explains its scans better (``consistency``). Where
        the pose drifted along unmapped corridors (a maze) the filter holds it; where the matches
        held it already (an open warehouse) the first map stays."""
        if not self.cfg.loop_closure:
            return
        cfg = self._pass_config(heading_filter=HeadingFilterConfig(drift=self.fitted_drift()))
        other = Mapper(cfg, clock=self.clock)
        for stamp, odom, ranges, angles, range_min, _ in self._log:
            other.update(stamp, odom, ranges, angles, range_min)
        other.finalize()
        first, second = self.consistency(), other.consistency()
        self.consistency_scores = (first, second)
        if second > first:
            self._adopt(other)
            self.second_pass_kept = True

    def _adopt(self, other: Mapper) -> None:
        """Take another pass's graph, scans and map as this one's (keeping this run's log, its
        config and what finalize recorded so far)."""
        keep = {k: self.__dict__[k] for k in ("_log", "consistency_scores", "second_pass_kept",
                                              "axes_residual", "axes_applied", "headings_remapped", "normals_fitted",
                                              "grid_before_remap")}
        self.__dict__.update({k: v for k, v in other.__dict__.items() if k != "cfg"})
        self.__dict__.update(keep)

    def _remap_at_headings(self, theta_std: float) -> None:
        """Every scan matched again, its heading held to the graph's corrected one.

        Along an unmapped corridor the live match keeps the robot in line with the walls it has
        just drawn at its own drifting heading, so an error of the heading turns into a sideways
        drift of the position (maze, seed 2: 2 mm a node, 35 mm over a corridor), which the
        sequential edges keep after the site's axes have put the headings right. So the log is
        mapped once more by a fresh mapper whose prediction is the odometry's own increments
        turned by each scan's corrected heading, with that heading as the match's prior (std
        ``theta_std``), and its map is the final one."""
        if not self._whole_log:
            return
        heads = self.scan_poses()[:, 2]
        cfg = self._pass_config(heading_filter=None, prior_theta=theta_std)
        other = Mapper(cfg, clock=self.clock)
        pred: tuple[float, float, float] | None = None
        last_odom = self._log[0][1]
        for (stamp, odom, ranges, angles, range_min, _), th in zip(self._log, heads):
            if pred is None:
                pred = (float(odom[0]), float(odom[1]), float(th))
            else:
                # the odometry's increment (good to a mm between scans), turned by the corrected heading
                dx, dy, _ = relative(tuple(last_odom), tuple(odom))
                c, s = math.cos(pred[2]), math.sin(pred[2])
                pred = (pred[0] + c * dx - s * dy, pred[1] + s * dx + c * dy, float(th))
            other.update(stamp, pred, ranges, angles, range_min)
            last_odom = odom
        other.finalize()
        self.grid_before_remap = self.grid
        self._adopt(other)
        self.headings_remapped = True


class HeadingFilter:
    """The Kalman filter of HeadingFilterConfig: state [heading error, drift], the odometry's
    heading increment minus drift * dt as the motion, the match's heading as the measurement."""

    def __init__(self, cfg: HeadingFilterConfig) -> None:
        self.cfg = cfg
        self.drift = cfg.drift
        self.P = np.diag([0.0, cfg.drift_std ** 2])
        self._last: tuple[float, tuple[float, float, float]] | None = None  # (stamp, raw odometry)
        self._corrected: tuple[float, float, float] | None = None

    @property
    def heading_std(self) -> float:
        return float(math.sqrt(max(self.P[0, 0], 1e-12)))

    def predict(self, stamp: float, odom: tuple[float, float, float]) -> tuple[float, float, float]:
        """The odometry pose with the drift taken out (integrated from the first one)."""
        if self._last is None or self._corrected is None:
            self._last, self._corrected = (stamp, odom), odom
            return odom
        t0, o0 = self._last
        dt = max(stamp - t0, 0.0)
        inc = list(relative(o0, odom))
        turn = abs(inc[2])
        inc[2] -= self.drift * dt
        self._corrected = apply(self._corrected, (inc[0], inc[1], inc[2]))
        self._last = (stamp, odom)
        c = self.cfg
        F = np.array([[1.0, -dt], [0.0, 1.0]])
        Q = np.diag([c.heading_noise ** 2 + (c.turn_noise * turn) ** 2, c.drift_walk ** 2 * dt])
        self.P = F @ self.P @ F.T + Q
        return self._corrected

    def correct(self, innovation: float, info: np.ndarray, prior_xy: float) -> None:
        """The match moved the heading by ``innovation`` from the prediction, with the prediction
        as its prior; ``info`` is its ICP information (ScanMatcher.information). The data-only
        heading measurement follows from the two, and updates the drift through their correlation."""
        # the heading's information, its x, y marginalised with their prior
        hxy = info[:2, :2] + np.eye(2) / prior_xy ** 2
        h = float(info[2, 2] - info[2, :2] @ np.linalg.solve(hxy, info[:2, 2]))
        if h <= 1e-6 or self.P[0, 0] <= 1e-18:  # no heading information, or a prediction already exact
            return
        z = innovation * (h + 1.0 / self.P[0, 0]) / h  # the heading the data alone say, less the prediction
        K = self.P[:, 0] / (self.P[0, 0] + 1.0 / h)
        self.drift += float(K[1] * z)
        self.P = self.P - np.outer(K, self.P[0, :])


# ---------------------------------------------------------------------------- localisation
def grid_from_map(grid: GridMap, cfg: MapperConfig = MapperConfig()) -> LogOddsGrid:
    """A known map (map_server's trinary cells) as a LogOddsGrid: occupied at l_max, free at l_min,
    each occupied cell's hit point its centre (all a loaded map can say)."""
    if abs(grid.resolution - cfg.resolution) > 1e-9:
        cfg = replace(cfg, resolution=grid.resolution)
    g = LogOddsGrid(cfg, size=cfg.resolution)
    g.origin = (float(grid.origin[0]), float(grid.origin[1]))
    data = np.asarray(grid.data)
    g.L = np.zeros(data.shape, np.float32)
    g.L[data == OCCUPIED] = cfg.l_max
    g.L[data == FREE] = cfg.l_min
    g.hits = np.zeros(data.shape + (5,), np.float32)
    r, c = np.nonzero(data == OCCUPIED)
    x, y = grid.cell_to_world(r, c)
    g.hits[r, c] = np.stack([x, y, np.ones_like(x), x, y], 1)
    g.updates = 1
    g.shape_version += 1
    return g


@dataclass
class Localizer:
    """Scan-to-map localisation on a known map: the mapper's matcher against a fixed grid (nothing
    is added to the map), from an initial pose; publishes what Mapper.update returns."""

    grid: GridMap
    initial: tuple[float, float, float]
    # a looser prior than the mapper's: the initial pose is only roughly known (a map is fixed, so
    # a match cannot drag the reference along with it)
    cfg: MapperConfig = field(default_factory=lambda: MapperConfig(prior_xy=0.05, prior_theta=math.radians(3.0)))

    def __post_init__(self) -> None:
        self.map = grid_from_map(self.grid, self.cfg)
        self.field = LikelihoodField(self.map)
        self.matcher = ScanMatcher(self.map.cfg)
        self.correction: tuple[float, float, float] | None = None
        self.n_matched = 0

    def update(self, stamp: float, odom: tuple[float, float, float], ranges: np.ndarray,
               angles: np.ndarray, range_min: float = 0.0) -> Estimate:
        if self.correction is None:  # the first odometry is at the initial pose
            self.correction = compose(self.initial, inverse(odom))
        pred = compose(self.correction, odom)
        idx, pts, _ = scan_points(ranges, angles, self.map.cfg, range_min)
        pts = pts[idx % self.map.cfg.beam_stride == 0]
        m = self.matcher.match(self.field, pred, pts)
        est = m.pose if m.matched else pred
        self.n_matched += int(m.matched)
        self.correction = compose(est, inverse(odom))
        return Estimate(stamp, est[0], est[1], est[2], np.asarray(m.cov, np.float64), m.matched, m.score)
