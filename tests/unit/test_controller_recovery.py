"""Recovery for a stalled robot (issue 12): rotate, creep, wait for a mover, replan, then give up.

The scripted stall is an aisle mouth: a robot facing +x with a shelf end 4 cm ahead of its body on
the right, the aisle (1.0 m wide) beyond it on the left, and a waypoint down the aisle only 0.13 rad
off its heading, so the follower's spin rule does not turn it and the braking cap holds it still.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from common.messages import Odometry
from services.local_controller.follower import FollowerConfig, WaypointFollower
from services.local_controller.movers import Mover
from services.local_controller.pid import PIDController
from services.local_controller.recovery import Recovery, RecoveryConfig, RecoveryInput
from tests.unit.test_controller_follower import AINC, AMIN, Kinematic, path, scan

# the aisle mouth: (xmin, ymin, xmax, ymax) boxes; the lower shelf's end face is at x = 0.24
LOWER = (0.24, -0.7, 3.3, -0.1)
UPPER = (0.24, 0.9, 3.3, 1.5)
WAYPOINT = (3.0, 0.4)  # the aisle's centre line, 0.13 rad left of the robot's heading


def box_scan(pose: tuple[float, float, float], boxes) -> np.ndarray:
    """Ranges of the 360-beam, 180 degree lidar at ``pose`` against axis-aligned boxes (slab test)."""
    x, y, th = pose
    ang = th + AMIN + AINC * np.arange(360)
    dx, dy = np.cos(ang), np.sin(ang)
    best = np.full(360, np.inf)
    with np.errstate(divide="ignore", invalid="ignore"):
        for x0, y0, x1, y1 in boxes:
            tx0, tx1 = (x0 - x) / dx, (x1 - x) / dx
            ty0, ty1 = (y0 - y) / dy, (y1 - y) / dy
            t_in = np.maximum(np.minimum(tx0, tx1), np.minimum(ty0, ty1))
            t_out = np.minimum(np.maximum(tx0, tx1), np.maximum(ty0, ty1))
            hit = (t_out >= t_in) & (t_in > 0)
            best = np.where(hit & (t_in < best), t_in, best)
    return best.astype(np.float32)


def odom_at(robot: Kinematic) -> Odometry:
    return Odometry(stamp=robot.t, x=robot.x, y=robot.y, theta=robot.th, v=0.0, w=0.0)


def test_the_recovery_sequence_on_a_scripted_stall_ends_in_failed_with_its_reason():
    # wheels slipping at the aisle mouth: whatever is commanded, odometry and scan stay the same
    f = WaypointFollower(PIDController())
    f.set_path(path([[0.0, 0.0], list(WAYPOINT)]))
    ranges = box_scan((0.0, 0.0, 0.0), (LOWER, UPPER))
    odom = Odometry(stamp=0.0, x=0.0, y=0.0, theta=0.0, v=0.0, w=0.0)
    order, replans, twists = [], 0, []
    final = None
    for i in range(1000):  # 100 s of sim time
        t = 0.1 * i
        res = f.step(scan(i, t, ranges), Odometry(stamp=t, x=0.0, y=0.0, theta=0.0, v=0.0, w=0.0))
        twists.append((f.recovery.behaviour, res.twist))
        b = f.recovery.behaviour
        if b and (not order or order[-1] != b):
            order.append(b)
        if res.replan is not None:
            replans += 1
            order.append("replan")
            assert res.replan.reason == "blocked" and res.twist.v == 0.0 and res.twist.w == 0.0
            assert f.state == "planning" and "rotate 1" in f.detail or replans > 1
            f.set_path(path([[0.0, 0.0], list(WAYPOINT)]), stamp=t)  # the planner: the same path again
        if f.state == "failed":
            final = res.status
            break
    assert odom.x == 0.0
    # the order: rotate, creep (no mover near, so no wait), replan; three rounds; then failed
    assert order == ["rotate", "creep", "replan"] * 3
    assert replans == 3
    assert final is not None and final.state == "failed"
    assert final.detail == "stalled: recovery exhausted (rotate 3, creep 3, wait 0, replan 3)"
    # rotate turns toward the free side (the aisle, on the left) and never drives
    rot = [tw for b, tw in twists if b == "rotate"]
    assert rot and all(tw.w > 0 and tw.v == 0.0 for tw in rot)
    assert all(tw.source == "follower" for b, tw in twists if b)
    assert f.counters["rotate"] == 3 and f.counters["exhausted"] == 1
    # failed is final: a stopped robot, no more replans
    res = f.step(scan(2000, 200.0, ranges), Odometry(stamp=200.0, x=0.0, y=0.0, theta=0.0, v=0.0, w=0.0))
    assert res.twist.v == 0.0 and res.replan is None and f.state == "failed"


def test_recovery_commands_stay_under_the_braking_cap_and_the_shield():
    # a post 0.4 m ahead, 0.15 m right: inside the braking cap's corridor straight on (so the cap holds
    # the PID still), outside recovery's corridor turned 0.3 rad left, which it finds clear and creeps on
    cfg = FollowerConfig(held_s=0.0, recovery=RecoveryConfig(order=("creep", "replan")))
    f = WaypointFollower(PIDController(), cfg)
    f.set_path(path([[0.0, 0.0], [3.0, 0.0]]))
    r = np.full(360, np.inf, np.float32)
    r[int(round((math.atan2(-0.15, 0.4) - AMIN) / AINC))] = math.hypot(0.4, 0.15)
    asked = []
    for name in ("stall", "step"):
        def spy(inp, _f=getattr(f.recovery, name)):
            asked.append(_f(inp))
            return asked[-1]
        setattr(f.recovery, name, spy)
    robot = Kinematic()
    first = f.step(scan(0, 0.0, r), odom_at(robot))  # the PID's own command, held still by the cap
    assert first.twist.v == 0.0 and not asked
    res = f.step(scan(1, 0.1, r), odom_at(robot))  # held: a stall, the creep starts
    assert asked[-1].kind == "drive" and asked[-1].behaviour == "creep" and asked[-1].v > 0.05
    assert res.twist.v == 0.0 and res.twist.w == asked[-1].w  # recovery asks, the braking cap decides
    assert f.detail.startswith("recovering: creep")
    # the mover shield sees recovery's commands as it sees the controller's
    seen = []

    def shield(wanted, *args, **kwargs):
        seen.append(wanted)
        return 0.0, -0.5

    f.shield.filter = shield
    f.tracker.trail = lambda: np.array([[1.0, 0.0, 0.3]])  # a remembered lane: the shield is asked
    res = f.step(scan(2, 0.2, r), odom_at(robot))
    assert seen == [(0.0, asked[-1].w)] and (res.twist.v, res.twist.w) == (0.0, -0.5)
    assert f.recovery.behaviour == "creep"


def test_a_robot_at_an_aisle_mouth_recovers_and_reaches_the_waypoint_without_a_replan():
    def run(cfg: FollowerConfig):
        f = WaypointFollower(PIDController(), cfg)
        robot = Kinematic()
        f.set_path(path([[0.0, 0.0], list(WAYPOINT)]))
        replans, gap, behaviours = 0, math.inf, []
        for i in range(600):
            pose = (robot.x, robot.y, robot.th)
            res = f.step(scan(i, robot.t, box_scan(pose, (LOWER, UPPER))), odom_at(robot))
            if f.recovery is not None and f.recovery.behaviour and f.recovery.behaviour not in behaviours:
                behaviours.append(f.recovery.behaviour)
            if res.replan is not None:
                replans += 1
                f.set_path(path([[robot.x, robot.y], list(WAYPOINT)]), stamp=robot.t)  # the same plan
            if f.state == "reached":
                break
            robot.apply(res.twist.v, res.twist.w)
            gap = min(gap, _gap((robot.x, robot.y), (LOWER, UPPER)))
        return f, replans, gap, behaviours

    f, replans, gap, behaviours = run(FollowerConfig())
    assert f.state == "reached" and replans == 0
    assert behaviours[0] == "rotate" and "creep" in behaviours
    assert gap > 0.0  # the disc never touched a shelf
    assert "recovery: rotate 1" in f.detail  # NavStatus says what it took
    # without recovery the same stall is replanned and stalls again, over and over
    f0, replans0, gap0, _ = run(FollowerConfig(recovery=None))
    assert f0.state != "reached" and replans0 >= 3 and gap0 > 0.0


def _gap(p, boxes, radius: float = 0.2) -> float:
    return min(math.hypot(max(x0 - p[0], 0.0, p[0] - x1), max(y0 - p[1], 0.0, p[1] - y1)) - radius
               for x0, y0, x1, y1 in boxes)


def test_a_robot_freed_mid_recovery_resumes_the_path():
    # a box right ahead (a parked pallet jack) stalls the robot; it is taken away while recovery
    # rotates: the robot is free, the controller drives again, the goal is reached, no replan
    f = WaypointFollower(PIDController())
    robot = Kinematic()
    f.set_path(path([[0.0, 0.0], [3.0, 0.0]]))
    pallet = [(0.25, -0.3, 0.6, 0.3)]
    seen_rotate = resumed_at = None
    sources_after = []
    for i in range(400):
        if seen_rotate is not None and i >= seen_rotate + 5:
            pallet = []  # taken away mid-rotation
        pose = (robot.x, robot.y, robot.th)
        res = f.step(scan(i, robot.t, box_scan(pose, pallet)), odom_at(robot))
        assert res.replan is None
        if f.recovery.behaviour == "rotate" and seen_rotate is None:
            seen_rotate = i
        if seen_rotate is not None and not f.recovery.active and resumed_at is None:
            resumed_at = i
        if resumed_at is not None:
            sources_after.append(res.twist.source)
        if f.state == "reached":
            break
        robot.apply(res.twist.v, res.twist.w)
    assert seen_rotate is not None and resumed_at is not None
    assert resumed_at - seen_rotate <= 30  # resumed within 3 s of the pallet going, not after a timeout
    assert f.state == "reached"
    assert f.recovery.counts == {"rotate": 1, "creep": 0, "wait": 0, "replan": 0}
    assert "pid" in sources_after  # the controller's own commands again


class Crawler:
    """A controller that creeps straight on at 0.05 m/s, as ODDPG does along a shelf in an aisle."""

    name, last_source = "crawler", "actor"

    def reset(self) -> None:
        pass

    def act(self, inp) -> tuple[float, float]:
        return 0.05, 0.0


def test_a_crawl_beside_a_shelf_is_a_stall_and_the_same_pace_in_the_open_is_not():
    def first_recovery(boxes) -> tuple[float | None, str]:
        f = WaypointFollower(Crawler())
        robot = Kinematic()
        f.set_path(path([[0.0, 0.0], [10.0, 0.0]]))
        for i in range(80):  # 8 s; the no-progress rule (0.1 m in 10 s) never fires at this pace
            f.step(scan(i, robot.t, box_scan((robot.x, robot.y, robot.th), boxes)), odom_at(robot))
            if f.recovery.active:
                return robot.t, f.recovery.behaviour
            robot.apply(0.05, 0.0)
        return None, ""

    t, behaviour = first_recovery([(-5.0, 0.45, 10.0, 1.0)])  # a shelf 0.25 m from the body, on the left
    assert t == pytest.approx(FollowerConfig().crawl_s, abs=0.15)
    assert behaviour == "creep"  # pointed along a clear path: no turning, the creep drives
    assert first_recovery([]) == (None, "")


# ---- the core alone ------------------------------------------------------------------------------
def _inp(t, points=np.zeros((0, 2)), bearing=0.0, distance=3.0, movers=(), pose=(0.0, 0.0, 0.0), remaining=3.0):
    return RecoveryInput(stamp=t, pose=pose, points=np.asarray(points, float).reshape(-1, 2), bearing=bearing,
                         distance=distance, movers=tuple(movers), remaining=remaining)


def _wall_ahead():  # a wall 0.3 m ahead across the whole view, open only to the left (y > 0.2)
    ys = np.arange(-1.5, 0.2, 0.02)
    return np.stack([np.full_like(ys, 0.3), ys], axis=1)


def test_wait_runs_only_for_a_mover_and_gives_way_to_the_next_behaviour_after_wait_s():
    rec = Recovery(RecoveryConfig(order=("wait", "replan")))
    # no mover near: wait is skipped (and not counted), straight to the replan
    assert rec.stall(_inp(0.0, _wall_ahead())).kind == "replan"
    assert rec.counts["wait"] == 0 and rec.counts["replan"] == 1
    rec = Recovery(RecoveryConfig(order=("wait", "replan")))
    crossing = Mover(np.array([0.8, -1.0]), np.array([0.0, 0.4]), 0.25)  # 1.0 m off, closing
    a = rec.stall(_inp(0.0, _wall_ahead(), movers=[crossing]))
    assert (a.kind, a.behaviour, a.v, a.w) == ("drive", "wait", 0.0, 0.0)
    kinds = _until_done(rec, lambda t: _inp(t, _wall_ahead(), movers=[crossing]))
    # a mover that stays near: wait for wait_s, then the next behaviour
    assert kinds[-1] == "replan" and len(kinds) == pytest.approx(RecoveryConfig().wait_s / 0.1, abs=1)


def _until_done(rec: Recovery, inp, t0: float = 0.1, n: int = 200) -> list[str]:
    """The kinds of action of the running behaviour, scan by scan, until it is no longer "drive"."""
    kinds = []
    for k in range(n):
        kinds.append(rec.step(inp(t0 + 0.1 * k)).kind)
        if kinds[-1] != "drive":
            break
    return kinds


def test_a_stall_with_a_mover_near_waits_first_then_goes_on_with_the_order():
    rec = Recovery()
    near = Mover(np.array([0.8, 0.0]), np.array([0.0, 0.4]), 0.25)
    assert rec.stall(_inp(0.0, _wall_ahead(), movers=[near])).behaviour == "wait"
    t = 0.0
    while rec.behaviour == "wait" and t < 20.0:
        t += 0.1
        a = rec.step(_inp(t, _wall_ahead(), movers=[near]))
    # waited out (wait_s): the pass goes on from its start
    assert a.behaviour == "rotate" and t == pytest.approx(RecoveryConfig().wait_s, abs=0.15)
    assert rec.counts == {"rotate": 1, "creep": 0, "wait": 1, "replan": 0}


def test_wait_resumes_once_the_mover_is_gone():
    rec = Recovery(RecoveryConfig(order=("wait", "replan")))
    near = Mover(np.array([0.8, 0.0]), np.array([0.0, 0.4]), 0.25)
    assert rec.stall(_inp(0.0, movers=[near])).behaviour == "wait"
    assert rec.step(_inp(0.1, movers=[near])).kind == "drive"
    kinds = _until_done(rec, lambda t: _inp(t), t0=0.2)  # no mover any more: gone after wait_clear_s
    assert kinds == ["drive"] * 5 + ["resume"]
    assert rec.counts == {"rotate": 0, "creep": 0, "wait": 1, "replan": 0}


def _points(ranges: np.ndarray) -> np.ndarray:
    ang = AMIN + AINC * np.arange(360)
    ok = np.isfinite(ranges)
    return np.stack([ranges[ok] * np.cos(ang[ok]), ranges[ok] * np.sin(ang[ok])], axis=1)


def test_rotate_turns_toward_the_free_side_and_ends_pointed_at_a_clear_heading():
    # the aisle mouth with the waypoint a little right: the right is the shelf end, the aisle is left
    mouth = _points(box_scan((0.0, 0.0, 0.0), (LOWER, UPPER)))
    rec = Recovery()
    a = rec.stall(_inp(0.0, mouth, bearing=-0.2))
    assert a.behaviour == "rotate" and a.w > 0 and a.v == 0.0
    mirrored = mouth * np.array([1.0, -1.0])
    assert Recovery().stall(_inp(0.0, mirrored, bearing=0.2)).w < 0
    # a wall across the whole view, open only far to the left: nothing in view is clear, so it
    # keeps turning to the side that sees more space (not the waypoint's)
    assert Recovery().stall(_inp(0.0, _wall_ahead(), bearing=-0.3)).w > 0
    # with the waypoint down the aisle (0.13 rad left): turned to the clear heading, on to the creep
    bearing = math.atan2(WAYPOINT[1], WAYPOINT[0])
    rec = Recovery()
    assert rec.stall(_inp(0.0, mouth, bearing=bearing)).w > 0
    phi, clear = rec.best_heading(_inp(0.0, mouth, bearing=bearing))
    assert clear and 0.5 < phi < 1.2
    turned = _points(box_scan((0.0, 0.0, phi), (LOWER, UPPER)))
    a = rec.step(_inp(0.1, turned, bearing=bearing - phi))
    assert a.behaviour == "creep" and a.v > 0
    # a clear heading far off the plan's bearing (a wall across the plan, not a corner): no creep
    rec = Recovery()
    rec.stall(_inp(0.0, mouth, bearing=-0.6))
    assert rec.step(_inp(0.1, turned, bearing=-0.6 - phi)).kind == "replan" and rec.counts["creep"] == 0
    # stalled while pointed along a clear path (the controller crawls by itself): turning will not
    # help, so rotate is skipped, not counted, and the creep drives
    rec = Recovery()
    a = rec.stall(_inp(0.0, np.zeros((0, 2)), bearing=0.05))
    assert a.behaviour == "creep" and a.v > 0 and rec.counts["rotate"] == 0


def test_only_progress_toward_the_goal_starts_the_order_afresh():
    cfg = RecoveryConfig(order=("replan",), rounds=2)
    rec = Recovery(cfg)
    assert rec.stall(_inp(0.0, remaining=5.0)).kind == "replan"  # round 1
    rec.cancel()      # the new plan is taken: progress counts along it ...
    rec.moved(6.0)    # ... from its own length (a detour is longer)
    rec.moved(5.5)    # 0.5 m on: not unstuck (nor is moving sideways, which leaves this as it is)
    assert rec.stall(_inp(1.0, remaining=5.5)).kind == "replan"  # round 2
    rec.cancel()
    rec.moved(5.5)
    rec.moved(5.2)
    assert rec.stall(_inp(2.0, remaining=5.2)).kind == "failed"  # two replans that did not help
    # the same, but 1.1 m nearer the goal along the plan after the first replan: unstuck, afresh
    rec = Recovery(cfg)
    assert rec.stall(_inp(0.0, remaining=5.0)).kind == "replan"
    rec.cancel()
    rec.moved(5.5)
    rec.moved(4.4)
    assert [rec.stall(_inp(t, remaining=4.4)).kind for t in (1.0, 2.0, 3.0)] == ["replan", "replan", "failed"]
    assert rec.counts["replan"] == 3


def test_config_rejects_unknown_or_repeated_behaviours():
    for order in ((), ("spin",), ("rotate", "rotate")):
        with pytest.raises(ValueError):
            RecoveryConfig(order=order)
