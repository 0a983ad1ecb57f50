"""Pure bounds checks (common/bounds.py), world-loader limits and scenario limits (issue 16)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from common.bounds import (
    BOUNDS,
    WORLD_LIMITS,
    Area,
    BoundsError,
    check_goal,
    check_grid,
    check_odometry,
    check_path,
    check_replan,
    check_scan,
    check_twist,
    check_xy,
    default_area,
    pose_blocked,
)
from common.codec import DecodeError
from common.messages import Goal, LaserScan, OccupancyGrid, Odometry, Path, Replan, Twist
from services.sim.world import WorldError, parse_world
from services.stack.metrics import ScenarioError, load_scenarios

MAP = Area(0.0, 0.0, 6.0, 3.0)


def grid(res=0.05, w=4, h=4, ox=0.0, oy=0.0) -> OccupancyGrid:
    return OccupancyGrid(stamp=0.0, resolution=res, origin_x=ox, origin_y=oy, width=w, height=h,
                         data=np.zeros((h, w), np.int8))


def test_a_bounds_error_is_a_decode_error_so_it_is_counted_with_them():
    assert issubclass(BoundsError, DecodeError)


@pytest.mark.parametrize("res", [1e-300, 0.0049, 10.01, 1e300])
def test_grid_resolution_outside_5mm_to_10m_is_refused(res):
    with pytest.raises(BoundsError, match="resolution"):
        check_grid(grid(res))


def test_grid_cells_and_placement_are_bounded():
    assert check_grid(grid(0.05, 4, 2, 1.0, -1.0)) == Area(1.0, -1.0, 1.2, -0.9)
    assert check_grid(grid(0.005)) is not None and check_grid(grid(10.0)) is not None
    big = OccupancyGrid(stamp=0.0, resolution=1.0, origin_x=0.0, origin_y=0.0, width=8193, height=8193,
                        data=np.zeros((1, 1), np.int8))  # the header alone claims 67 M cells
    with pytest.raises(BoundsError, match="cells"):
        check_grid(big)
    with pytest.raises(BoundsError, match="beyond"):
        check_grid(grid(1.0, ox=9998.0))
    with pytest.raises(BoundsError, match="stamp"):
        check_grid(OccupancyGrid(stamp=1e12, resolution=0.05, origin_x=0, origin_y=0, width=1, height=1,
                                 data=np.zeros((1, 1), np.int8)))


@pytest.mark.parametrize("x, y", [(1e18, 0.5), (0.5, -1e18), (6.01, 1.0), (-0.01, 1.0), (1e308, 0.0)])
def test_goal_and_odometry_off_the_map_are_refused(x, y):
    with pytest.raises(BoundsError, match="outside the map"):
        check_goal(Goal(stamp=0.0, goal_id="g", x=x, y=y), MAP)
    with pytest.raises(BoundsError, match="outside the map"):
        check_odometry(Odometry(stamp=0.0, x=x, y=y, theta=0.0, v=0.0, w=0.0), MAP)


def test_on_the_map_and_within_1e4_without_one_is_accepted():
    check_goal(Goal(stamp=0.0, goal_id="g", x=6.0, y=0.0), MAP)
    check_goal(Goal(stamp=0.0, goal_id="g", x=9999.0, y=-9999.0), default_area())
    with pytest.raises(BoundsError):
        check_goal(Goal(stamp=0.0, goal_id="g", x=10001.0, y=0.0), default_area())


def replan(x=1.0, y=1.0, pts=()) -> Replan:
    return Replan(stamp=1.0, goal_id="g", reason="blocked", x=x, y=y,
                  obstacles=np.asarray(pts, np.float32).reshape(-1, 2))


def test_replan_position_obstacle_count_and_placement():
    check_replan(replan(pts=[[2.0, 2.0], [15.0, -9.0]]), MAP)  # laser hits up to a lidar range off the map
    with pytest.raises(BoundsError, match="outside the map"):
        check_replan(replan(x=1e308), MAP)
    with pytest.raises(BoundsError, match="outside the map"):
        check_replan(replan(pts=[[3e38, 1.0]]), MAP)
    check_replan(replan(pts=np.ones((BOUNDS.max_obstacles, 2))), MAP)
    with pytest.raises(BoundsError, match="over the bound"):
        check_replan(replan(pts=np.ones((BOUNDS.max_obstacles + 1, 2))), MAP)


def test_path_points_are_bounded():
    p = Path(stamp=0.0, goal_id="g", planner="x", status="ok", points=np.zeros((3, 2), np.float32))
    check_path(p, default_area())
    with pytest.raises(BoundsError):
        check_path(Path(stamp=0.0, goal_id="g", planner="x", status="ok",
                        points=np.array([[2e4, 0.0]], np.float32)), default_area())
    with pytest.raises(BoundsError):
        check_path(Path(stamp=0.0, goal_id="g", planner="x", status="ok",
                        points=np.zeros((BOUNDS.max_path_points + 1, 2), np.float32)), default_area())


def test_check_xy_and_pose_blocked():
    check_xy("reset goal", np.array([1.0, 2.0], np.float32), MAP)
    with pytest.raises(BoundsError):
        check_xy("reset goal", [1e18, 0.0], MAP)
    d = np.zeros((30, 60), np.int8)
    d[5, 5] = 100
    assert pose_blocked(d, 0.1, (0.0, 0.0), 0.55, 0.55)
    assert not pose_blocked(d, 0.1, (0.0, 0.0), 1.55, 0.55)
    assert pose_blocked(d, 0.1, (0.0, 0.0), 6.5, 0.5)  # off the grid


# ---------------------------------------------------------------------------- world loader

def world(**extra) -> dict:
    return {"bounds": [-4.0, -4.0, 4.0, 4.0], **extra}


def test_world_bounds_size_and_counts_are_bounded():
    parse_world(world())
    with pytest.raises(WorldError, match=r"bounds: .*beyond \+-1000 m"):
        parse_world({"bounds": [-1e9, -1e9, 1e9, 1e9]})
    with pytest.raises(WorldError, match="cells, over the bound"):
        parse_world({"bounds": [0.0, 0.0, 500.0, 500.0]})
    boxes = [{"center": [0.0, 0.0], "size": [0.1, 0.1]}] * (WORLD_LIMITS.max_obstacles + 1)
    with pytest.raises(WorldError, match="10001 walls, boxes and cylinders"):
        parse_world(world(box=boxes, start=[2.0, 2.0, 0.0]))
    movers = [{"waypoints": [[0.0, 0.0]]}] * (WORLD_LIMITS.max_movers + 1)
    with pytest.raises(WorldError, match="101 movers"):
        parse_world(world(mover=movers))
    with pytest.raises(WorldError, match="waypoints, over the bound"):
        parse_world(world(mover=[{"waypoints": [[0.0, 0.0]] * 1001}]))
    # a world at the bound loads
    parse_world({"bounds": [-70.0, -70.0, 70.0, 70.0]})


def test_a_world_file_over_the_size_bound_is_refused_before_parsing(tmp_path):
    from services.sim.world import load_world

    p = tmp_path / "big.toml"
    p.write_text('bounds = [-4.0, -4.0, 4.0, 4.0]\n' + "#" * WORLD_LIMITS.max_file_bytes + "\n")
    with pytest.raises(WorldError, match="over the bound"):
        load_world(p)


# ---------------------------------------------------------------------------- scenarios

def scenario(tmp_path, start, goal, world_name="open8x8", seed=0):
    p = tmp_path / "s.json"
    p.write_text(json.dumps({"world": world_name, "episodes": [{"start": start, "goal": goal, "seed": seed}]}))
    return p


def test_scenario_starts_and_goals_must_lie_in_the_world(tmp_path):
    assert load_scenarios(scenario(tmp_path, [0.0, 0.0, 0.0], [2.0, 2.0])).episodes[0].goal == (2.0, 2.0)
    for start, goal, what in [([10.0, 0.0, 0.0], [1.0, 1.0], "start .* outside the bounds"),
                              ([0.0, 0.0], [1e18, 0.0], "goal .* outside the bounds"),
                              ([-3.98, 0.0], [1.0, 1.0], "inside an obstacle")]:
        with pytest.raises(ScenarioError, match=what) as e:
            load_scenarios(scenario(tmp_path, start, goal))
        assert "\n" not in str(e.value) and "s.json" in str(e.value)
    with pytest.raises(ScenarioError, match="seed"):
        load_scenarios(scenario(tmp_path, [0.0, 0.0], [1.0, 1.0], seed=-1))
    with pytest.raises(ScenarioError, match="world"):
        load_scenarios(scenario(tmp_path, [0.0, 0.0], [1.0, 1.0], world_name="no_such_world"))


def scan(**kw) -> LaserScan:
    base = dict(stamp=1.0, seq=3, angle_min=-1.5, angle_max=1.5, angle_increment=3.0 / 359, range_min=0.2,
                range_max=10.0, ranges=np.full(360, 5.0, np.float32))
    base.update(kw)
    return LaserScan(**base)


def test_a_sane_scan_passes_with_no_returns_and_a_clockwise_sweep():
    r = np.full(360, 5.0, np.float32)
    r[:10], r[10:20] = np.inf, np.nan  # no return
    check_scan(scan(ranges=r))
    check_scan(scan(angle_min=1.5, angle_max=-1.5, angle_increment=-3.0 / 359))
    check_scan(scan(ranges=np.full(BOUNDS.max_beams, 5.0, np.float32), angle_increment=BOUNDS.min_angle_increment))
    check_scan(scan(range_max=BOUNDS.max_range, ranges=np.full(360, BOUNDS.max_range, np.float32)))


@pytest.mark.parametrize("kw, what", [
    (dict(stamp=1e300), "stamp"), (dict(stamp=-1e10), "stamp"),
    (dict(ranges=np.full(1_000_000, 5.0, np.float32)), "beams"), (dict(ranges=np.zeros(0, np.float32)), "beams"),
    (dict(range_max=1e308), "range_max"), (dict(range_max=1e4 + 1), "range_max"),
    (dict(range_min=-1.0), "range_min"), (dict(range_min=11.0), "range_min"),
    (dict(angle_increment=0.0), "angle_increment"), (dict(angle_increment=1e-300), "angle_increment"),
    (dict(angle_increment=1e3), "angle_increment"), (dict(angle_increment=-1e308), "angle_increment"),
    (dict(angle_min=-1e18, angle_max=1e18), "angles"),
    (dict(ranges=np.full(360, 3e38, np.float32)), "ranges"), (dict(ranges=np.full(360, -2e4, np.float32)), "ranges"),
])
def test_hostile_but_valid_scans_are_refused(kw, what):
    with pytest.raises(BoundsError, match=what):
        check_scan(scan(**kw))


def test_odometry_speeds_and_heading_are_bounded():
    check_odometry(Odometry(stamp=1.0, x=0.0, y=0.0, theta=-3.1, v=-0.2, w=1.0), default_area())
    check_odometry(Odometry(stamp=1.0, x=0.0, y=0.0, theta=400.0, v=BOUNDS.max_speed, w=-BOUNDS.max_turn),
                   default_area())
    for v, w in ((1e308, 0.0), (0.0, -1e308), (50.01, 0.0), (0.0, 100.01)):
        with pytest.raises(BoundsError, match="v="):
            check_odometry(Odometry(stamp=1.0, x=0.0, y=0.0, theta=0.0, v=v, w=w), default_area())
    with pytest.raises(BoundsError, match="heading"):
        check_odometry(Odometry(stamp=1.0, x=0.0, y=0.0, theta=1e300, v=0.0, w=0.0), default_area())
    for x in (1e18, -1e18):
        with pytest.raises(BoundsError, match="outside"):
            check_odometry(Odometry(stamp=1.0, x=x, y=0.0, theta=0.0, v=0.0, w=0.0), default_area())


def test_twists_within_100x_the_robot_limits_pass_and_beyond_are_refused():
    check_twist(Twist(stamp=1.0, v=0.5, w=-1.0))
    check_twist(Twist(stamp=0.0, v=-50.0, w=100.0))  # absurd for the robot, but the sim clips it
    for v, w in ((1e308, 0.0), (-1e308, 0.0), (0.0, 1e308), (3e38, 3e38), (50.5, 0.0)):
        with pytest.raises(BoundsError, match="Twist v="):
            check_twist(Twist(stamp=1.0, v=v, w=w))
    with pytest.raises(BoundsError, match="stamp"):
        check_twist(Twist(stamp=1e300, v=0.1, w=0.0))
