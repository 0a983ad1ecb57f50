"""Yielding to a head-on mover (services/local_controller/yielding.py): the trigger's time to contact,
the room beside a mover's line, and a scripted mover in a 0.9 m corridor that the robot backs off
from to a side opening, pulls in at and lets by."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pytest

from services.local_controller.yielding import Yield, YieldConfig, _Threat, aside_point, head_on
from tests.raycast import disc_ranges


@dataclass
class M:  # a tracked mover as the tracker reports it
    center: np.ndarray
    velocity: np.ndarray
    radius: float


def mover(x, y, vx, vy, r=0.25) -> M:
    return M(np.array([x, y], float), np.array([vx, vy], float), r)


def walls(y_left: float, y_right: float, x0=-6.0, x1=6.0, step=0.05) -> np.ndarray:
    xs = np.arange(x0, x1, step)
    return np.concatenate([np.stack([xs, np.full_like(xs, y_left)], 1), np.stack([xs, np.full_like(xs, y_right)], 1)])


def test_head_on_time_to_contact_by_hand():
    cfg = YieldConfig()
    # 3 m ahead, 0.5 m/s toward a standing robot: (3 - 0.2 - 0.25) / 0.5 = 5.1 s
    assert head_on(mover(3, 0, -0.5, 0), (0, 0, 0), 0.0, cfg) == pytest.approx(5.1)
    # the robot driving at it at 0.5 m/s halves it: 2.55 / 1.0
    assert head_on(mover(3, 0, -0.5, 0), (0, 0, 0), 0.5, cfg) == pytest.approx(2.55)
    # its line passes 0.7 m aside (> 0.2 + 0.25 + 0.15): it does not come at the robot
    assert head_on(mover(3, 0.7, -0.5, 0), (0, 0, 0), 0.0, cfg) == math.inf
    # going away, too slow, or beyond the sensing range
    assert head_on(mover(3, 0, 0.5, 0), (0, 0, 0), 0.0, cfg) == math.inf
    assert head_on(mover(3, 0, -0.05, 0), (0, 0, 0), 0.0, cfg) == math.inf
    assert head_on(mover(6, 0, -0.5, 0), (0, 0, 0), 0.0, cfg) == math.inf


def test_no_room_beside_a_mover_in_a_0_9_m_corridor_but_room_in_a_1_8_m_one():
    cfg = YieldConfig()
    th = _Threat(np.array([3.0, 0.0]), np.array([-0.5, 0.0]), 0.25, 0.0)
    assert aside_point(walls(0.45, -0.45), (0, 0, 0), th, cfg) is None
    # 0.9 m each side of the line: the centre may go 0.9 - 0.2 - 0.08 = 0.62 >= 0.2 + 0.25 + 0.1 = 0.55
    p = aside_point(walls(0.9, -0.9), (0, 0, 0), th, cfg)
    assert p is not None and p[0] == pytest.approx(0.0) and abs(p[1]) == pytest.approx(0.55)
    # only the left has room: it goes left
    p = aside_point(walls(0.9, -0.45), (0, 0, 0), th, cfg)
    assert p is not None and p[1] == pytest.approx(0.55)


def test_with_room_beside_the_line_the_shield_keeps_it_unless_step_aside_is_on():
    pts = walls(0.9, -0.9)
    m = [mover(2.5, 0, -0.5, 0)]  # contact in (2.5 - 0.45) / 0.5 = 4.1 s <= aside_ttc
    assert Yield().step(0.0, (0, 0, 0), 0.0, m, pts) is None  # the default: the shield's avoidance
    y = Yield(YieldConfig(step_aside=True))
    assert y.step(0.0, (0, 0, 0), 0.3, m, pts) is None  # still moving: the shield's
    act = y.step(0.1, (0, 0, 0), 0.0, m, pts)
    assert act is not None and act[0] == "aside" and y.count == 1


def test_no_yield_begins_in_a_passage_wider_than_narrow():
    y = Yield()
    for x in np.arange(-2.0, 0.01, 0.1):
        y.record((x, 0.0, 0.0), 0.45, 0.45)
    m = [mover(2.5, 0, -0.5, 0)]
    assert y.step(0.0, (0, 0, 0), 0.0, m, walls(0.45, -0.45), side=(0.7, 0.7)) is None  # 1.4 m >= 1.25
    act = y.step(0.1, (0, 0, 0), 0.0, m, walls(0.45, -0.45), side=(0.45, 0.45))
    assert act is not None and act[0] == "retreat"


class Unicycle:
    def __init__(self, x, y, th) -> None:
        self.x, self.y, self.th, self.v = x, y, th, 0.0

    def apply(self, v, w, dt=0.1) -> None:
        self.th = math.atan2(math.sin(self.th + w * dt), math.cos(self.th + w * dt))
        self.x += v * math.cos(self.th) * dt
        self.y += v * math.sin(self.th) * dt
        self.v = v


def test_backs_off_to_a_side_opening_pulls_in_and_lets_a_mover_by():
    """A 0.9 m corridor along x with a side opening on the left at x = -2; the robot drove from
    x = -4 to 0 (1 m wide, so it pulls in at its middle). A mover comes along the corridor's centre
    line from x = 2.5 at 0.4 m/s (a scripted mover: constant velocity, as the tracker reports it,
    seen only while in front of the robot)."""
    y = Yield()
    for x in np.arange(-4.0, 0.01, 0.1):  # the driven path: 0.45 m each side, 1.5 m left at the opening
        y.record((x, 0.0, 0.0), 1.5 if abs(x + 2.0) < 0.5 else 0.45, 0.45)
    robot = Unicycle(0.0, 0.0, 0.0)
    pts = walls(0.45, -0.45, x0=-1.0, x1=4.0)
    phases = []
    t = 0.0
    for _ in range(600):
        mx = 2.5 - 0.4 * t
        rel = math.atan2(0.0 - robot.y, mx - robot.x) - robot.th
        in_view = math.cos(rel) > 0.0 and abs(mx - robot.x) < 4.0
        movers = [mover(mx, 0.0, -0.4, 0.0)] if in_view else []
        act = y.step(t, (robot.x, robot.y, robot.th), robot.v, movers, pts)
        if act is None:
            break
        phases.append(act[0])
        assert act[1] >= 0.0  # forward only
        robot.apply(act[1], act[2])
        t += 0.1
        # the mover's disc never meets the robot's
        assert math.hypot(robot.x - mx, robot.y) > 0.45 or t < 0.2
    assert act is None, "the yield ended"
    assert phases[0] == "retreat" and {"aside", "face", "wait"} <= set(phases)
    # pulled in at the opening: 0.2 + 0.25 + 0.1 = 0.55 m left of the crumb at x = -2
    assert robot.x == pytest.approx(-2.0, abs=0.2) and robot.y == pytest.approx(0.55, abs=0.1)
    assert 2.5 - 0.4 * t < robot.x - 0.5, "it ended once the mover had gone by"
    # the crumbs driven back over are dropped: a later retreat starts from the opening
    assert len(y.crumbs) <= 22


def test_no_driven_path_faces_the_mover_and_waits():
    y = Yield()
    act = y.step(0.0, (0, 0, 0), 0.0, [mover(3, 0, -0.5, 0)], walls(0.45, -0.45))
    assert act is not None and act[0] in ("face", "wait")


def test_reset_forgets_the_path_and_the_yield():
    y = Yield()
    y.record((0, 0, 0), 0.5, 0.5)
    y.record((0.5, 0, 0), 0.5, 0.5)
    assert y.step(0.0, (0.5, 0, 0), 0.0, [mover(3, 0, -0.5, 0)], walls(0.45, -0.45)) is not None
    y.reset()
    assert not y.active and y.crumbs == []


# ---- the follower: the same corridor ray-traced, the PID controller, a mover that ignores the robot


def _ray_segments(pose, segments, n=360):
    x, y, th = pose
    amin, inc = -math.pi / 2 + math.pi / 720, math.pi / 360
    ang = th + amin + inc * np.arange(n)
    dx, dy = np.cos(ang), np.sin(ang)
    out = np.full(n, np.inf)
    for (ax, ay), (bx, by) in segments:  # solve p + t d = a + s (b - a)
        ex, ey = bx - ax, by - ay
        den = dx * ey - dy * ex
        with np.errstate(divide="ignore", invalid="ignore"):
            t = ((ax - x) * ey - (ay - y) * ex) / den
            s = ((ax - x) * dy - (ay - y) * dx) / den
        ok = (np.abs(den) > 1e-12) & (t > 0) & (s >= 0) & (s <= 1)
        out = np.where(ok, np.minimum(out, t), out)
    return out


# a 0.9 m corridor along x from -3 to 9, with a 1 m side opening on the left at x = 0.5 .. 1.5
CORRIDOR = [((-3.0, -0.45), (9.0, -0.45)), ((-3.0, 0.45), (0.5, 0.45)), ((1.5, 0.45), (9.0, 0.45)),
            ((0.5, 0.45), (0.5, 2.0)), ((1.5, 0.45), (1.5, 2.0)), ((0.5, 2.0), (1.5, 2.0)),
            ((-3.0, -0.45), (-3.0, 0.45)), ((9.0, -0.45), (9.0, 0.45))]


def _corridor_run(yielding: bool):
    from common.messages import LaserScan, Odometry, Path
    from services.local_controller.follower import FollowerConfig, WaypointFollower
    from services.local_controller.pid import PIDController

    cfg = FollowerConfig(yielding=YieldConfig()) if yielding else FollowerConfig()
    f = WaypointFollower(PIDController(), cfg)
    f.set_path(Path(stamp=0.0, goal_id="g", planner="test", status="ok",
                    points=np.array([[0.0, 0.0], [8.0, 0.0]], np.float32)))
    robot = Unicycle(-1.5, 0.0, 0.0)
    gap, details, t = math.inf, set(), 0.0
    for k in range(400):
        mx = 8.0 - 0.4 * max(t - 3.0, 0.0)  # leaves x = 8 for -x at 0.4 m/s after 3 s, along y = 0
        pose = (robot.x, robot.y, robot.th)
        r = np.minimum(_ray_segments(pose, CORRIDOR), disc_ranges(pose, mx, 0.0, 0.25)).astype(np.float32)
        amin, inc = -math.pi / 2 + math.pi / 720, math.pi / 360
        res = f.step(LaserScan(stamp=t, seq=k, angle_min=amin, angle_max=amin + 359 * inc, angle_increment=inc,
                               range_min=0.1, range_max=10.0, ranges=r),
                     Odometry(stamp=t, x=robot.x, y=robot.y, theta=robot.th, v=robot.v, w=0.0))
        details.add(f.detail.split(":")[0])
        robot.apply(res.twist.v, res.twist.w)
        t += 0.1
        gap = min(gap, math.hypot(robot.x - mx, robot.y) - 0.45)
        if mx < -2.0:
            break
    return gap, details, robot


def test_follower_backs_off_to_the_opening_and_lets_a_head_on_mover_by():
    gap_plain, _, _ = _corridor_run(False)
    assert gap_plain < 0.0  # the shield alone stops in front of it, and it drives into the robot
    gap, details, robot = _corridor_run(True)
    assert "yielding to a mover" in details
    assert gap > 0.0


def test_a_crossing_mover_is_no_head_on_one():
    cfg = YieldConfig()
    # its line passes through the robot, but it comes from the side (90 degrees off head-on)
    assert head_on(mover(0, -2, 0, 0.5), (0, 0, 0), 0.0, cfg) == math.inf
    # 45 degrees off head-on still counts: sqrt(2^2 + 2^2) - 0.45 over 0.5 m/s
    t = head_on(mover(2, 2, -0.5 / math.sqrt(2), -0.5 / math.sqrt(2)), (0, 0, 0), 0.0, cfg)
    assert t == pytest.approx((math.hypot(2, 2) - 0.45) / 0.5)
