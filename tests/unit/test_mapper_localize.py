"""Localisation on a known map: the mapper's matcher against the world's raster, from an initial
pose that is off, on a scripted drive with noisy odometry and lidar."""

from __future__ import annotations

import math

import numpy as np

from common.grid import GridMap
from services.mapper.core import Localizer


def test_localizer_converges_and_tracks_a_scripted_drive():
    from services.sim.core import OdomNoiseConfig, SimCore, SimRunner

    core = SimCore("arena", odom_noise=OdomNoiseConfig(0.02, math.radians(0.5)))
    try:
        g = core.grid
        known = GridMap(g.data, g.resolution, (g.origin_x, g.origin_y))
        run = SimRunner(core)
        out = run.reset(seed=3)
        st = core.world.start
        loc = Localizer(known, (st[0] + 0.08, st[1] - 0.06, st[2] + math.radians(2.0)))  # off by 10 cm, 2 deg
        errs, heads, path = [], [], []
        for k in range(400):  # 40 s: ahead, a turn, ahead
            odom = [m for _, m in out if m.__class__.__name__ == "Odometry"][-1]
            scan = [m for _, m in out if m.__class__.__name__ == "LaserScan"][-1]
            ang = scan.angle_min + scan.angle_increment * np.arange(len(scan.ranges))
            est = loc.update(odom.stamp, (odom.x, odom.y, odom.theta), np.asarray(scan.ranges, np.float64), ang,
                             scan.range_min)
            gt = core.ground_truth()
            path.append((gt.x, gt.y))
            errs.append(math.hypot(est.x - gt.x, est.y - gt.y))
            heads.append(abs(math.remainder(est.theta - gt.theta, 2 * math.pi)))
            w = 0.5 if 60 <= k < 120 or 250 <= k < 300 else 0.0
            front = np.nan_to_num(np.asarray(scan.ranges), nan=10.0, posinf=10.0)[90:270]  # +-45 degrees
            v = 0.25 if front.min() > 0.8 else 0.0
            if v == 0.0:
                w = 0.6
            out = run.lockstep({"r0": (v, w)})
        errs, heads = np.array(errs), np.degrees(heads)
        first = int(np.argmax(errs < 0.02))
        assert first <= 20, first  # within 2 s of driving
        assert np.percentile(errs[first:], 95) < 0.02, np.percentile(errs[first:], 95)
        assert np.percentile(heads[first:], 95) < 0.5, np.percentile(heads[first:], 95)
        assert not core.state().collided
        assert np.linalg.norm(np.diff(np.array(path), axis=0), axis=1).sum() > 3.0  # it did drive
    finally:
        core.close()
