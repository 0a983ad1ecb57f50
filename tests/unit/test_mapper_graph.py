"""The pose graph (services/mapper/graph.py): its error, its Jacobians, and what an optimisation
does with a loop edge."""

from __future__ import annotations

import math

import numpy as np
import pytest

from services.mapper.graph import HeadingPriors, PoseGraph, apply, information, relative


def test_relative_and_apply_are_inverse_on_a_hand_computed_case() -> None:
    a, b = (1.0, 2.0, math.pi / 2), (1.0, 3.0, math.pi)
    # b seen from a: one metre ahead of a (a faces +y), turned by 90 degrees
    z = relative(a, b)
    assert np.allclose(z, (1.0, 0.0, math.pi / 2))
    assert np.allclose(apply(a, z), b)


def test_edge_error_is_zero_on_the_measurement_and_hand_computed_off_it() -> None:
    g = PoseGraph()
    g.add_node((0.0, 0.0, 0.0))
    g.add_node((1.0, 0.0, 0.0))
    g.add_edge(0, 1, (1.0, 0.0, 0.0), np.eye(3))
    assert np.allclose(g.errors(), 0.0)
    # node 1 10 cm further and turned by 0.1 rad: e = R_z^T (R_i^T (t_j - t_i) - t_z), th_j - th_i - th_z
    e = g.errors(np.array([[0.0, 0.0, 0.0], [1.1, 0.0, 0.1]]))
    assert np.allclose(e, [[0.1, 0.0, 0.1]])
    # measured from a node turned by 90 degrees: the error is in that node's frame
    g2 = PoseGraph()
    g2.add_node((0.0, 0.0, math.pi / 2))
    g2.add_node((0.0, 1.0, math.pi / 2))
    g2.add_edge(0, 1, (1.0, 0.0, 0.0), np.eye(3))
    assert np.allclose(g2.errors(np.array([[0.0, 0.0, math.pi / 2], [-0.2, 1.0, math.pi / 2]])), [[0.0, 0.2, 0.0]])
    assert math.isclose(g2.chi2(np.array([[0.0, 0.0, math.pi / 2], [-0.2, 1.0, math.pi / 2]])), 0.04)


def _square(noise: float, seed: int = 0) -> tuple[PoseGraph, np.ndarray]:
    """40 nodes round a 2 m square, the chain's increments noisy, one exact loop edge 0 -> 39."""
    rng = np.random.default_rng(seed)
    corners = [(0.0, 0.0), (2.0, 0.0), (2.0, 2.0), (0.0, 2.0), (0.0, 0.0)]
    true = []
    for k in range(40):
        side, f = divmod(k / 10.0, 1.0)
        (x0, y0), (x1, y1) = corners[int(side)], corners[int(side) + 1]
        true.append((x0 + f * (x1 - x0), y0 + f * (y1 - y0), int(side) * math.pi / 2))
    g = PoseGraph()
    info = np.diag([1e4, 1e4, 1e4])
    p = true[0]
    g.add_node(p)
    for k in range(1, 40):
        z = relative(true[k - 1], true[k])
        zn = (z[0] + rng.normal(0, noise), z[1] + rng.normal(0, noise), z[2] + rng.normal(0, noise))
        p = apply(p, zn)
        g.add_node(p)
        g.add_edge(k - 1, k, zn, info)
    g.add_edge(0, 39, relative(true[0], true[39]), info * 100, loop=True)
    return g, np.asarray(true)


def test_optimisation_closes_the_loop_and_keeps_the_first_node() -> None:
    g, true = _square(0.01)
    before = np.hypot(*(g.poses[:, :2] - true[:, :2]).T).max()
    chi0 = g.chi2()
    g.optimize()
    after = np.hypot(*(g.poses[:, :2] - true[:, :2]).T).max()
    assert g.chi2() < 0.01 * chi0
    assert after < 0.5 * before
    assert np.allclose(g.poses[0], true[0])
    # the loop edge holds at the end (it is 100 times surer than a chain edge)
    assert np.abs(g.errors()[-1]).max() < 5e-3


def test_the_optimum_is_a_stationary_point_of_chi2() -> None:
    """The analytic Jacobians (Grisetti et al.) against a numeric gradient of chi2."""
    g, _ = _square(0.02, seed=3)
    g.optimize(iterations=20)
    X, eps = g.poses.copy(), 1e-6
    for a in range(3, 3 * len(X), 7):
        Xp, Xm = X.copy(), X.copy()
        Xp.flat[a] += eps
        Xm.flat[a] -= eps
        assert abs(g.chi2(Xp) - g.chi2(Xm)) / (2 * eps) < 1e-2


def test_nodes_outside_every_loop_do_not_move() -> None:
    g = PoseGraph()
    info = np.diag([1e4, 1e4, 1e4])
    p = (0.0, 0.0, 0.0)
    g.add_node(p)
    for k in range(1, 11):
        p = apply(p, (0.3, 0.0, 0.3))
        g.add_node(p)
        g.add_edge(k - 1, k, (0.3, 0.0, 0.3), info)
    z = relative(tuple(g.poses[5]), tuple(g.poses[10]))
    g.add_edge(5, 10, (z[0] + 0.05, z[1], z[2] + 0.01), info, loop=True)
    before = g.poses.copy()
    moved = g.optimize()
    assert np.allclose(g.poses[:6], before[:6], atol=1e-9)
    assert moved > 0.01  # the loop's nodes took the correction


def _drifting_chain(n: int = 12, drift: float = math.radians(0.2)) -> PoseGraph:
    """n nodes 0.3 m apart, each sequential edge claiming a turn of ``drift`` that never
    happened (a heading drift the matches followed), heading std 0.2 degrees per edge."""
    g = PoseGraph()
    pose = (0.0, 0.0, 0.0)
    for _ in range(n):
        g.add_node(pose)
        pose = apply(pose, (0.3, 0.0, drift))
    info = np.diag([1e4, 1e4, 1.0 / math.radians(0.2) ** 2])
    for k in range(1, n):
        g.add_edge(k - 1, k, (0.3, 0.0, drift), info)
    return g


def test_heading_priors_take_a_drift_out_modulo_their_period() -> None:
    """Heading factors at the truth (0) pull a chain that drifted by 0.2 degrees per node back:
    the last node, 2.2 degrees off, ends within a few tenths of a degree; a measurement given as 90
    degrees (the period) counts the same, and one 5 degrees off is gated out."""
    n = 12
    z = np.zeros(n)
    z[3] = math.pi / 2  # the same heading, modulo 90 degrees
    z[7] = math.radians(5.0)  # an outlier (a box at a skew)
    priors = HeadingPriors(z, std=math.radians(0.1), gate=math.radians(3.0))
    g = _drifting_chain(n)
    before = abs(g.poses[-1, 2])
    g.optimize(10, headings=priors)
    assert before == pytest.approx(math.radians(2.2))
    assert abs(g.poses[-1, 2]) < math.radians(0.4), math.degrees(g.poses[-1, 2])
    assert np.abs(g.poses[1:, 2]).max() < math.radians(0.5)
    # hand-computed: a residual is theta - z wrapped into [-45, 45) degrees
    r = HeadingPriors(np.array([0.0, math.pi / 2, np.nan]), 1.0, 1.0).residuals(np.radians([89.0, 1.0, 0.0]))
    assert np.allclose(np.degrees(r[:2]), [-1.0, 1.0]) and np.isnan(r[2])
    w, e = priors.weights_errors(np.zeros(n))
    assert w[7] == 0.0 and e[7] == 0.0 and w[3] > 0 and abs(e[3]) < 1e-12


def test_without_heading_priors_the_drifting_chain_stays() -> None:
    g = _drifting_chain()
    before = g.poses.copy()
    g.optimize(10)
    assert np.allclose(g.poses, before, atol=1e-9)


def test_information_floors_the_std() -> None:
    info = information(np.diag([1e-8, 1e-2, 1e-4]), floor=0.003)
    assert np.allclose(np.diag(info), [1 / 0.003 ** 2, 1e2, 1e4])


# ---------------------------------------------------------------------------- in the mapper
from dataclasses import replace  # noqa: E402

from services.mapper.core import LikelihoodField, LogOddsGrid, Mapper, MapperConfig, ScanMatcher  # noqa: E402
from tests.unit.test_mapper_core import ANGLES, cast  # noqa: E402


def test_icp_information_is_zero_along_a_corridor_and_large_across() -> None:
    cfg = MapperConfig()
    room = (-20.0, -0.8, 20.0, 0.8)
    g = LogOddsGrid(cfg, center=(0.0, 0.0))
    for th in (0.0, math.pi):
        ranges = cast((0.0, 0.0, th), room=room, boxes=())
        ranges[ranges > 5.0] = np.inf  # the corridor's far ends out of reach
        g.integrate((0.0, 0.0, th), ranges, ANGLES)
    ranges = cast((0.0, 0.0, 0.0), room=room, boxes=())
    ranges[ranges > 5.0] = np.inf
    info, n = ScanMatcher(cfg).information(LikelihoodField(g), (0.0, 0.0, 0.0), Mapper(cfg).points(ranges, ANGLES))
    assert n > 50
    # the walls' normals are across the corridor (but where the walls' ends are cut off at 5 m)
    assert info[1, 1] > 10 * info[0, 0]


def _drive(mp: Mapper, n: int = 300, odom_scale: float = 1.02, seed: int = 0) -> list[tuple[float, float, float]]:
    """The scripted circle of test_mapper_core's drift test, fed to ``mp``; the true poses."""
    from services.mapper.core import compose

    rng = np.random.default_rng(seed)
    truth = odom = (1.0, -1.6, 0.0)
    dt, drift, out = 0.1, math.radians(0.5), []
    for k in range(n):
        v, w = 0.2, 0.25
        truth = compose(truth, (v * dt, 0.0, w * dt))
        odom = compose(odom, (v * odom_scale * dt, 0.0, (w + drift) * dt))
        mp.update(k * dt, odom, cast(truth) + rng.normal(0.0, 0.01, len(ANGLES)), ANGLES)
        out.append(truth)
    return out


def test_every_scan_is_kept_against_a_node_and_redrawing_at_the_same_poses_gives_the_same_map() -> None:
    mp = Mapper()
    _drive(mp, 200)
    gc = mp.cfg.graph
    assert len(mp._scans) == mp.n_keys == 200
    # nodes every node_distance / node_angle of the estimate (~0.3 m on a 0.8 m circle at 0.2 m/s)
    assert 10 <= len(mp.graph) <= 200 * 0.02 / gc.node_distance * 2 + 20
    assert len(mp.graph.ii) >= len(mp.graph) - 1
    before = mp.grid.L.copy(), mp.grid.origin
    mp._rebuild()
    assert mp.grid.origin == before[1] or mp.grid.L.shape != before[0].shape
    # same poses, same scans, same order: the same log-odds where both grids are
    dc = int(round((before[1][0] - mp.grid.origin[0]) / 0.05))
    dr = int(round((before[1][1] - mp.grid.origin[1]) / 0.05))
    h, w = before[0].shape
    assert np.allclose(mp.grid.L[dr:dr + h, dc:dc + w], before[0], atol=1e-5)


def test_a_parked_robot_keeps_only_a_few_scans_per_node_in_the_mapper_node() -> None:
    """A robot standing still makes no new pose-graph node: with ``scans_per_node`` (the mapper
    node's default) its scans stop piling up on the last node, while agv map's mapper (0) keeps
    every one for drawing the map again; the map itself takes every scan either way."""
    from dataclasses import replace

    from services.mapper.graph import GraphConfig
    from services.mapper.node import MapperNodeConfig

    node_cfg = MapperNodeConfig().mapper
    assert node_cfg.graph.scans_per_node == 4
    rng = np.random.default_rng(1)
    pose = (0.5, -1.0, 0.3)
    kept = {}
    for cap in (0, 4):
        mp = Mapper(replace(MapperConfig(), graph=GraphConfig(scans_per_node=cap)))
        for k in range(120):
            mp.update(k * 0.1, pose, cast(pose) + rng.normal(0.0, 0.01, len(ANGLES)), ANGLES)
        assert len(mp.graph) == 1 and mp.grid is not None and mp.grid.updates == 120
        kept[cap] = len(mp._scans)
        assert mp._node_scans[0] == list(range(kept[cap]))
    assert kept == {0: 120, 4: 4}


def test_a_loop_match_against_old_scans_recovers_a_known_offset() -> None:
    """After one lap, the current scan matched against the first lap's scans alone: a pose put
    5 cm / 0.4 degree off comes back within 1 cm, and the edge measures the true relative pose; a
    loop that would turn the heading by more than loop_max_turn is refused."""
    cfg = replace(MapperConfig(), graph=replace(MapperConfig().graph, loop_min_path=2.0))
    mp = Mapper(cfg)
    truth = _drive(mp, 300)
    k = len(mp.graph) - 1
    t_k = truth[mp._node_scans[k][0]]  # the node's own scan (every scan goes into the map here)
    off = (t_k[0] + 0.05, t_k[1] - 0.03, t_k[2] + math.radians(0.4))
    n_loops = mp.graph.n_loops
    assert mp._loop_edge(k, off)
    assert mp.graph.n_loops == n_loops + 1
    j, z = mp.graph.ii[-1], mp.graph.z[-1]
    got = apply(tuple(mp.graph.poses[j]), z)
    assert math.hypot(got[0] - t_k[0], got[1] - t_k[1]) < 0.01
    assert abs(math.remainder(got[2] - t_k[2], 2 * math.pi)) < math.radians(0.2)
    turned = (t_k[0], t_k[1], t_k[2] + math.radians(1.5))
    assert not mp._loop_edge(k, turned)
    assert mp.graph.n_loops == n_loops + 1


def test_loop_closure_keeps_the_mapper_on_the_truth_and_off_is_the_old_mapper() -> None:
    on, off = Mapper(), Mapper(replace(MapperConfig(), loop_closure=False))
    truth = _drive(on, 300)
    _drive(off, 300)
    on.finalize()
    off.finalize()
    assert not len(off.graph) and not off._scans  # off: no graph at all
    assert math.hypot(on.last.x - truth[-1][0], on.last.y - truth[-1][1]) < 0.05
    # the graph's nodes lie on the truth (the loop edges of the second lap agree with the first)
    assert on.graph.n_loops > 0


def test_an_old_node_behind_a_mapped_wall_is_not_in_sight() -> None:
    """A loop candidate behind a wall saw the wall's other face: the segment test refuses it."""
    mp = Mapper()
    _drive(mp, 200)  # the circle below the box (0.5, 0.4) - (1.3, 1.0) maps its lower face
    assert mp._in_sight((0.9, 0.0, 0.0), (0.9, 0.3, 0.0))
    assert not mp._in_sight((0.9, 0.0, 0.0), (0.9, 0.7, 0.0))  # through the box's face at y = 0.4
    assert not mp._in_sight((0.0, 0.0, 0.0), (3.5, 0.0, 0.0))  # through the room's wall at x = 3
