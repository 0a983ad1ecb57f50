"""The mapper's core: log-odds updates, ray-traced free space, scan matching, drift correction."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from common.grid import FREE, OCCUPIED, UNKNOWN
from services.mapper.core import (
    HeadingFilter,
    HeadingFilterConfig,
    LikelihoodField,
    LogOddsGrid,
    Mapper,
    MapperConfig,
    ScanMatcher,
    SiteAxesConfig,
    axis_aligned_faces,
    axis_rotation,
    compose,
    face_offsets,
    fitted_normals,
    inverse,
    lattice_margin,
    scan_points,
    trace_cells,
)

ANGLES = -math.pi / 2 + math.pi / 360 / 2 + np.arange(360) * math.pi / 360  # the sim's 180 deg lidar
# a 6 x 4 m room (walls' inner faces) with two boxes: (xmin, ymin, xmax, ymax)
ROOM = (-3.0, -2.0, 3.0, 2.0)
BOXES = ((0.5, 0.4, 1.3, 1.0), (-1.6, -1.4, -1.0, -0.6))


def cast(pose, angles=ANGLES, room=ROOM, boxes=BOXES) -> np.ndarray:
    """Exact ranges from pose to the room's inner walls and the boxes (slab method)."""
    x, y, th = pose
    a = th + angles
    dx, dy = np.cos(a), np.sin(a)
    with np.errstate(divide="ignore", invalid="ignore"):
        tx = np.where(dx > 0, (room[2] - x) / dx, (room[0] - x) / dx)
        ty = np.where(dy > 0, (room[3] - y) / dy, (room[1] - y) / dy)
        t = np.minimum(np.where(np.isfinite(tx) & (tx > 0), tx, np.inf), np.where(np.isfinite(ty) & (ty > 0), ty, np.inf))
        for x0, y0, x1, y1 in boxes:
            t1x, t2x = (x0 - x) / dx, (x1 - x) / dx
            t1y, t2y = (y0 - y) / dy, (y1 - y) / dy
            tmin = np.maximum(np.minimum(t1x, t2x), np.minimum(t1y, t2y))
            tmax = np.minimum(np.maximum(t1x, t2x), np.maximum(t1y, t2y))
            hit = (tmax >= tmin) & (tmin > 0)
            t = np.where(hit & (tmin < t), tmin, t)
    return t


# ---------------------------------------------------------------------------- log-odds
def test_log_odds_update_hand_computed():
    cfg = MapperConfig(l_occ=0.85, l_free=-0.4, l_min=-2.0, l_max=3.5)
    g = LogOddsGrid(cfg, center=(0.0, 0.0), size=4.0)
    # one beam straight along +x from the centre of cell (r, c) of (0.025, 0.025): 0.975 m -> a face
    # at x = 1.0 (a cell boundary); the hit 0.025 further in lies in the column of x in [1.0, 1.05)
    pose = (0.025, 0.025, 0.0)
    g.integrate(pose, np.array([0.975]), np.array([0.0]))
    r, c0 = g.cell(0.025, 0.025)
    _, c_hit = g.cell(1.025, 0.025)
    row = g.L[int(r)]
    assert row[int(c_hit)] == pytest.approx(0.85)
    assert np.allclose(row[int(c0):int(c_hit)], -0.4)  # the robot's cell up to the one before the hit
    assert row[int(c_hit) + 1] == 0.0 and row[int(c0) - 1] == 0.0  # beyond the hit / behind: untouched
    # a second and third scan: hit 0.85 * 3 = 2.55; free -0.4 * 3 = -1.2
    for _ in range(2):
        g.integrate(pose, np.array([0.975]), np.array([0.0]))
    assert g.L[int(r), int(c_hit)] == pytest.approx(2.55)
    assert g.L[int(r), int(c0)] == pytest.approx(-1.2)
    # clamped: after 10 scans the hit sits at l_max, the free cells at l_min
    for _ in range(7):
        g.integrate(pose, np.array([0.975]), np.array([0.0]))
    assert g.L[int(r), int(c_hit)] == pytest.approx(3.5)
    assert g.L[int(r), int(c0)] == pytest.approx(-2.0)
    # trinary with map_server's thresholds: p > 0.65 occupied, p < 0.196 free (L < -1.41)
    t = g.trinary()
    assert t[int(r), int(c_hit)] == OCCUPIED and t[int(r), int(c0)] == FREE and t[0, 0] == UNKNOWN
    # a clamped occupied cell becomes free again after enough passes: 3.5 - 0.4 k < -1.41 -> k = 13
    g2 = LogOddsGrid(cfg, center=(0.0, 0.0), size=4.0)
    g2.L[int(r), int(c_hit)] = 3.5
    for _ in range(13):
        g2.integrate(pose, np.array([2.0]), np.array([0.0]))  # passes through the old hit
    assert g2.L[int(r), int(c_hit)] == pytest.approx(3.5 - 13 * 0.4)
    assert g2.trinary()[int(r), int(c_hit)] == FREE


def test_log_odds_one_update_per_cell_per_scan_and_hits_win():
    cfg = MapperConfig()
    g = LogOddsGrid(cfg, center=(0.0, 0.0), size=4.0)
    pose = (0.025, 0.025, 0.0)
    # two nearly equal beams cross the same cells: each cell is freed once, not twice; the second
    # beam's end lies on the first beam's way: it is a hit there, not also freed
    g.integrate(pose, np.array([0.975, 0.475]), np.array([0.0, 0.0]))
    r, c0 = g.cell(*pose[:2])
    _, c_short = g.cell(0.525, 0.025)
    _, c_long = g.cell(1.025, 0.025)
    row = g.L[int(r)]
    assert row[int(c_short)] == pytest.approx(cfg.l_occ)
    assert row[int(c_long)] == pytest.approx(cfg.l_occ)
    assert np.allclose(row[int(c0):int(c_short)], cfg.l_free)
    assert np.allclose(row[int(c_short) + 1:int(c_long)], cfg.l_free)


def test_no_return_says_nothing():
    g = LogOddsGrid(MapperConfig(), center=(0.0, 0.0), size=4.0)
    g.integrate((0.0, 0.0, 0.0), np.array([np.inf, np.nan, 20.0]), np.array([0.0, 0.5, 1.0]))
    assert not g.L.any()


# ---------------------------------------------------------------------------- ray tracing
def centres(*a):
    return [np.asarray(v, float) + 0.5 for v in a]


def test_ray_traced_cells_of_a_known_beam():
    # from the centre of cell (0, 0) to that of (2, 5): Bresenham's cells, the end excluded
    rows, cols = trace_cells(*centres([0], [0], [2], [5]))
    assert list(zip(rows.tolist(), cols.tolist())) == [(0, 0), (0, 1), (1, 2), (1, 3), (2, 4)]
    # steep, negative: (0, 0) -> (-4, 1)
    rows, cols = trace_cells(*centres([0], [0], [-4], [1]))
    assert list(zip(rows.tolist(), cols.tolist())) == [(0, 0), (-1, 0), (-2, 1), (-3, 1)]
    # several beams at once, concatenated; a zero-length beam gives nothing
    rows, cols = trace_cells(*centres([0, 3, 1], [0, 3, 1], [0, 3, 1], [3, 3, -1]))
    assert list(zip(rows.tolist(), cols.tolist())) == [(0, 0), (0, 1), (0, 2), (1, 1), (1, 0)]


def test_a_beam_from_inside_a_cell_stays_on_the_ray():
    """A beam from y = 0.2 (low in its row) to y = -0.4 over 10 cells: the samples follow the
    ray, which leaves row 0 after a third of the way (y 0.2 -> 0 at k = 3.3), where a centre-to-centre
    line (row 0 -> row -1) would stay in row 0 for half of it."""
    rows, cols = trace_cells(np.array([0.2]), np.array([0.5]), np.array([-0.4]), np.array([10.5]))
    assert cols.tolist() == list(range(10))
    assert rows.tolist() == [0, 0, 0, 0, -1, -1, -1, -1, -1, -1]


def test_free_space_of_a_diagonal_beam_in_the_grid():
    cfg = MapperConfig(hit_depth=0.0)
    g = LogOddsGrid(cfg, center=(0.0, 0.0), size=2.0)
    # from the centre of a cell, 45 degrees, to the centre of the cell 4 up and 4 right
    x0, y0 = g.origin[0] + 10.5 * 0.05, g.origin[1] + 10.5 * 0.05
    g.integrate((x0, y0, 0.0), np.array([4 * 0.05 * math.sqrt(2)]), np.array([math.pi / 4]))
    freed = set(zip(*np.nonzero(g.L < 0)))
    assert freed == {(10, 10), (11, 11), (12, 12), (13, 13)}
    assert set(zip(*np.nonzero(g.L > 0))) == {(14, 14)}


def test_grid_grows_on_the_lattice_and_keeps_what_it_had():
    cfg = MapperConfig()
    g = LogOddsGrid(cfg, center=(0.0, 0.0), size=2.0)
    g.integrate((0.0, 0.0, 0.0), np.array([0.5]), np.array([0.0]))
    before = g.to_grid(crop=True)
    g.integrate((0.0, 0.0, 0.0), np.array([5.0]), np.array([math.pi / 2]))  # 5 m up: past the edge
    h, w = g.shape
    assert g.origin[1] + h * cfg.resolution > 5.0
    for v in g.origin:
        assert abs(v / cfg.resolution - round(v / cfg.resolution)) < 1e-6
    r, c = g.cell(0.53, 0.0)
    assert g.L[int(r), int(c)] > 0  # the first hit survived the growth
    assert before.data.max() == OCCUPIED


# ---------------------------------------------------------------------------- scan matching
def room_map(poses, cfg=MapperConfig()) -> LogOddsGrid:
    g = LogOddsGrid(cfg, center=(0.0, 0.0))
    for p in poses:
        for _ in range(5):
            g.integrate(p, cast(p), ANGLES)
    return g


def test_room_map_has_walls_where_they_are():
    g = room_map([(0.0, 0.0, 0.0), (0.0, 0.0, math.pi), (-2.0, 1.0, -math.pi / 2)])
    grid = g.to_grid(crop=False)
    # the inner face of the right wall at x = 3.0: the cell [3.0, 3.05) is occupied, [2.95, 3.0) free
    r, c = grid.world_to_cell(3.025, 0.0)
    assert grid.data[int(r), int(c)] == OCCUPIED
    r, c = grid.world_to_cell(2.975, 0.0)
    assert grid.data[int(r), int(c)] == FREE


@pytest.mark.parametrize("offset", [(0.15, 0.0, 4.0), (-0.1, 0.12, -4.0), (0.0, -0.15, 2.5)])
def test_scan_matching_recovers_a_known_offset(offset):
    # a guess this far off is not a tracking prediction (good to ~1 mm per scan, which the default
    # prior says): the prior is made as loose as the guess is
    cfg = MapperConfig(prior_xy=0.5, prior_theta=math.radians(20.0))
    g = room_map([(0.0, 0.0, 0.0), (0.0, 0.0, math.pi), (0.0, 0.0, math.pi / 2), (0.0, 0.0, -math.pi / 2)], cfg)
    field_ = LikelihoodField(g)
    truth = (0.3, -0.2, math.radians(20.0))
    rng = np.random.default_rng(3)
    ranges = cast(truth) + rng.normal(0.0, 0.01, len(ANGLES))  # the sim's lidar noise
    mp = Mapper(cfg)
    pts = mp.points(ranges, ANGLES)
    guess = (truth[0] + offset[0], truth[1] + offset[1], truth[2] + math.radians(offset[2]))
    m = ScanMatcher(cfg).match(field_, guess, pts)
    assert m.matched and m.score > 0.6
    assert math.hypot(m.pose[0] - truth[0], m.pose[1] - truth[1]) < 0.02
    assert abs(m.pose[2] - truth[2]) < math.radians(0.5)
    assert m.cov.shape == (3, 3) and np.allclose(m.cov, m.cov.T)
    assert np.all(np.linalg.eigvalsh(m.cov) > 0) and math.sqrt(m.cov[0, 0]) < 0.1


def test_covariance_is_larger_along_a_corridor():
    """In a long corridor the scan pins the pose across it, not along it: the spread shows it."""
    cfg = MapperConfig()
    room = (-20.0, -0.8, 20.0, 0.8)
    g = LogOddsGrid(cfg, center=(0.0, 0.0))
    for th in (0.0, math.pi):
        for _ in range(3):
            ranges = cast((0.0, 0.0, th), room=room, boxes=())
            ranges[ranges > cfg.max_range] = np.inf
            g.integrate((0.0, 0.0, th), ranges, ANGLES)
    ranges = cast((0.0, 0.0, 0.0), room=room, boxes=())
    ranges[ranges > cfg.max_range] = np.inf
    m = ScanMatcher(cfg).match(LikelihoodField(g), (0.0, 0.0, 0.0), Mapper(cfg).points(ranges, ANGLES))
    assert m.cov[0, 0] > 4 * m.cov[1, 1]


def test_an_empty_map_or_too_few_points_keep_the_prediction():
    cfg = MapperConfig()
    g = LogOddsGrid(cfg)
    m = ScanMatcher(cfg).match(LikelihoodField(g), (1.0, 2.0, 0.3), np.ones((100, 2)))
    assert not m.matched and m.pose == (1.0, 2.0, 0.3)
    g = room_map([(0.0, 0.0, 0.0)])
    m = ScanMatcher(cfg).match(LikelihoodField(g), (1.0, 2.0, 0.3), np.ones((5, 2)))
    assert not m.matched


# ---------------------------------------------------------------------------- drift correction
def test_pose_algebra():
    a, b = (1.0, 2.0, 0.7), (-0.3, 0.5, -1.2)
    ab = compose(a, b)
    back = compose(inverse(a), ab)
    assert np.allclose(back, b)
    assert np.allclose(compose(a, inverse(a)), (0.0, 0.0, 0.0), atol=1e-12)


def test_mapper_takes_the_drift_out_of_the_odometry():
    """A scripted drive in the room with odometry whose heading drifts 0.5 deg/s and speed reads 2 %
    long: the mapper's pose stays on the truth while the odometry walks off."""
    cfg = MapperConfig()
    mp = Mapper(cfg)
    rng = np.random.default_rng(0)
    truth = (1.0, -1.6, 0.0)  # a circle of radius 0.8 round (1.0, -0.8), clear of the boxes
    odom = truth
    dt, drift = 0.1, math.radians(0.5)
    errs, odom_errs = [], []
    for k in range(300):  # 30 s, one and a bit loops
        v, w = 0.2, 0.25
        nx = compose(truth, (v * dt, 0.0, w * dt))
        ranges = cast(nx) + rng.normal(0.0, 0.01, len(ANGLES))
        odom = compose(odom, (v * 1.02 * dt, 0.0, (w + drift) * dt))
        truth = nx
        est = mp.update(k * dt, odom, ranges, ANGLES)
        errs.append(math.hypot(est.x - truth[0], est.y - truth[1]))
        odom_errs.append(math.hypot(odom[0] - truth[0], odom[1] - truth[1]))
        assert est.cov.shape == (3, 3)
    assert max(errs) < 0.05, max(errs)
    assert odom_errs[-1] > 0.1  # the odometry alone did drift
    assert mp.n_matched > 250


def test_the_heading_filter_learns_a_constant_drift():
    """Odometry whose heading drifts 0.5 deg/s, matches that give the true heading with 0.03 degree
    of noise (their information h = 1 / sigma^2): the filter's drift reaches the odometry's, and its
    corrected odometry keeps the heading the match would have given."""
    rng = np.random.default_rng(3)
    drift, dt, sigma = math.radians(0.5), 0.1, math.radians(0.03)
    f = HeadingFilter(HeadingFilterConfig(drift=0.0, drift_std=math.radians(1.0)))
    truth, odom, est_th = 0.0, (0.0, 0.0, 0.0), 0.0
    info = np.diag([1e6, 1e6, 1.0 / sigma ** 2])
    for k in range(600):  # 60 s, turning slowly
        w = 0.2 * math.sin(k / 50)
        truth += w * dt
        odom = compose(odom, (0.02, 0.0, (w + drift) * dt))
        pred = f.predict(k * dt, odom)
        # the mapper's estimate tracks the corrected odometry through its correction; here the
        # correction is the difference itself: the innovation is the truth (+ noise) minus the prediction
        innovation = math.remainder(truth + rng.normal(0.0, sigma) - (pred[2] + est_th), 2 * math.pi)
        before = f.heading_std
        f.correct(innovation, info, 0.02)
        est_th += innovation * (1 / sigma ** 2) / (1 / sigma ** 2 + 1 / before ** 2)  # what the ICP with this prior gives
    assert abs(f.drift - drift) < math.radians(0.02), math.degrees(f.drift)
    assert f.heading_std < math.radians(0.05)


def test_the_second_pass_fits_the_drift_and_keeps_the_more_consistent_map():
    """The drifting drive of the test above, mapped with second_pass: the fitted drift is the
    odometry's 0.5 deg/s, and finalize keeps the map whose scans fit it best (its last drawing,
    with fitted normals, off: that map is another one, test_finalize_draws_the_final_map_...)."""
    mp = Mapper(MapperConfig(second_pass=True, final_normal_fit=0))
    rng = np.random.default_rng(0)
    truth = odom = (1.0, -1.6, 0.0)
    dt, drift = 0.1, math.radians(0.5)
    for k in range(200):
        v, w = 0.2, 0.25
        nx = compose(truth, (v * dt, 0.0, w * dt))
        odom = compose(odom, (v * 1.02 * dt, 0.0, (w + drift) * dt))
        truth = nx
        mp.update(k * dt, odom, cast(nx) + rng.normal(0.0, 0.01, len(ANGLES)), ANGLES)
    assert abs(mp.fitted_drift() - drift) < math.radians(0.05), math.degrees(mp.fitted_drift())
    first = mp.consistency()
    mp.finalize()
    assert mp.consistency_scores is not None and mp.consistency_scores[0] == pytest.approx(first)
    assert mp.consistency() == pytest.approx(max(mp.consistency_scores))
    assert mp.second_pass_kept == (mp.consistency_scores[1] > mp.consistency_scores[0])
    assert mp.grid is not None and mp.grid.margin is not None  # the margin fitted after the pass


def test_a_face_inside_a_cell_marks_that_cell_and_one_on_a_boundary_no_more():
    """A wall face at x = 3.03 covers the cell [3.0, 3.05) in part (the world's raster marks it):
    the mean of the measured surface points shows it; a face at x = 3.0 does not mark [2.95, 3.0)."""
    rng = np.random.default_rng(1)
    for face, cell_x, want in ((3.03, 3.025, OCCUPIED), (3.0, 2.975, FREE)):
        room = (-3.0, -2.0, face, 2.0)
        g = LogOddsGrid(MapperConfig(), center=(0.0, 0.0))
        for k in range(8):
            p = (0.0, 0.3 * (k - 4) / 4, 0.2 * (k - 4) / 4)  # a few poses: oblique views too
            g.integrate(p, cast(p, room=room, boxes=()) + rng.normal(0.0, 0.01, len(ANGLES)), ANGLES)
        t = g.trinary()
        r, c = g.cell(cell_x, 0.0)
        assert (t[int(r), int(c)] == OCCUPIED) == (want == OCCUPIED), (face, t[int(r), int(c)])
        _, c_in = g.cell(3.075, 0.0)
        assert t[int(r), int(c_in)] == OCCUPIED


def test_off_the_lattice_a_face_a_few_mm_into_a_cell_marks_it():
    """A face at x = 3.042 covers 8 mm of the cell [3.0, 3.05) (the world's raster marks any
    overlap). In a room whose walls lie off the lattice, as a real site's and the generated worlds'
    do, the margin fitted at the end of a run (lattice_margin: no faces on the lattice lines) is under
    a millimetre, so the mean surface point marks the cell; a fixed 1 cm margin would leave it free."""
    rng = np.random.default_rng(2)
    g = LogOddsGrid(MapperConfig(), center=(0.0, 0.0))
    room = (-3.013, -2.027, 3.042, 2.018)
    for k in range(8):
        p = (0.0, 0.3 * (k - 4) / 4, 0.2 * (k - 4) / 4)
        g.integrate(p, cast(p, room=room, boxes=()) + rng.normal(0.0, 0.01, len(ANGLES)), ANGLES)
    g.margin = g.fitted_margin()  # what Mapper.finalize does
    assert g.margin < 0.001
    r, c = g.cell(3.025, 0.0)
    assert g.surface_cells()[int(r), int(c)]
    assert g.trinary()[int(r), int(c)] == OCCUPIED
    assert not g.surface_cells(margin=0.01)[int(r), int(c)]


def _margin_by_hand(*on_line: tuple[float, float], res: float = 0.05) -> float:
    """The smallest t where (1-w)/res Phi(t/s1) > sum_i w_i phi(t; s_i) + (1-w)/res (1 - Phi(t/s1)),
    for the on-line components (w_i, s_i), w = sum w_i, by bisection."""
    w, s1 = sum(wi for wi, _ in on_line), on_line[0][1]

    def f(t: float) -> float:
        phi = sum(wi * math.exp(-0.5 * (t / si) ** 2) / (si * math.sqrt(2 * math.pi)) for wi, si in on_line)
        cdf = 0.5 * (1 + math.erf(t / (s1 * math.sqrt(2))))
        return (1 - w) / res * cdf - phi - (1 - w) / res * (1 - cdf)
    lo, hi = 0.0, res / 2
    for _ in range(60):
        mid = (lo + hi) / 2
        lo, hi = (lo, mid) if f(mid) > 0 else (mid, hi)
    return hi


def test_lattice_margin_fits_where_the_faces_lie():
    rng = np.random.default_rng(0)
    # faces anywhere in their cells: none on the lines, the mean surface point's own cell decides
    m, w, _ = lattice_margin(rng.uniform(0.0, 0.025, 2000), 0.05, fallback=0.006)
    assert w < 0.05 and m <= 0.0005
    # 80 % of the faces on lattice lines, measured with 1.5 mm of error: the fit finds the mixture,
    # and its margin is the hand-solved one for w = 0.8, s = 1.5 mm (about 4.4 mm)
    d = np.r_[np.abs(rng.normal(0.0, 0.0015, 1600)), rng.uniform(0.0, 0.025, 400)]
    m, w, s = lattice_margin(d, 0.05, fallback=0.006)
    assert abs(w - 0.8) < 0.03 and abs(s - 0.0015) < 0.0002
    assert abs(m - _margin_by_hand((0.8, 0.0015))) < 3e-4 and 0.003 < m < 0.006
    # every face on a line: a neighbouring cell is never the face's (the margin is half a cell)
    m, w, _ = lattice_margin(np.abs(rng.normal(0.0, 0.0015, 500)), 0.05, fallback=0.006)
    assert w > 0.97 and m >= 0.02
    # too few faces to fit: the fallback
    assert lattice_margin(np.full(10, 0.01), 0.05, fallback=0.006)[0] == 0.006


def test_lattice_margin_on_a_lattice_site_takes_the_wide_tail_of_its_pose_error():
    """A site on the lattice (80 % of the faces on lines) whose far part is mapped worse: of the
    on-line faces, 3 in 4 are measured with 1.5 mm of error and 1 in 4 with 6 mm. One half-normal
    misses the tail (its margin is under 5 mm, so the faces measured 5-10 mm out each mark a cell
    the world's raster leaves free); the two-component rule's margin is near the hand-solved one for
    the true mixture (9.3 mm). Off the lattice the wide component is not fitted at all."""
    rng = np.random.default_rng(0)
    d = np.r_[np.abs(rng.normal(0.0, 0.0015, 3000)), np.abs(rng.normal(0.0, 0.006, 1000)), rng.uniform(0.0, 0.025, 1000)]
    m, w, s = lattice_margin(d, 0.05, fallback=0.006)
    m_one, _, _ = lattice_margin(d, 0.05, fallback=0.006, on_lattice=1.01)  # forced to one half-normal
    assert abs(w - 0.8) < 0.05 and abs(s - 0.0015) < 0.0003
    assert m_one < 0.005 and m > m_one + 0.002
    assert abs(m - _margin_by_hand((0.6, 0.0015), (0.2, 0.006))) < 0.0015
    # a site off the lattice with a few faces near lines: the one-component fit, exactly
    d = np.r_[np.abs(rng.normal(0.0, 0.004, 300)), rng.uniform(0.0, 0.025, 1700)]
    assert lattice_margin(d, 0.05, fallback=0.006) == lattice_margin(d, 0.05, fallback=0.006, on_lattice=1.01)
    # a generated clutter room's faces: most 2.5-12.5 mm off the lines (gen:clutter:seed=1, seed 0
    # of agv map). Two components would call 80 % of them on the lines with a 2 cm margin, and drop
    # their cells; the one-component fit finds few on the lines, so the two are not fitted
    d = np.r_[rng.uniform(0.0025, 0.0125, 1400), rng.uniform(0.0, 0.025, 600)]
    m, w, _ = lattice_margin(d, 0.05, fallback=0.006)
    m_two, w_two, _ = lattice_margin(d, 0.05, fallback=0.006, on_lattice=0.0)  # two fitted regardless
    assert w < 0.3 and m < 0.005
    assert w_two > 0.6 and m_two > 0.015


def test_axis_aligned_faces_by_the_principal_direction_of_their_neighbours():
    # surface points (u, v in cells) along a face at v = 8.3 (along x), one per cell of row 8
    u = np.arange(10, 20) + 0.5
    r, c, uu, vv = np.full(10, 8), np.arange(10, 20), u, np.full(10, 8.3)
    assert axis_aligned_faces((40, 40), r, c, uu, vv).all()
    # a face tilted by 2 degrees still is; one tilted by 30 degrees is not (its two end cells on
    # each side left out: their neighbourhoods are too small to say)
    t = np.arange(0.0, 14.0, 0.7)
    for deg, want in ((2.0, True), (30.0, False)):
        a = math.radians(deg)
        uu, vv = 5.0 + t * math.cos(a), 20.0 + t * math.sin(a)
        r, c = np.floor(vv).astype(int), np.floor(uu).astype(int)
        cells = np.unique(np.c_[r, c], axis=0)
        # one mean point per cell, as _faces gives
        mu = np.array([uu[(r == i) & (c == j)].mean() for i, j in cells])
        mv = np.array([vv[(r == i) & (c == j)].mean() for i, j in cells])
        got = axis_aligned_faces((40, 40), cells[:, 0], cells[:, 1], mu, mv)
        assert (got[2:-2] == want).all(), (deg, got)
    # a corner (two faces meeting): no line, the margin stands
    r = np.r_[np.full(5, 10), np.arange(11, 16)]
    c = np.r_[np.arange(10, 15), np.full(5, 10)]
    assert axis_aligned_faces((40, 40), r, c, c + 0.5, r + 0.5)[0]


def test_the_fitted_margin_holds_for_axis_faces_only():
    """A face along y measured 4 mm inside the next cell, and a face tilted by 30 degrees: with a
    fitted margin of 10 mm, the axis face marks no cell (the margin's job: a face on a lattice line,
    measured off by the pose's error), while the tilted face's cells are marked as with no margin
    (a tilted face cannot lie on a line)."""
    cfg = MapperConfig()
    res = cfg.resolution
    g = LogOddsGrid(cfg, center=(0.0, 0.0), size=4.0)
    ox, oy = g.origin

    def face(us: np.ndarray, vs: np.ndarray, nx: float, ny: float) -> None:
        # each surface point's mark half a cell into the obstacle along the normal, 10 returns each
        hu, hv = us + 0.5 * nx, vs + 0.5 * ny
        for su, sv, mu, mv in zip(us, vs, hu, hv):
            rr, cc = int(math.floor(mv)), int(math.floor(mu))
            g.L[rr, cc] = cfg.l_max
            g.hits[rr, cc] += 10 * np.array([ox + mu * res, oy + mv * res, 1.0, ox + su * res, oy + sv * res], np.float32)

    v = np.arange(5, 35) + 0.5
    face(np.full(len(v), 20.0 - 0.08), v, 1.0, 0.0)  # x = 20 cells - 4 mm: the obstacle at +x
    a = math.radians(30.0)
    t = np.arange(0.0, 25.0, 1.0)
    face(45.0 + t * math.cos(a), 10.0 + t * math.sin(a), -math.sin(a), math.cos(a))
    g.margin = 0.01
    fitted, none = g.surface_cells(), g.surface_cells(margin=0.0)
    axis_cols = slice(15, 25)
    assert none[:, axis_cols].any() and not fitted[:, axis_cols].any()
    tilted = none[:, 40:]
    uniform = g.surface_cells(margin=0.01)[:, 40:]
    assert tilted.sum() >= 4 and uniform.sum() < tilted.sum()  # a margin for all would lose some
    assert (fitted[:, 40:] == tilted).all()


def test_face_offsets_measure_across_the_face_and_keep_only_axis_aligned_faces():
    # cell coordinates: a face at u = 10.3 (normal along x) is 0.3 cells = 15 mm from the line u = 10;
    # at v = 4.9 (normal along y) 0.1 cell = 5 mm from v = 5; one tilted by 45 degrees is not kept
    off, axis = face_offsets(np.array([10.3, 7.5, 2.2]), np.array([3.5, 4.9, 1.1]),
                             np.array([1.0, 0.0, 1.0]), np.array([0.0, -1.0, 1.0]), 0.05)
    np.testing.assert_allclose(off[:2], [0.015, 0.005], atol=1e-12)
    assert axis.tolist() == [True, True, False]


@pytest.mark.parametrize("heading", [0.3, -1.2, 2.0])
def test_axis_rotation_gives_the_heading_modulo_90_degrees(heading: float) -> None:
    """In the rectilinear room, a scan from heading theta lines up with the axes when rotated by
    theta (modulo 90 degrees), found from a guess 1.5 degrees off: exact ranges to 0.05 degrees;
    under the sim's 1 cm range noise unbiased (over 20 scans) and spread by under 0.1 degrees (a
    2 m wall's 60 returns pin their line to ~0.1 degree)."""
    pose = (0.2, -0.3, heading)

    def err(r: np.ndarray) -> float:
        got = axis_rotation(r, ANGLES, heading + math.radians(1.5))
        assert got is not None
        return math.degrees((got - heading + math.pi / 4) % (math.pi / 2) - math.pi / 4)

    assert abs(err(cast(pose))) < 0.05
    rng = np.random.default_rng(3)
    noisy = np.array([err(cast(pose) + rng.normal(0.0, 0.01, len(ANGLES))) for _ in range(20)])
    assert abs(noisy.mean()) < 0.04 and noisy.std() < 0.1, (noisy.mean(), noisy.std())


def test_axis_rotation_finds_no_axes_in_a_round_room() -> None:
    """A round room has no axes: every rotation projects its returns alike, and there is no peak."""
    rng = np.random.default_rng(4)
    assert axis_rotation(3.0 + rng.normal(0.0, 0.01, len(ANGLES)), ANGLES, 0.4) is None
    assert axis_rotation(np.full(len(ANGLES), np.inf), ANGLES, 0.0) is None  # no returns


def _room_drive(mp: Mapper, steps: int = 320) -> np.ndarray:
    """Laps of the room (exact odometry, 1 cm range noise): straight runs with slow turns. Returns
    the true poses."""
    rng = np.random.default_rng(5)
    pose = (-1.8, -1.6, 0.0)
    poses = []
    for k in range(steps):
        pose = compose(pose, (0.02, 0.0, 0.012 if k % 130 < 100 else 0.06))
        mp.update(k * 0.1, pose, cast(pose) + rng.normal(0.0, 0.01, len(ANGLES)), ANGLES)
        poses.append(pose)
    return np.array(poses)


def test_site_axes_take_a_heading_drift_out_of_the_graph() -> None:
    """The room mapped; then its nodes' headings bent by a slow wander (up to 0.6 degrees, one
    sine over the run, as a maze's unmapped corridors bend them one way and then the other):
    finalize's site-axes step sees the graph disagree with the scans' own headings, optimises with
    them as heading factors, and brings the nodes back toward where the exact drive had them: the
    p90 of their error under 2/5 of the bend's, their mean under 0.12 degrees (what is left is
    mostly the axes' direction, measured from node 0's scans: ~0.1 degree per scan in this room)."""
    mp = Mapper(MapperConfig(site_axes=None))
    _room_drive(mp)
    g = mp.graph
    n = len(g)
    assert n >= SiteAxesConfig().min_nodes + 5
    exact = g.poses.copy()
    g.poses[:, 2] += np.radians(0.6) * np.sin(2 * np.pi * np.arange(n) / n)
    cfg = SiteAxesConfig()
    mp._site_axes(cfg)
    assert mp.axes_residual is not None and mp.axes_residual > cfg.trigger
    assert mp.axes_applied
    err = np.degrees(np.abs(np.remainder(g.poses[:, 2] - exact[:, 2] + np.pi, 2 * np.pi) - np.pi))
    bend = np.degrees(np.abs(np.radians(0.6) * np.sin(2 * np.pi * np.arange(n) / n)))
    assert np.percentile(err, 90) < np.percentile(bend, 90) / 2.5, (np.percentile(err, 90), np.percentile(bend, 90))
    assert err.mean() < 0.12, err.mean()


def test_site_axes_leave_an_agreeing_graph_alone() -> None:
    """The same drive without the bend: the graph already agrees with the axes (residual under
    the trigger), and nothing is optimised."""
    mp = Mapper(MapperConfig(site_axes=None))
    _room_drive(mp)
    before = mp.graph.poses.copy()
    mp._site_axes(SiteAxesConfig())
    assert mp.axes_residual is not None and mp.axes_residual < SiteAxesConfig().trigger
    assert not mp.axes_applied and np.array_equal(mp.graph.poses, before)


def test_remapping_at_the_corrected_headings_draws_the_positions_again() -> None:
    """The room mapped with its log kept; then the graph's positions bent sideways by up to 4 cm,
    its headings left right (what the site's axes step leaves where the live match carried a
    heading error into the position along a corridor). Mapping the log again at those headings
    (the odometry's increments turned by each corrected heading, the heading held within 0.05
    degree) puts every scan back within the matcher's own few mm of the true drive, and the map is
    the new pass's."""
    mp = Mapper(MapperConfig(site_axes=None, second_pass=True))
    truth = _room_drive(mp)
    g = mp.graph
    n = len(g)
    g.poses[:, 1] += 0.04 * np.sin(np.pi * np.arange(n) / n)
    bent = np.hypot(*(mp.scan_poses()[:, :2] - truth[:, :2]).T)
    old_grid = mp.grid
    mp._remap_at_headings(math.radians(0.05))
    assert mp.headings_remapped and mp.grid is not old_grid
    P = mp.scan_poses()
    err = np.hypot(*(P[:, :2] - truth[:, :2]).T)
    assert np.percentile(bent, 95) > 0.03
    # the live mapper's own error on this drive is 6.7 mm p95, 16 mm at worst
    assert np.percentile(err, 95) < 0.008 and err.max() < 0.02, (np.percentile(err, 95), err.max())
    # the headings stay the graph's (the mapper's own: 0.19 degree p95 against the truth here)
    th = np.degrees(np.abs(np.remainder(P[:, 2] - truth[:, 2] + np.pi, 2 * np.pi) - np.pi))
    assert np.percentile(th, 95) < 0.25 and th.max() < 0.4, (np.percentile(th, 95), th.max())


def test_remapping_needs_the_whole_log() -> None:
    """The long-running mapper node keeps a few scans per node and no log: nothing is remapped."""
    mp = Mapper(MapperConfig(site_axes=None, second_pass=True,
                             graph=replace(MapperConfig().graph, scans_per_node=2)))
    _room_drive(mp, steps=200)
    before = mp.graph.poses.copy()
    mp._remap_at_headings(math.radians(0.05))
    assert not mp.headings_remapped and np.array_equal(mp.graph.poses, before)


# ---------------------------------------------------------------------------- fitted normals
def _normal_errors(ranges: np.ndarray, cfg: MapperConfig) -> np.ndarray:
    """Degrees between each return's normal (its hit_depth move) and the wall x = const's (+x)."""
    _, pts, end = scan_points(ranges, ANGLES, cfg)
    n = (pts - end) / cfg.hit_depth
    return np.degrees(np.arccos(np.clip(n[:, 0], -1.0, 1.0)))


def testfitted_normals_follow_a_noisy_wall_where_the_chord_turns() -> None:
    """A wall 2 m ahead, 1 cm of range noise (the sim's), 20 scans. The chord between the +-1
    neighbours is 17-35 mm long here, against 14 mm of noise across it: its normal is off by
    8.5 degrees p50 and 43 p95. A line through 21 returns (a 0.5 m stretch of wall at 2 m, 10 mm
    noise: slope std ~ 0.01 sqrt(12 / 21) / 0.18 m = 2.5 degrees at the worst view, less where the
    view is oblique) is off by under 3 degrees p95. The fan's last 10 beams each side, without a
    full window, keep the chord."""
    rng = np.random.default_rng(0)
    chord, fitted = [], []
    for _ in range(20):
        r = np.where(np.abs(ANGLES) < math.radians(70), 2.0 / np.cos(ANGLES), np.inf)
        r = r + rng.normal(0.0, 0.01, r.shape)
        chord.append(_normal_errors(r, MapperConfig()))
        fitted.append(_normal_errors(r, MapperConfig(normal_fit=10)))
    chord, fitted = np.concatenate(chord), np.concatenate(fitted)
    assert np.percentile(chord, 50) > 5 and np.percentile(chord, 95) > 30
    assert np.percentile(fitted, 50) < 1 and np.percentile(fitted, 95) < 3
    # with normal_fit 0 (the live map's) the marks are the chord's, as before
    assert np.array_equal(scan_points(r, ANGLES, MapperConfig(normal_fit=0))[1], scan_points(r, ANGLES, MapperConfig())[1])


def testfitted_normals_leave_a_corner_to_the_chord() -> None:
    """A corner 2 m ahead and 0.5 m to the left: the windows that straddle it do not fit one line
    (rms over 15 mm), so none of them gets a normal between the two walls' (a blend would be 14-45
    degrees off both); every fitted normal is within 10 degrees of one wall's (the worst are on the
    near wall, 0.5 m away, where 21 beams span 9 cm: 0.01 sqrt(12 / 21) / 0.09 m = 4.8 degrees
    std), and the returns next to the corner have none."""
    rng = np.random.default_rng(1)
    c, s = np.cos(ANGLES), np.sin(ANGLES)
    with np.errstate(divide="ignore"):
        r = np.minimum(np.where(c > 1e-9, 2.0 / c, np.inf), np.where(s > 1e-9, 0.5 / s, np.inf))
    r = r + rng.normal(0.0, 0.01, r.shape)
    px, py = r * c, r * s
    idx = np.arange(len(r))
    has, nx, ny = fitted_normals(px, py, np.isfinite(r), idx, 10, 0.6, 0.015)
    ex = np.degrees(np.arccos(np.clip(np.abs(nx), -1.0, 1.0)))
    ey = np.degrees(np.arccos(np.clip(np.abs(ny), -1.0, 1.0)))
    assert has.sum() > 200
    assert np.minimum(ex, ey)[has].max() < 10
    corner = int(np.argmin(np.abs(ANGLES - math.atan2(0.5, 2.0))))
    assert not has[corner - 3:corner + 4].any()


def test_finalize_draws_the_final_map_withfitted_normals() -> None:
    """agv map's run (the whole log kept): finalize's last drawing marks along fitted normals, at
    the same poses; the live map (and so the exploration) keeps the chord's. Without the whole log
    (the long-running node) or with final_normal_fit 0, the map stays as it was drawn."""
    mp = Mapper(MapperConfig(site_axes=None, second_pass=True))
    _room_drive(mp, steps=200)
    assert mp.grid is not None and mp.grid.cfg.normal_fit == 0
    mp.finalize()
    assert mp.normals_fitted and mp.grid.cfg.normal_fit == MapperConfig().final_normal_fit == 10
    off = Mapper(MapperConfig(site_axes=None, second_pass=True, final_normal_fit=0))
    _room_drive(off, steps=200)
    off.finalize()
    assert not off.normals_fitted and off.grid is not None and off.grid.cfg.normal_fit == 0
    assert np.allclose(off.scan_poses(), mp.scan_poses())
