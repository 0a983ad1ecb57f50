"""The waypoint follower: order, switching, goal, safety stop, stalled -> Replan, no_path."""

from __future__ import annotations

import math

import numpy as np

from common.messages import LaserScan, Odometry, Path
from services.local_controller.follower import FollowerConfig, WaypointFollower
from services.local_controller.pid import PIDController
from services.local_controller.recovery import RecoveryConfig
from tests.raycast import AINC, AMIN, disc_ranges

# the stall rules alone: recovery's first step is the replan (its sequence: test_controller_recovery)
REPLAN_AT_ONCE = RecoveryConfig(order=("replan",))


def scan(seq: int, stamp: float, ranges=None) -> LaserScan:
    r = np.full(360, np.inf, np.float32) if ranges is None else np.asarray(ranges, np.float32)
    return LaserScan(stamp=stamp, seq=seq, angle_min=AMIN, angle_max=AMIN + 359 * AINC,
                     angle_increment=AINC, range_min=0.2, range_max=10.0, ranges=r)


def path(points, status="ok", goal_id="g1") -> Path:
    return Path(stamp=0.0, goal_id=goal_id, planner="test", status=status,
                points=np.asarray(points, np.float32).reshape(-1, 2))


class Kinematic:
    """A unicycle integrated at 0.1 s (enough to close the loop in a unit test)."""

    def __init__(self) -> None:
        self.x = self.y = self.th = 0.0
        self.t = 0.0

    def odom(self) -> Odometry:
        return Odometry(stamp=self.t, x=self.x, y=self.y, theta=self.th, v=0.0, w=0.0)

    def apply(self, v: float, w: float, dt: float = 0.1) -> None:
        self.th += w * dt
        self.x += v * math.cos(self.th) * dt
        self.y += v * math.sin(self.th) * dt
        self.t += dt


def drive(f: WaypointFollower, robot: Kinematic, n: int, ranges=None):
    results = []
    for _i in range(n):
        seq = int(robot.t * 10 + 0.5)
        res = f.step(scan(seq, robot.t, ranges), robot.odom())
        assert res.twist.seq == seq  # every scan is answered, echoing its seq
        robot.apply(res.twist.v, res.twist.w)
        results.append(res)
    return results


def test_idle_without_path_answers_zero():
    f = WaypointFollower(PIDController())
    res = f.step(scan(7, 0.0), Kinematic().odom())
    assert (res.twist.v, res.twist.w, res.twist.seq) == (0.0, 0.0, 7)
    assert res.status.state == "idle"


def test_drives_waypoints_in_order_and_stops_at_goal():
    f = WaypointFollower(PIDController())
    robot = Kinematic()
    f.set_path(path([[1.0, 0.0], [1.0, 1.0], [0.0, 1.0]]))
    seen_index = []
    for _ in range(300):
        res = drive(f, robot, 1)[0]
        if res.status is not None:
            seen_index.append(res.status.waypoint_index)
        if f.state == "reached":
            break
    assert f.state == "reached"
    assert math.hypot(robot.x - 0.0, robot.y - 1.0) <= f.cfg.d_goal + 0.06
    assert seen_index == sorted(seen_index) and max(seen_index) == 2
    res = f.step(scan(999, robot.t), robot.odom())
    assert res.twist.v == 0.0 and res.twist.w == 0.0  # stays stopped


def test_safety_stop_zeroes_v_but_allows_turning():
    f = WaypointFollower(PIDController(), FollowerConfig(risk_threshold=1000))
    f.set_path(path([[0.0, 3.0]]))  # to the left: PID turns and would drive
    r = np.full(360, 0.24, np.float32)  # everything under the 0.25 m hard minimum
    res = f.step(scan(0, 0.0, r), Kinematic().odom())
    assert res.twist.v == 0.0 and res.twist.w > 0
    f2 = WaypointFollower(PIDController(), FollowerConfig(safety_stop=False, risk_threshold=1000))
    f2.set_path(path([[3.0, 0.1]]))
    assert f2.step(scan(0, 0.0, r), Kinematic().odom()).twist.v > 0


def test_blocked_by_risk_count_emits_replan_with_near_hits_and_waits():
    cfg = FollowerConfig(risk_threshold=5, safety_stop=False, recovery=REPLAN_AT_ONCE)
    f = WaypointFollower(PIDController(), cfg)
    f.set_path(path([[3.0, 0.0]]))
    r = np.full(360, np.inf, np.float32)
    r[170:190] = 0.28  # an obstacle right ahead, within d_collision
    r[0] = 5.0         # a far hit: not in the Replan (beyond replan_radius)
    robot = Kinematic()
    replans = [res.replan for res in (f.step(scan(i, 0.1 * i, r), robot.odom()) for i in range(10)) if res.replan]
    assert len(replans) == 1
    rp = replans[0]
    assert rp.reason == "blocked" and rp.goal_id == "g1"
    assert len(rp.obstacles) == 20
    assert np.all(np.hypot(rp.obstacles[:, 0], rp.obstacles[:, 1]) < 0.3)
    assert f.state == "planning"
    res = f.step(scan(11, 1.1, r), robot.odom())
    assert res.twist.v == 0.0 and res.twist.w == 0.0 and res.replan is None
    f.set_path(path([[0.0, 3.0]], goal_id="g1"))  # new waypoints: drive again
    assert f.state == "driving"


def test_blocked_by_no_progress():
    f = WaypointFollower(PIDController(), FollowerConfig(no_progress_s=2.0, recovery=REPLAN_AT_ONCE))
    f.set_path(path([[3.0, 0.0]]))
    odom = Kinematic().odom()  # the robot never moves (stuck)
    got = None
    for i in range(40):
        res = f.step(scan(i, 0.1 * i), Odometry(stamp=0.1 * i, x=0.0, y=0.0, theta=0.0, v=0.0, w=0.0))
        if res.replan:
            got = 0.1 * i
            break
    assert got is not None and 2.0 < got <= 2.3
    assert odom.x == 0.0


def test_no_path_fails():
    f = WaypointFollower(PIDController())
    f.set_path(path(np.zeros((0, 2)), status="no_path"))
    res = f.step(scan(0, 0.0), Kinematic().odom())
    assert res.status.state == "failed" and res.twist.v == 0.0


def test_follower_keeps_clear_of_a_mover_crossing_its_path_and_forgets_it_after_a_reset():
    # path straight along +x; a 0.25 m disc crosses x = 1.6 upward at 0.3 m/s, timed to meet the robot
    def run(dynamic: bool):  # 15 s
        f = WaypointFollower(PIDController(), FollowerConfig(dynamic_avoidance=dynamic))
        f.set_path(path([[0.0, 0.0], [3.0, 0.0]]))
        robot = Kinematic()
        gap = math.inf
        for k in range(150):
            my = -1.2 + 0.3 * robot.t
            res = f.step(scan(k, robot.t, disc_ranges((robot.x, robot.y, robot.th), 1.6, my, 0.25)), robot.odom())
            robot.apply(res.twist.v, res.twist.w)
            gap = min(gap, math.hypot(robot.x - 1.6, robot.y - (-1.2 + 0.3 * robot.t)) - 0.45)
        return f, gap, robot

    plain, gap_plain, _ = run(False)
    shielded, gap, robot = run(True)
    assert gap_plain < 0.0  # without the shield, the mover runs into the robot
    # with it, the robot commits to getting across ahead of the mover (its 4.5 s rollout stays
    # clear) and never touches it ...
    assert gap > 0.0
    assert robot.x > 2.5  # ... and gets to the goal
    ahead = disc_ranges((robot.x, robot.y, robot.th), robot.x + 1.0, robot.y, 0.25)
    shielded.step(scan(151, robot.t, ahead), robot.odom())
    assert shielded.tracker.tracks
    shielded.step(scan(0, 0.0), Odometry(0.0, 0.0, 0.0, 0.0, 0.0, 0.0))  # sim time went back
    assert shielded.tracker.tracks == []
