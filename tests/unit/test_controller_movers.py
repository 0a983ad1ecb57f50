"""Moving obstacles: the tracker against scans ray-traced by hand, and the shield's choices."""

import math

import numpy as np
import pytest

from services.local_controller.movers import Mover, MoverShield, MoverTracker, ShieldConfig

N, AMIN, INC = 360, -math.pi / 2 + math.pi / 720, math.pi / 360


def scan_of(pose, circles, max_range=10.0):
    """Ranges from pose (x, y, theta) to discs [(cx, cy, r)]: the nearest ray-circle hit, inf if none."""
    x, y, th = pose
    ang = th + AMIN + INC * np.arange(N)
    d = np.stack([np.cos(ang), np.sin(ang)], axis=1)
    out = np.full(N, np.inf)
    for cx, cy, r in circles:
        oc = np.array([x - cx, y - cy])
        b = d @ oc
        disc = b * b - (oc @ oc - r * r)
        t = -b - np.sqrt(np.maximum(disc, 0.0))
        hit = (disc >= 0) & (t > 0) & (t < max_range)
        out = np.where(hit, np.minimum(out, t), out)
    return out


def run_tracker(poses, circles_at, dt=0.1):
    tr = MoverTracker()
    movers = []
    for k, pose in enumerate(poses):
        t = k * dt
        movers = tr.update(t, *pose, scan_of(pose, circles_at(t)), AMIN, INC)
    return tr, movers


def test_a_crossing_cylinder_is_tracked_with_its_velocity():
    # r = 0.25 m, from (2, -1) up at 0.3 m/s; the robot stands still at the origin
    tr, movers = run_tracker([(0.0, 0.0, 0.0)] * 15, lambda t: [(2.0, -1.0 + 0.3 * t, 0.25)])
    assert len(movers) == 1
    m = movers[0]
    assert m.velocity == pytest.approx([0.0, 0.3], abs=0.06)
    assert np.hypot(*(m.center - [2.0, -1.0 + 0.3 * 1.4])) < 0.12
    assert 0.15 <= m.radius <= 0.3


def test_a_static_cylinder_passed_by_a_driving_robot_is_no_mover():
    # the robot drives by at 0.5 m/s, 0.8 m from the cylinder: its visible face slides round it
    poses = [(-1.0 + 0.05 * k, -0.8, 0.0) for k in range(30)]
    tr, movers = run_tracker(poses, lambda t: [(0.5, 0.0, 0.25)])
    assert movers == []
    assert tr.tracks and not tr.moving_mask.any()


def test_walls_are_not_tracked():
    # a "wall" of many touching discs 3 m long: one long segment
    wall = [(2.0, y, 0.05) for y in np.arange(-1.5, 1.5, 0.05)]
    tr, movers = run_tracker([(0.0, 0.0, 0.0)] * 8, lambda t: [(cx + 0.3 * t, cy, r) for cx, cy, r in wall])
    assert movers == [] and tr.tracks == []


def test_time_going_back_resets_the_tracks():
    tr, _ = run_tracker([(0.0, 0.0, 0.0)] * 10, lambda t: [(2.0, -1.0 + 0.3 * t, 0.25)])
    assert tr.tracks
    tr.update(0.0, 0.0, 0.0, 0.0, scan_of((0.0, 0.0, 0.0), []), AMIN, INC)
    assert tr.tracks == [] and tr.movers() == []


def test_rollout_holds_the_command_then_stops_within_the_limits():
    sh = MoverShield(ShieldConfig(commit=1.0, horizon=3.0))
    p = sh.rollout((0.0, 0.0, 0.0), (0.0, 0.0), np.array([[0.5, 0.0]]))[0]
    # v ramps 0.1, 0.2, ... 0.5 (accel 1 m/s^2), held to 1 s, then brakes to 0 by 1.5 s
    assert p[0, 0] == pytest.approx(0.01) and p[1, 0] == pytest.approx(0.03)
    travel = 0.1 * (0.1 + 0.2 + 0.3 + 0.4 + 0.5 * 6 + 0.4 + 0.3 + 0.2 + 0.1)
    assert p[-1, 0] == pytest.approx(travel) and np.allclose(p[:, 1], 0.0)
    assert p[15, 0] == pytest.approx(p[-1, 0])  # standing still after the stop


def test_shield_passes_commands_through_when_nothing_moves_toward_the_robot():
    sh = MoverShield()
    assert sh.filter((0.5, 0.1), (0.0, 0.0, 0.0), (0.5, 0.0), [], np.zeros((0, 2))) == (0.5, 0.1)
    away = Mover(np.array([1.2, 0.0]), np.array([0.3, 0.0]), 0.25)  # ahead, moving off faster than we go
    sure = MoverShield(ShieldConfig(reversal=False))
    assert sure.filter((0.2, 0.0), (0.0, 0.0, 0.0), (0.2, 0.0), [away], np.zeros((0, 2))) == (0.2, 0.0)
    assert not sure.last_override
    # allowing for it to turn back, the robot does not follow it closely
    v, _ = sh.filter((0.2, 0.0), (0.0, 0.0, 0.0), (0.2, 0.0), [away], np.zeros((0, 2)))
    assert sh.last_override and v < 0.2


def test_shield_waits_for_a_mover_crossing_ahead_instead_of_driving_into_its_lane():
    sh = MoverShield(ShieldConfig(reversal=False))
    # the mover will cross x = 1.0 right where full speed ahead would take the robot
    mover = Mover(np.array([1.0, -1.0]), np.array([0.0, 0.5]), 0.25)
    pose, vel = (0.0, 0.0, 0.0), (0.5, 0.0)
    v, w = sh.filter((0.5, 0.0), pose, vel, [mover], np.zeros((0, 2)))
    assert sh.last_override and (v, w) != (0.5, 0.0)
    path = sh.rollout(pose, vel, np.array([[v, w]]))
    assert math.isinf(sh.time_to_contact(path, [mover])[0])  # what it chose stays clear
    assert math.isfinite(sh.time_to_contact(sh.rollout(pose, vel, np.array([[0.5, 0.0]])), [mover])[0])


def test_shield_leaves_a_mover_lane_rather_than_wait_in_it():
    # the robot stands in the lane of a mover coming head-on along x: standing still is a hit
    sh = MoverShield(ShieldConfig(reversal=False))
    mover = Mover(np.array([2.0, 0.0]), np.array([-0.35, 0.0]), 0.25)
    pose, vel = (0.0, 0.0, math.pi / 2), (0.0, 0.0)  # facing +y, across the lane
    stay = sh.rollout(pose, vel, np.array([[0.0, 0.0]]))
    assert math.isfinite(sh.time_to_contact(stay, [mover])[0])
    v, w = sh.filter((0.0, 0.0), pose, vel, [mover], np.zeros((0, 2)))
    assert v >= 0.2  # it drives out of the lane
    assert math.isinf(sh.time_to_contact(sh.rollout(pose, vel, np.array([[v, w]])), [mover])[0])


def test_shield_will_not_dodge_into_a_wall():
    sh = MoverShield(ShieldConfig(reversal=False))
    mover = Mover(np.array([2.0, 0.0]), np.array([-0.35, 0.0]), 0.25)
    wall = np.stack([np.linspace(-2, 2, 200), np.full(200, 0.45)], axis=1)  # 0.25 m clear to the left
    pose, vel = (0.0, 0.0, math.pi / 2), (0.0, 0.0)
    v, w = sh.filter((0.0, 0.0), pose, vel, [mover], wall)
    assert sh.static_ok(sh.rollout(pose, vel, np.array([[v, w]])), pose, wall)[0]


def test_pieces_of_wall_cut_off_by_an_object_in_front_are_not_tracked():
    # a 1.2 m wall 3 m ahead, its middle hidden by a pillar 1.5 m ahead: the two visible ends of the
    # wall are short segments, but the beams beside them see nearer (the pillar), so no detection
    wall = [(3.0, y, 0.03) for y in np.arange(-0.6, 0.6, 0.03)]
    tr, _ = run_tracker([(0.0, 0.0, 0.0)] * 3, lambda t: wall + [(1.5, 0.0, 0.25)])
    assert len(tr.tracks) == 1
    assert np.hypot(*(tr.tracks[0].center - [1.5, 0.0])) < 0.2


def test_the_tracker_remembers_the_lane_a_mover_went_along():
    tr, _ = run_tracker([(0.0, 0.0, 0.0)] * 30, lambda t: [(2.0, -1.0 + 0.3 * t, 0.25)])  # to y = -0.13
    lane = tr.trail()
    assert len(lane) >= 5
    assert np.all(np.abs(lane[:, 0] - 2.0) < 0.15)  # cells along x = 2 ...
    assert lane[:, 1].min() < -0.6 and lane[:, 1].max() > -0.3  # ... over the stretch it was seen on
    assert np.all((lane[:, 2] > 0.1) & (lane[:, 2] < 0.35))
    tr.update(0.0, 0.0, 0.0, 0.0, scan_of((0.0, 0.0, 0.0), []), AMIN, INC)  # a new episode
    assert len(tr.trail()) == 0


LANE = np.array([(1.0, y, 0.25) for y in np.arange(-1.0, 1.01, 0.1)])  # a lane along x = 1


def test_parking_is_refused_within_reach_of_a_lane_except_at_the_goal():
    sh = MoverShield()
    reach = 0.2 + 0.25 + sh.cfg.margin  # robot + mover + margin
    ends = np.array([[1.0 - reach - 0.02, 0.0], [1.0 - reach + 0.05, 0.0], [1.0, 0.0]])
    paths = np.repeat(ends[:, None, :], 3, axis=1)
    assert sh.parking_ok(paths, (0.0, 0.0, 0.0), LANE).tolist() == [True, False, False]
    assert sh.parking_ok(paths, (0.0, 0.0, 0.0), LANE, goal=(1.0, 0.1)).tolist() == [True, False, True]
    # standing in the lane already: resting no deeper in it is allowed, going deeper is not
    inside = (1.0 - reach + 0.05, 0.0, 0.0)
    assert sh.parking_ok(paths, inside, LANE).tolist() == [True, True, False]


def test_shield_does_not_stop_in_a_remembered_lane_but_crosses_it():
    sh = MoverShield()
    pose = (0.2, 0.0, 0.0)  # facing the lane at x = 1, no mover in sight
    # a slow creep for 2 s would end at the lane's edge, within its reach: refused
    v, w = sh.filter((0.25, 0.0), pose, (0.25, 0.0), [], np.zeros((0, 2)), LANE)
    assert sh.last_override and (v, w) != (0.25, 0.0)
    assert sh.parking_ok(sh.rollout(pose, (0.25, 0.0), np.array([[v, w]]), sh.cfg.cross_commit), pose, LANE)[0] or \
        sh.parking_ok(sh.rollout(pose, (0.25, 0.0), np.array([[v, w]])), pose, LANE)[0]
    # full speed carries the robot across within the crossing commit: allowed
    assert sh.filter((0.5, 0.0), pose, (0.5, 0.0), [], np.zeros((0, 2)), LANE) == (0.5, 0.0)
    assert not sh.last_override
