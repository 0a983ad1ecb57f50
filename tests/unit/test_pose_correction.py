"""common/pose_correction.py: the map <- odom correction on hand-computed cases."""

from __future__ import annotations

import math

import numpy as np

from common.messages import Odometry, PoseEstimate
from common.pose_correction import CorrectionConfig, PoseCorrection


def odom(t, x, y, th, v=0.3):
    return Odometry(t, x, y, th, v, 0.0)


def est(t, x, y, th, var=1e-4):
    return PoseEstimate(t, x, y, th, np.diag([var, var, 1e-4]).astype(np.float32))


def test_the_correction_carries_the_estimate_forward_along_the_odometry():
    pc = PoseCorrection()
    pc.on_odom(odom(0.1, 1.0, 0.0, 0.0))
    assert pc.apply(odom(0.1, 1.0, 0.0, 0.0)) is None  # nothing before the first estimate
    assert pc.on_pose(est(0.1, 1.1, 0.2, 0.1))
    pc.on_odom(odom(0.2, 2.0, 0.0, 0.0))
    now = pc.apply(odom(0.2, 2.0, 0.0, 0.0))
    # 1 m ahead in the odometry is 1 m ahead along the estimate's heading
    assert math.isclose(now.x, 1.1 + math.cos(0.1)) and math.isclose(now.y, 0.2 + math.sin(0.1))
    assert math.isclose(now.theta, 0.1) and now.v == 0.3
    assert pc.lost() is None


def test_an_estimate_pairs_with_the_odometry_of_its_own_stamp():
    pc = PoseCorrection()
    for k in range(5):
        pc.on_odom(odom(0.1 * k, 0.1 * k, 0.0, 0.0))
    pc.on_pose(est(0.2, 0.2, 0.5, 0.0))  # late: the odometry is at 0.4 s by now
    now = pc.apply(odom(0.4, 0.4, 0.0, 0.0))
    assert math.isclose(now.x, 0.4) and math.isclose(now.y, 0.5)
    assert not pc.on_pose(est(5.0, 0.0, 0.0, 0.0))  # no odometry near that stamp: ignored


def test_lost_when_the_estimates_stop_or_grow_uncertain_and_time_going_back_starts_again():
    pc = PoseCorrection(CorrectionConfig(cov_max=0.04, timeout=1.0))
    assert pc.lost() == "no pose estimate yet"
    pc.on_odom(odom(0.0, 0.0, 0.0, 0.0))
    pc.on_pose(est(0.0, 0.0, 0.0, 0.0))
    pc.on_odom(odom(1.5, 0.0, 0.0, 0.0))
    assert "no pose estimate for 1.5 s" == pc.lost()
    pc.on_pose(est(1.5, 0.0, 0.0, 0.0, var=0.09))
    assert pc.lost().startswith("pose uncertain (std 0.30 m)")
    pc.on_odom(odom(0.1, 0.0, 0.0, 0.0))  # a sim reset
    assert pc.apply(odom(0.1, 0.0, 0.0, 0.0)) is None and pc.lost() == "no pose estimate yet"
