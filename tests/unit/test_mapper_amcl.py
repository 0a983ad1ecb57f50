"""The particle filter (services/mapper/amcl.py): its parts on hand-computed cases, and global
localisation from a uniform spread on a scripted drive in arena with noisy odometry and lidar."""

from __future__ import annotations

import math

import numpy as np

from common.grid import FREE, OCCUPIED, GridMap
from services.mapper.amcl import (
    AmclConfig,
    GlobalLocalizer,
    LikelihoodField,
    ParticleFilter,
    systematic_resample,
)


def _room() -> GridMap:
    data = np.full((40, 40), FREE, np.int8)  # 2 x 2 m at 5 cm, walls all round
    data[0, :] = data[-1, :] = data[:, 0] = data[:, -1] = OCCUPIED
    return GridMap(data, 0.05, (0.0, 0.0))


def test_systematic_resampling_draws_in_proportion_to_the_weights():
    idx = systematic_resample(np.array([0.5, 0.25, 0.25, 0.0]), 8, np.random.default_rng(0))
    assert np.bincount(idx, minlength=4).tolist() == [4, 2, 2, 0]  # low variance: exact counts


def test_the_likelihood_field_scores_end_points_on_a_wall_above_those_in_free_space():
    cfg = AmclConfig()
    f = LikelihoodField(_room(), cfg)
    on_wall, one_cell_off, centre, off_map = f.score(np.array([0.025, 0.075, 1.0, -1.0]), np.array([1.0, 1.0, 1.0, 1.0]))
    assert on_wall == np.float32(math.log(cfg.z_hit + cfg.z_rand / cfg.range_max))
    # 5 cm from the wall's cell centre: the Gaussian of sigma_hit at d = 0.05
    assert math.isclose(one_cell_off, math.log(cfg.z_hit * math.exp(-0.5 * (0.05 / cfg.sigma_hit) ** 2)
                                               + cfg.z_rand / cfg.range_max), rel_tol=1e-5)
    assert centre < one_cell_off < on_wall
    assert off_map == np.float32(math.log(cfg.z_rand / cfg.range_max))


def test_without_noise_every_particle_moves_by_the_odometry_increment_in_its_own_frame():
    pf = ParticleFilter(_room(), AmclConfig(n_global=50, alpha=(0.0, 0.0, 0.0, 0.0)), seed=1)
    before = pf.particles.copy()
    pf._motion((0.0, 0.0, 0.0))
    pf._motion((0.1, 0.0, math.pi / 2))  # 10 cm ahead, then a quarter turn left
    expect_x = before[:, 0] + 0.1 * np.cos(before[:, 2])
    expect_y = before[:, 1] + 0.1 * np.sin(before[:, 2])
    assert np.allclose(pf.particles[:, 0], expect_x) and np.allclose(pf.particles[:, 1], expect_y)
    turned = np.remainder(pf.particles[:, 2] - before[:, 2] + math.pi, 2 * math.pi) - math.pi
    assert np.allclose(turned, math.pi / 2)


def test_a_uniform_spread_keeps_clear_of_the_walls():
    pf = ParticleFilter(_room(), AmclConfig(n_global=2000), seed=2)
    x, y = pf.particles[:, 0], pf.particles[:, 1]
    assert x.min() > 0.05 + 0.2 - 0.03 and x.max() < 1.95 - 0.2 + 0.03
    assert y.min() > 0.05 + 0.2 - 0.03 and y.max() < 1.95 - 0.2 + 0.03
    assert np.isclose(np.exp(pf.log_w).sum(), 1.0)


def wander(seed: int, world: str, steps: int):
    """Drive ahead, turn away from what is in front; yield (localiser estimate, true pose)."""
    from services.sim.core import OdomNoiseConfig, SimCore, SimRunner

    core = SimCore(world, odom_noise=OdomNoiseConfig(0.02, math.radians(0.5)))
    try:
        g = core.grid
        loc = GlobalLocalizer(GridMap(g.data, g.resolution, (g.origin_x, g.origin_y)), seed=seed)
        run = SimRunner(core)
        out = run.reset(seed=seed)
        rng, turn = np.random.default_rng(seed), 0
        for _ in range(steps):
            odom = [m for _, m in out if m.__class__.__name__ == "Odometry"][-1]
            scan = [m for _, m in out if m.__class__.__name__ == "LaserScan"][-1]
            ranges = np.asarray(scan.ranges, np.float64)
            ang = scan.angle_min + scan.angle_increment * np.arange(len(ranges))
            est = loc.update(odom.stamp, (odom.x, odom.y, odom.theta), ranges, ang, scan.range_min)
            yield est, core.ground_truth(), loc
            front = np.nan_to_num(ranges, nan=10.0, posinf=10.0)[90:270]
            if turn == 0 and front.min() < 0.8:
                turn = int(rng.integers(10, 30))
            v, w = (0.0, 0.6) if turn else (0.3, 0.0)
            turn = max(0, turn - 1)
            out = run.lockstep({"r0": (v, w)})
    finally:
        core.close()


def test_global_localisation_in_arena_converges_within_30_s_of_driving():
    for seed in (0, 2):  # 2: arena is near point-symmetric, and this drive first meets its mirror image
        errs, loc = [], None
        for est, gt, loc_now in wander(seed, "arena", 300):
            loc = loc_now
            errs.append((math.hypot(est.x - gt.x, est.y - gt.y),
                         math.degrees(abs(math.remainder(est.theta - gt.theta, 2 * math.pi)))))
        e = np.array(errs)
        good = (e[:, 0] < 0.10) & (e[:, 1] < 3.0)
        bad = np.nonzero(~good)[0]
        settled = 0 if len(bad) == 0 else bad[-1] + 1  # from here on it stays within 10 cm / 3 deg
        assert settled < 250, (seed, settled)  # within 25 s of the 30 s drive
        assert loc is not None and loc.converged_at is not None and loc.losses == 0
        assert not loc.searching
