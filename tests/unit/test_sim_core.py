"""The pybullet core: kinematics, lidar against analytic distances, collisions, movers, robots."""

from __future__ import annotations

import math

import numpy as np
import pytest

from services.sim.core import LidarConfig, RobotConfig, SimCore, step_kinematics
from services.sim.world import parse_world

EXACT = LidarConfig(noise_std=0.0, dropout=0.0)


def world(**extra):
    raw = {"bounds": [-5.0, -5.0, 5.0, 5.0], "perimeter": False, "start": [0.0, 0.0, 0.0]}
    raw.update(extra)
    return parse_world(raw, "<test>")


def test_lidar_against_a_wall_at_known_distance_and_angle():
    # a wall whose near face is the line x = 1.95, from y = -3 to 3; the robot looks 0.3 rad left
    w = world(wall=[{"from": [2.0, -3.0], "to": [2.0, 3.0], "thickness": 0.1}])
    with SimCore(w, lidar=EXACT) as core:
        core.reset(start=(0.0, 0.0, 0.3))
        r = core.scan().astype(np.float64)
        assert r.shape == (360,) and core.scan().dtype == np.float32
        ang = 0.3 + EXACT.angles()  # world angle of each beam
        expect = np.where(np.cos(ang) > 1e-9, 1.95 / np.cos(ang), np.inf)
        y_hit = expect * np.sin(ang)
        sees = np.isfinite(expect) & (np.abs(y_hit) < 2.99) & (expect < 10.0)
        miss = ~np.isfinite(expect) | (np.abs(y_hit) > 3.01) | (expect > 10.0)
        assert sees.sum() > 150 and miss.sum() > 20
        np.testing.assert_allclose(r[sees], expect[sees], atol=2e-3)
        assert np.isinf(r[miss]).all()
        # the beam straight ahead (between beams 179 and 180, +-0.25 degree) sees 1.95 / cos(0.3)
        assert float(r[180]) == pytest.approx(1.95 / math.cos(0.3 + math.radians(0.25)), abs=2e-3)


def test_lidar_geometry_matches_design():
    lc = LidarConfig()
    assert lc.n_beams == 360 and lc.range_max == 10.0
    assert lc.angle_increment == pytest.approx(math.radians(0.5))
    assert lc.angle_min == pytest.approx(-math.pi / 2 + math.radians(0.25))
    assert lc.angle_max == pytest.approx(math.pi / 2 - math.radians(0.25))


def test_lidar_noise_and_dropout_are_seeded():
    w = world(perimeter=True)
    cfg = LidarConfig(noise_std=0.02, dropout=0.1)
    with SimCore(w, lidar=cfg, seed=5) as a, SimCore(w, lidar=cfg, seed=5) as b, SimCore(w, lidar=EXACT) as c:
        ra, rb, rc = a.scan(), b.scan(), c.scan()
        np.testing.assert_array_equal(ra, rb)
        dropped = np.isinf(ra)
        assert 10 < dropped.sum() < 70  # ~36 of 360
        err = ra[~dropped] - rc[~dropped]
        assert 0.01 < float(err.std()) < 0.03
        a.reset(seed=6)
        assert not np.array_equal(a.scan(), rb)


def test_kinematics_limits_acceleration_and_arc():
    cfg = RobotConfig()
    x, y, th, v, w = step_kinematics(cfg, 0, 0, 0, 0, 0, 5.0, -9.0, 0.1)
    assert (v, w) == pytest.approx((0.1, -0.2))  # 1 m/s^2 and 2 rad/s^2 for 0.1 s
    v, w = 0.5, 1.0
    x, y, th, v, w = step_kinematics(cfg, 0, 0, 0, v, w, 0.5, 1.0, 1.0)
    assert (x, y, th) == pytest.approx((0.5 * math.sin(1.0), 0.5 * (1 - math.cos(1.0)), 1.0))
    _, _, _, v, w = step_kinematics(cfg, 0, 0, 0, 0.5, 0.0, -1.0, 0.0, 0.1)
    assert v == pytest.approx(0.4)  # braking is limited too, and v never goes below v_min = 0
    _, _, _, v, _ = step_kinematics(cfg, 0, 0, 0, 0.0, 0.0, -1.0, 0.0, 0.1)
    assert v == 0.0
    _, _, _, v, w = step_kinematics(cfg, 0, 0, 0, 0.2, 0.2, float("nan"), float("inf"), 0.1)
    assert (v, w) == pytest.approx((0.1, 0.0))  # non-finite commands mean stop


def test_collision_with_a_wall_stops_the_robot_at_its_last_free_pose():
    w = world(wall=[{"from": [1.0, -2.0], "to": [1.0, 2.0], "thickness": 0.1}])
    with SimCore(w) as core:
        for _ in range(60):
            core.step(0.5, 0.0)
        st = core.state()
        assert st.collided and st.collided_with == "static"
        assert (st.v, st.w) == (0.0, 0.0)
        # contact happens at x = 0.95 - 0.2 = 0.75; the robot stops just before
        assert 0.70 <= st.x <= 0.75 + 1e-9
        x = st.x
        core.step(0.5, 0.5)
        assert core.state().x == x  # stays stopped until reset
        core.reset()
        assert not core.state().collided and core.state().pose == (0.0, 0.0, 0.0)


def test_no_false_collision_when_passing_close():
    w = world(wall=[{"from": [-2.0, 0.3], "to": [2.0, 0.3], "thickness": 0.1}])  # face at y = 0.25
    with SimCore(w) as core:
        core.reset(start=(-1.5, 0.0, 0.0))
        for _ in range(50):
            core.step(0.5, 0.0)
        assert not core.state().collided and core.state().x > 0.5


def test_collision_with_a_mover_and_the_lidar_sees_it_move():
    w = world(mover=[{"shape": "cylinder", "radius": 0.25, "waypoints": [[3.0, 0.0], [-3.0, 0.0]],
                      "speed": 0.5, "mode": "pingpong"}])
    with SimCore(w, lidar=EXACT) as core:
        seen = []
        while not core.state().collided and core.t < 10.0:
            seen.append(float(core.scan()[180]))
            core.step(0.0, 0.0)  # the robot stands still; the mover comes at it
        st = core.state()
        assert st.collided and st.collided_with == "mover[0]"
        # the mover's near side is at 3 - 0.25 - 0.5 t: the lidar tracks it
        assert seen[0] == pytest.approx(2.75, abs=0.01) and seen[10] == pytest.approx(2.25, abs=0.01)
        assert core.t == pytest.approx((3.0 - 0.45) / 0.5, abs=0.11)


def test_box_mover_collision_and_reset_puts_movers_back():
    w = world(mover=[{"shape": "box", "size": [0.4, 0.4], "waypoints": [[0.0, 2.0], [0.0, -2.0]], "speed": 1.0}])
    with SimCore(w) as core:
        for _ in range(30):
            core.step(0.0, 0.0)
        assert core.state().collided_with == "mover[0]"
        core.reset()
        assert core.t == 0.0 and core.mover_xy[0] == (0.0, 2.0) and not core.state().collided


def test_several_robots_see_and_hit_each_other():
    w = world(start=[0.0, 0.0, 0.0], starts=[[2.0, 0.0, math.pi]])
    with SimCore(w, robots=("r0", "r1"), lidar=EXACT) as core:
        assert float(core.scan("r0")[180]) == pytest.approx(1.8, abs=0.01)
        assert float(core.scan("r1")[180]) == pytest.approx(1.8, abs=0.01)
        for _ in range(40):
            core.step_all({"r0": (0.5, 0.0), "r1": (0.5, 0.0)})
        assert core.state("r0").collided_with == "r1" and core.state("r1").collided_with == "r0"
        # resetting one robot of several leaves the world time and the other robot alone
        t = core.t
        core.reset(robot="r0", start=(-1.0, -1.0, 0.0))
        assert core.t == t and core.state("r1").collided and core.state("r0").pose == (-1.0, -1.0, 0.0)


def test_start_inside_an_obstacle_is_refused():
    w = world(box=[{"center": [2.0, 2.0], "size": [1.0, 1.0]}])
    with SimCore(w) as core:
        with pytest.raises(ValueError, match="inside an obstacle"):
            core.reset(start=(2.0, 2.0, 0.0))
        with pytest.raises(ValueError, match="outside"):
            core.reset(start=(9.0, 0.0))


def test_two_cores_are_independent_clients():
    with SimCore("empty") as a, SimCore("arena") as b:
        assert a.cid != b.cid
        a.step(0.5, 0.0)
        assert b.state().x == 0.0 and a.state().x > 0.0
        assert float(a.scan()[180]) > 4.5 and float(b.scan()[180]) < 4.0  # each sees its own world


def test_occupancy_grid_message():
    with SimCore("map8x4") as core:
        m = core.occupancy_grid()
        assert (m.width, m.height, m.resolution) == (160, 80, 0.05)
        assert (m.origin_x, m.origin_y) == (-1.0, -2.0)
        assert m.data.dtype == np.int8 and set(np.unique(m.data)) == {0, 100}


def test_near_statics_hold_every_shape_within_contact_reach():
    """The per-robot list of nearby static shapes, reused while the robot stays within NEAR_SLACK
    of where it was made, holds every shape whose box is within contact reach."""
    from services.sim.core import NEAR_SLACK

    core = SimCore("warehouse")
    st = core.robots["r0"]
    reach = core.robot_cfg.radius + 0.05
    rng = np.random.default_rng(0)
    xmin, ymin, xmax, ymax = core.world.bounds
    x, y = st.x, st.y
    for _ in range(400):
        # a random walk: mostly small moves (the list is reused), now and then a jump
        step = NEAR_SLACK * 0.4 if rng.random() < 0.9 else 3.0
        x = float(np.clip(x + rng.uniform(-step, step), xmin, xmax))
        y = float(np.clip(y + rng.uniform(-step, step), ymin, ymax))
        st.x, st.y = x, y
        near = {body for _, body in core._near_statics(st, reach)}
        for (x0, y0, x1, y1), body in zip(core._static_aabb, core.static_bodies):
            gx, gy = max(x0 - x, 0.0, x - x1), max(y0 - y, 0.0, y - y1)
            if math.hypot(gx, gy) <= reach:
                assert body in near
    core.close()
