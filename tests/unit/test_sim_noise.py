"""Odometry noise in the sim (DESIGN.md section 7, "Noise"): off by default and then exactly the old
behaviour; on, the odometry drifts by the configured heading drift and velocity error while the
true motion, the lidar stream and the true pose stay what they were."""

from __future__ import annotations

import math

import numpy as np
import pytest

from services.sim.core import OdomNoiseConfig, SimCore, SimRunner
from services.sim.env import AgvNavEnv

DRIFT = math.radians(0.5)  # 0.5 deg/s
NOISY = OdomNoiseConfig(velocity_error=0.02, heading_drift=DRIFT)


def drive(core: SimCore, steps: int) -> tuple[list, list, list]:
    """A fixed command script (straight, a turn, straight); returns true poses, odometry, scans."""
    truth, odom, scans = [], [], []
    for k in range(steps):
        core.step(0.3, 0.4 if 60 <= k < 80 else 0.0)
        truth.append(core.ground_truth().__dict__.copy())
        odom.append(core.odometry())
        scans.append(core.scan())
    return truth, odom, scans


def test_off_by_default_and_then_odometry_is_the_true_state():
    assert not OdomNoiseConfig().enabled
    with SimCore("empty", seed=1) as plain, SimCore("empty", seed=1, odom_noise=OdomNoiseConfig()) as off:
        t0, o0, s0 = drive(plain, 50)
        t1, o1, s1 = drive(off, 50)
    assert t0 == t1 and all(np.array_equal(a, b) for a, b in zip(s0, s1))
    assert all(o == off_o for o, off_o in zip(o0, o1))
    assert all((o.x, o.y, o.theta, o.v, o.w) == (t["x"], t["y"], t["theta"], t["v"], t["w"]) for o, t in zip(o1, t1))


def test_noisy_odometry_drifts_by_the_configured_amounts_and_nothing_else_changes():
    with SimCore("empty", seed=4) as plain, SimCore("empty", seed=4, odom_noise=NOISY) as noisy:
        t0, _, s0 = drive(plain, 200)
        t1, o1, s1 = drive(noisy, 200)
        drift = noisy.robots["r0"].drift
    # the world itself is untouched: the same true motion and the same lidar returns
    assert t0 == t1 and all(np.array_equal(a, b) for a, b in zip(s0, s1))
    assert abs(drift) == DRIFT
    # heading error = drift x time plus the (small) relative error on w during the 2 s turn
    err = [(o.theta - t["theta"] + math.pi) % (2 * math.pi) - math.pi for o, t in zip(o1, t1)]
    assert err[-1] == pytest.approx(drift * 20.0, abs=0.02)
    # the position error grows with the heading error over the 6 m driven, and is not zero
    pos = math.hypot(o1[-1].x - t1[-1]["x"], o1[-1].y - t1[-1]["y"])
    assert 0.05 < pos < 0.6
    # the measured speed carries the per-step 2% error
    rel = np.array([o.v / t["v"] - 1 for o, t in zip(o1, t1) if t["v"] > 0.29])
    assert 0.01 < rel.std() < 0.03 and abs(rel.mean()) < 0.01


def test_noise_is_seeded_and_invalid_settings_are_refused():
    def final(seed):
        with SimCore("empty", seed=seed, odom_noise=NOISY) as c:
            return drive(c, 30)[1][-1]
    assert final(2) == final(2) and final(2) != final(3)
    for bad in ({"velocity_error": -0.1}, {"heading_drift": float("nan")}, {"velocity_error": 0.9}):
        with pytest.raises(ValueError, match="odometry"):
            OdomNoiseConfig(**bad)


def test_runner_keeps_the_true_pose_per_odometry_tick_only_when_asked():
    with SimCore("empty", odom_noise=NOISY) as core:
        runner = SimRunner(core)
        runner.collect_truth = True
        runner.reset(seed=0)
        out = runner.lockstep({"r0": (0.4, 0.0)})
        odoms = [m for _, m in out if type(m).__name__ == "Odometry"]
        truth = [m for _, m in runner.truth]
        assert [m.stamp for m in truth] == [0.0] + [m.stamp for m in odoms]
        assert truth[-1].x == core.robots["r0"].x and odoms[-1].x != truth[-1].x
    with SimCore("empty") as core:
        runner = SimRunner(core)
        runner.reset(seed=0)
        runner.lockstep({"r0": (0.4, 0.0)})
        assert runner.truth == []


def test_env_observes_the_odometry_and_reports_the_true_pose():
    kw = dict(world="empty", start=(0.0, 0.0, 0.0), goal=(3.0, 0.0))
    plain, noisy = AgvNavEnv(**kw), AgvNavEnv(**kw, odom_noise={"velocity_error": 0.02, "heading_drift": 0.05})
    try:
        o0, i0 = plain.reset(seed=1)
        o1, i1 = noisy.reset(seed=1)
        assert np.array_equal(o0, o1) and i1["true_pose"] == i1["odom_pose"] == i1["pose"]
        for _ in range(40):
            o0, _, _, _, i0 = plain.step([0.3, 0.0])
            o1, _, _, _, i1 = noisy.step([0.3, 0.0])
        assert i1["true_pose"] == i0["true_pose"] == i0["pose"] == i0["odom_pose"]
        assert i1["odom_pose"] != i1["true_pose"] and noisy.odom_pose == i1["odom_pose"]
        assert not np.array_equal(o0[-4:], o1[-4:])  # v, w and the target in the (believed) vehicle frame
        assert np.array_equal(o0[:-4], o1[:-4])  # the scans are the same
    finally:
        plain.close()
        noisy.close()


def test_lidar_range_bias_is_one_draw_per_reset_within_its_bound():
    from services.sim.core import LidarConfig

    with SimCore("arena", seed=5) as plain, SimCore("arena", seed=5, lidar=LidarConfig(range_bias=0.03)) as biased:
        biases = []
        for seed in range(8):
            plain.reset(seed=seed)
            biased.reset(seed=seed)
            a, b = plain.scan(), biased.scan()
            both = np.isfinite(a) & np.isfinite(b) & (a > 0.3)  # away from the clip at the robot radius
            diff = b[both] - a[both]
            # the same beams dropped, every return shifted by one number (float32 rounding aside)
            assert np.array_equal(np.isfinite(a), np.isfinite(b)) and np.ptp(diff) < 1e-5
            biases.append(float(diff.mean()))
            assert abs(biases[-1] - biased.robots["r0"].range_bias) < 1e-5
        assert all(abs(b) <= 0.03 for b in biases) and len({round(b, 6) for b in biases}) == 8
    assert LidarConfig().range_bias == 0.0
    for bad in ({"range_bias": -0.01}, {"noise_std": -1.0}, {"dropout": 1.5}):
        with pytest.raises(ValueError, match="lidar"):
            LidarConfig(**bad)


def test_ground_truth_key_carries_odometry():
    from common import messages as m
    from common.keys import Keys, message_for_key

    k = Keys("agv", "r3")
    assert k.ground_truth == "agv/r3/ground_truth" and message_for_key(k.ground_truth) is m.Odometry
