"""AgvNavEnv: gymnasium contract, observation eq. (1)-(2), reward eq. (3), target sampling."""

from __future__ import annotations

import math

import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from common.geometry import to_vehicle_frame
from services.sim.core import LidarConfig
from services.sim.env import AgvNavEnv, RewardConfig
from services.sim.world import clearance, load_world, parse_world


@pytest.fixture(scope="module")
def env():
    e = AgvNavEnv("open8x8")
    yield e
    e.close()


def test_check_env_passes():
    e = AgvNavEnv("arena_dynamic", max_steps=50)
    check_env(e, skip_render_check=True)
    e.close()


def test_spaces(env):
    assert env.observation_space.shape == (124,)
    np.testing.assert_array_equal(env.action_space.low, [0.0, -1.0])
    np.testing.assert_array_equal(env.action_space.high, [0.5, 1.0])
    obs, info = env.reset(seed=0)
    assert obs.dtype == np.float32 and env.observation_space.contains(obs)
    assert set(info) >= {"distance", "collision_count", "min_range", "pose", "goal"}


def test_eq_1_2_hand_cases():
    # a vehicle at (1, 1) facing +y: a target 2 m ahead is (2, 0), one 1 m to the -x side is on its left
    assert to_vehicle_frame(1.0, 1.0, math.pi / 2, 1.0, 3.0) == pytest.approx((2.0, 0.0))
    assert to_vehicle_frame(1.0, 1.0, math.pi / 2, 0.0, 1.0) == pytest.approx((0.0, 1.0))
    # theta = 30 degrees, target at (2, 0) from the origin: x' = 2 cos 30, y' = -2 sin 30
    assert to_vehicle_frame(0.0, 0.0, math.pi / 6, 2.0, 0.0) == pytest.approx((math.sqrt(3), -1.0))


def test_observation_tail_is_v_w_and_target_in_vehicle_frame(env):
    obs, _ = env.reset(seed=1, options={"start": [1.0, 1.0, math.pi / 2], "goal": [1.0, 3.0]})
    assert obs[-4:] == pytest.approx([0.0, 0.0, 2.0, 0.0], abs=1e-6)
    obs, *_ = env.step([0.5, 1.0])
    x, y, th = env.pose
    v, w = env.velocity
    assert (v, w) == pytest.approx((0.1, 0.2))
    assert obs[-4:] == pytest.approx([v, w, *to_vehicle_frame(x, y, th, 1.0, 3.0)], abs=1e-5)
    # the first scan fills all 3 stack slots; the laser part is binned scans / 10
    assert obs[:120].min() >= 0.0 and obs[:120].max() <= 1.0


def test_reward_progress_goal_and_timeout():
    rc = RewardConfig(k=10.0, d_goal=0.3)
    e = AgvNavEnv("empty", reward=rc, max_steps=30)
    e.reset(seed=0, options={"start": [0.0, 0.0, 0.0], "goal": [1.2, 0.0]})
    d0 = e.distance
    _, r, term, trunc, info = e.step([0.5, 0.0])
    assert r == pytest.approx(10.0 * (d0 - info["distance"])) and r > 0 and not term
    while not term:
        _, r, term, trunc, info = e.step([0.5, 0.0])
    assert r == rc.r_goal and info["outcome"] == "reached" and info["is_success"] and not trunc
    with pytest.raises(RuntimeError):
        e.step([0.0, 0.0])
    e.reset(seed=0, options={"goal": [3.0, 3.0]})
    for _ in range(30):
        _, r, term, trunc, info = e.step([0.0, 1.0])  # spinning: no progress, no collision
    assert trunc and not term and info["outcome"] == "timeout"
    e.close()


def test_collision_reward_on_contact_and_on_count():
    e = AgvNavEnv("empty", reward=RewardConfig(collision_count=3, d_collision=0.3),
                  lidar=LidarConfig(noise_std=0.0, dropout=0.0))
    e.reset(seed=0, options={"start": [4.0, 0.0, 0.0], "goal": [-3.0, 0.0]})  # wall face at x = 4.9
    rewards, term = [], False
    while not term:
        _, r, term, _, info = e.step([0.2, 0.0])  # 0.02 m per step
        rewards.append(r)
    assert info["outcome"] == "collision" and rewards[-1] == -100.0
    # ended by the count (3 scans within 0.3 m) before contact at x = 4.7
    assert info["collision_count"] == 3 and not info["contact"] and 4.6 <= e.pose[0] < 4.7
    e2 = AgvNavEnv("empty", reward=RewardConfig(collision_count=10**6, d_collision=0.0))
    e2.reset(seed=0, options={"start": [4.0, 0.0, 0.0], "goal": [-3.0, 0.0]})
    term = False
    while not term:
        _, r, term, _, info = e2.step([0.5, 0.0])
    assert info["contact"] and info["outcome"] == "collision" and info["collided_with"] == "static"
    e.close()
    e2.close()


def test_proximity_shaping_is_zero_far_and_linear_near_obstacles():
    rc = RewardConfig(proximity_penalty=2.0, proximity_range=0.5, d_collision=0.3, collision_count=10**6)
    e = AgvNavEnv("empty", reward=rc, lidar=LidarConfig(noise_std=0.0, dropout=0.0))
    e.reset(seed=0, options={"start": [0.0, 0.0, 0.0], "goal": [-3.0, 0.0]})
    d0 = e.distance
    _, r, *_ = e.step([0.0, 0.0])  # 4.9 m from the wall ahead: plain eq. (3)
    assert r == pytest.approx(10.0 * (d0 - e.distance))
    e.reset(seed=0, options={"start": [4.5, 0.0, 0.0], "goal": [-3.0, 0.0]})  # wall face 0.4 m ahead
    d0 = e.distance
    _, r, *_ = e.step([0.0, 0.0])
    depth = (0.5 - e.min_range) / (0.5 - 0.3)  # half way into the band -> half the penalty
    assert 0.4 < depth < 0.6
    assert r == pytest.approx(10.0 * (d0 - e.distance) - 2.0 * depth, abs=1e-6)
    e.close()


def test_targets_are_reachable_free_cells(tmp_path):
    # a closed room in the corner: free, but not reachable from the start
    p = tmp_path / "rooms.toml"
    p.write_text("""bounds = [-3.0, -3.0, 3.0, 3.0]
start = [-2.0, -2.0, 0.0]
[[wall]]
from = [0.0, 0.0]
to = [2.95, 0.0]
[[wall]]
from = [0.0, 0.0]
to = [0.0, 2.95]
""")
    e = AgvNavEnv(str(p), min_goal_distance=0.5)
    w = load_world(p)
    for s in range(150):
        _, info = e.reset(seed=s)
        gx, gy = info["goal"]
        assert not (gx > 0 and gy > 0), (gx, gy)
        assert clearance(w, gx, gy) >= 0.2
        assert math.dist((gx, gy), (-2.0, -2.0)) >= 0.5 - 0.05
    e.close()


def test_line_of_sight_goals(tmp_path):
    e = AgvNavEnv("arena", line_of_sight_goals=True, min_goal_distance=1.5)
    w = e.world
    for s in range(40):
        _, info = e.reset(seed=s)
        g = np.array(info["goal"])
        for f in np.linspace(0.15, 1.0, 60):  # the segment keeps the robot radius from every wall
            q = f * g
            assert clearance(w, float(q[0]), float(q[1])) > 0.2
    e.close()


def test_same_seed_same_episode():
    def run(seed):
        e = AgvNavEnv("arena_dynamic")
        obs, _ = e.reset(seed=seed)
        rng = np.random.default_rng(0)
        out = [obs]
        for _ in range(40):
            obs, r, term, trunc, _ = e.step(rng.uniform([0, -1], [0.5, 1]))
            out.append(obs)
            if term or trunc:
                break
        e.close()
        return np.array(out)

    np.testing.assert_array_equal(run(3), run(3))
    assert not np.array_equal(run(3)[:1], run(4)[:1])


def test_world_and_goal_options():
    w = parse_world({"bounds": [0.0, 0.0, 4.0, 4.0], "start": [1.0, 1.0, 0.0]}, "<t>")
    e = AgvNavEnv(w, start=[2.0, 2.0, 0.5], goal=[3.0, 3.0])
    _, info = e.reset(seed=0)
    assert info["pose"] == (2.0, 2.0, 0.5) and info["goal"] == (3.0, 3.0) and e.start == (2.0, 2.0, 0.5)
    e.close()
    e = AgvNavEnv("open8x8", goal_sampler={"random_start": True, "min_goal_distance": 2.0})
    _, info = e.reset(seed=2)
    assert info["pose"] != (0.0, 0.0, 0.0) and info["distance"] >= 1.9
    img = AgvNavEnv("arena_dynamic", render_mode="rgb_array")
    img.reset(seed=0)
    assert img.render().shape == (320, 320, 3)
    img.close()
    e.close()


def test_set_goal_mid_episode():
    e = AgvNavEnv("empty")
    e.reset(seed=0, options={"start": [0.0, 0.0, 0.0], "goal": [3.0, 0.0]})
    e.step([0.5, 0.0])
    e.set_goal([0.0, 2.0])
    assert e.goal == (0.0, 2.0) and e.distance == pytest.approx(math.hypot(e.pose[0], 2.0 - e.pose[1]))
    obs, r, *_ = e.step([0.0, 0.0])
    assert obs[-2:] == pytest.approx(to_vehicle_frame(*e.pose, 0.0, 2.0), abs=1e-5)
    e.close()


def test_step_bins_and_observation_are_the_observation_builders():
    """The env's own binning and stacking (fewer numpy calls) give ObservationBuilder's bits."""
    from common.observation import ObservationBuilder, bin_scan

    e = AgvNavEnv("arena_dynamic", max_steps=60, lidar=LidarConfig(dropout=0.1))
    cfg = e.obs_cfg
    odd = np.full(cfg.n_beams, 3.3, np.float32)
    odd[:5] = [np.inf, np.nan, cfg.d_max, np.nextafter(np.float32(cfg.d_max), np.float32(20)), 0.2]
    for scan in (odd, np.full(cfg.n_beams, np.inf, np.float32)):
        assert e._bin(scan).tobytes() == bin_scan(scan, cfg).tobytes()
    rng = np.random.default_rng(1)
    for episode in range(2):
        obs, _ = e.reset(seed=episode)
        ref = ObservationBuilder(cfg)
        ref.reset(e.last_scan)
        done = False
        while not done:
            x, y, th = e.odom_pose
            want = np.clip(ref.build(x, y, th, *e.velocity, e.goal), e.observation_space.low, e.observation_space.high)
            assert obs.tobytes() == want.tobytes()
            obs, _, term, trunc, _ = e.step(rng.uniform(e.action_space.low, e.action_space.high))
            ref.push_scan(e.last_scan)
            done = term or trunc
    e.close()
