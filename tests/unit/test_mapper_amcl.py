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


def _global(core):
    g = core.grid
    return GlobalLocalizer(GridMap(g.data, g.resolution, (g.origin_x, g.origin_y)), seed=0)


def test_global_localisation_in_arena_converges_within_30_s_of_driving():
    from services.mapper.drive import errors, settled_index, wander

    for seed in (0, 2):
        locs = []

        def make(core, locs=locs):
            locs.append(_global(core))
            return locs[-1].update

        steps = list(wander("arena", seed, 300, make))
        pos, head = errors(steps)
        assert settled_index(pos, head) < 250, (seed, settled_index(pos, head))  # within 25 s of 30
        assert locs[0].converged_at is not None and locs[0].losses == 0 and not locs[0].searching
        assert not any(s.collided for s in steps)


def test_expected_ranges_reach_the_walls_and_none_off_the_map():
    data = np.full((40, 40), FREE, np.int8)  # 2 x 2 m, walls at the bottom, top and left; open right
    data[0, :] = data[-1, :] = data[:, 0] = OCCUPIED
    pf = ParticleFilter(GridMap(data, 0.05, (0.0, 0.0)), AmclConfig(n_global=10))
    down, left, right = pf.expected_ranges((1.0, 1.0, 0.0), np.array([-math.pi / 2, math.pi, 0.0]))
    # the wall cells end at y = 0.05 / x = 0.05: 0.95 m away, to within the tracing's half cell
    assert abs(down - 0.95) <= 0.025 and abs(left - 0.95) <= 0.025
    assert right == np.inf  # off the open side: no return
    # a return 1 m beyond the bottom wall goes through it; one short of it (a mover) does not
    ranges = np.array([1.95, 0.5])
    assert pf.through_walls((1.0, 1.0, 0.0), ranges, np.array([-math.pi / 2, -math.pi / 2])) == 0.5
