"""The waypoint follower: any controller, driven along a Path, with safety stop and blocking detection.

Per scan (:meth:`WaypointFollower.step`): build the 124-value state toward the current waypoint,
ask the controller for (v, w), and return the Twist answering that scan plus, when due, a NavStatus
and a Replan. Behaviour:

- waypoints in order; the target switches to the next one within ``d_wp``; at the last one the
  goal counts as reached within ``d_goal`` -> zero command, state "reached";
- safety stop: a beam under ``safety_min`` forces v = 0 (turning in place stays allowed: a disc
  robot cannot hit anything by rotating), on by default outside training; and v is capped so the
  robot can brake (at ``decel``) before the nearest return in its swept corridor ahead, since with
  the sim's acceleration limit a stop from 0.5 m/s takes 0.125 m;
- spin recovery: when the safety cap holds the robot still but the waypoint lies off to a side,
  it turns toward it in place;
- stalled: more than ``risk_threshold`` consecutive scans with min range <= ``d_collision`` (the
  paper's collision-count threshold, eq. (3)), no progress of ``progress_eps`` toward the current
  waypoint for ``no_progress_s``, the safety cap holding the robot still (not turning) against
  the controller's wish for ``held_s``, or a crawl (under ``crawl_dist`` in ``crawl_s`` within
  ``crawl_near`` of a return) -> the recovery sequence (:mod:`recovery`: rotate, creep,
  wait for a mover, replan; state "driving", detail "recovering: ..."), its commands under the same
  safety stop, braking cap and mover shield as the controller's. Its replan step stops the robot
  and sends Replan(reason "blocked") with the laser hits within ``replan_radius`` of the robot,
  state "planning" until new waypoints arrive; when its rounds are spent the goal is "failed" with
  detail "stalled: recovery exhausted (rotate n, creep n, wait n, replan n)". ``recovery=None``
  replans at the first stall, as before;
- a Path with status "no_path" (or no points) -> state "failed", zero command;
- moving obstacles (``dynamic_avoidance``, on by default): every scan updates a
  :class:`~services.local_controller.movers.MoverTracker`; a command predicted to meet a mover
  within the shield's horizon is replaced by the nearest one that does not (see :mod:`movers`);
- yielding (``yielding``, opt-in, with dynamic avoidance): a mover coming head-on where there is no room
  to let it by makes the robot back off along the path it drove to the last spot with room on a
  side, pull in there and wait until the mover has passed (with ``step_aside``, a robot halted in
  front of one with room beside its line steps aside where it is); state "driving", detail
  "yielding to a mover: PHASE"
  (:mod:`yielding`). Its drive commands go through the front stop and braking cap (pulling in, at
  0.2 m/s at most, with a 5 cm braking margin), its wait through the shield.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from common.geometry import scan_points, wrap_angle
from common.messages import LaserScan, NavStatus, Odometry, Path, Replan, Twist
from common.observation import ObservationBuilder, ObservationConfig
from services.local_controller.core import ControlInput, Controller, command_source
from services.local_controller.movers import MoverShield, MoverTracker
from services.local_controller.recovery import (
    BEHAVIOURS,
    Recovery,
    RecoveryAction,
    RecoveryConfig,
    RecoveryInput,
)
from services.local_controller.yielding import Yield, YieldConfig


@dataclass(frozen=True)
class FollowerConfig:
    d_wp: float = 0.4
    d_goal: float = 0.25
    safety_stop: bool = True
    safety_min: float = 0.25        # m from the lidar (robot radius 0.2 + 5 cm)
    robot_radius: float = 0.2
    decel: float = 1.0              # m/s^2 the robot can brake at (the sim's accel_v)
    brake_margin: float = 0.3       # m left between the robot and the obstacle after braking
    spin_bearing: float = 0.35      # rad: blocked ahead with the waypoint further off than this ->
    spin_speed: float = 0.6         # rad/s: turn toward it in place
    d_collision: float = 0.3
    risk_threshold: int = 30
    no_progress_s: float = 10.0
    progress_eps: float = 0.1
    replan_radius: float = 2.0
    status_period: float = 0.5      # s between periodic NavStatus while driving
    dt: float = 0.1
    dynamic_avoidance: bool = True  # track movers in the scan and keep out of their way
    # the caps holding the robot still while the controller wants to go is a stall the no-progress
    # rule took 10 s to see: at an aisle mouth it is the whole episode's time in a few replans
    held_s: float = 2.0
    # squeezed and crawling: within crawl_near of a return for crawl_s while covering under
    # crawl_dist. A learned controller in a 1.0 m aisle can creep along a shelf at 0.05 m/s,
    # progress enough for the no-progress rule, and use up the episode
    crawl_s: float = 5.0
    crawl_dist: float = 0.4
    crawl_near: float = 0.6        # m: a robot centred in a 1.0 m aisle is 0.5 m from either side
    recovery: RecoveryConfig | None = RecoveryConfig()  # None: replan at the first stall
    # a mover coming head-on where it cannot be let by: back off along the driven path to where
    # there is room, pull in, and wait until it has passed (services/local_controller/yielding.py).
    # Opt-in (YieldConfig()): on the generated benchmark it turned collisions into timeouts in the
    # narrow corridors but cost successes elsewhere (see the README, issue 12). None: the shield alone
    yielding: YieldConfig | None = None


@dataclass(frozen=True)
class _Beams:
    """A scan layout's per-beam geometry, kept while the layout stays (every scan of a run has the
    same angles): recomputing angles, cosines and sines was a third of the safety cap's time."""

    key: tuple[float, float, int]   # (angle_min, angle_increment, beams)
    cos: np.ndarray
    sin: np.ndarray
    front: slice | np.ndarray       # the beams within +-60 degrees of the heading
    # no cos or sin is exactly 0, so r * cos and r * sin of an inf or NaN range warn of nothing
    # and stay inf or NaN: the braking cap can then skip masking the non-finite ranges out
    nonzero: bool

    @classmethod
    def of(cls, key: tuple[float, float, int]) -> _Beams:
        angle_min, inc, n = key
        ang = angle_min + inc * np.arange(n)
        cos, sin = np.cos(ang), np.sin(ang)
        idx = np.flatnonzero(np.abs(ang) <= math.pi / 3)
        contiguous = idx.size > 0 and idx[-1] - idx[0] + 1 == idx.size
        front = slice(int(idx[0]), int(idx[-1]) + 1) if contiguous else np.abs(ang) <= math.pi / 3
        return cls(key, cos, sin, front, bool(np.all(cos != 0.0) and np.all(sin != 0.0)))


def _finite_min(r: np.ndarray) -> float:
    """The smallest finite value of r, inf when there is none (one reduction in the usual case)."""
    if r.size == 0:
        return math.inf
    m = float(np.minimum.reduce(r))
    if math.isfinite(m):  # no NaN and no -inf among them; a +inf cannot be the minimum then
        return m
    finite = r[np.isfinite(r)]
    return float(np.minimum.reduce(finite)) if finite.size else math.inf


@dataclass(frozen=True)
class StepResult:
    twist: Twist
    status: NavStatus | None = None
    replan: Replan | None = None


class WaypointFollower:
    def __init__(self, controller: Controller, cfg: FollowerConfig = FollowerConfig(),
                 obs_cfg: ObservationConfig = ObservationConfig()) -> None:
        self.controller, self.cfg = controller, cfg
        self.builder = ObservationBuilder(obs_cfg)
        self.tracker = MoverTracker()
        self.shield = MoverShield()
        self.points = np.zeros((0, 2), np.float32)
        # (points, index, length of the path from that waypoint on): distance_to_goal's memo
        self._rest_len: tuple[np.ndarray | None, int, np.floating] = (None, -1, np.float32(0.0))
        self.goal_id = ""
        self.state = "idle"
        self.detail = ""
        self.index = 0
        self._fresh = False
        self._last_status = -math.inf
        self._changed = True
        self._last_scan_stamp = -math.inf
        self._beam_cache: _Beams | None = None
        # the follower's safety rules bound what recovery may ask for, so it plans with the same ones
        self.recovery = (Recovery(replace(cfg.recovery, robot_radius=cfg.robot_radius, front_stop=cfg.safety_min))
                         if cfg.recovery is not None else None)
        self.yielder = (Yield(replace(cfg.yielding, robot_radius=cfg.robot_radius))
                        if cfg.yielding is not None and cfg.dynamic_avoidance else None)
        self._yielding = False
        self._path_detail = ""
        self._finished = {b: 0 for b in (*BEHAVIOURS, "exhausted")}  # recovery counts of earlier goals
        self._reset_counters(0.0)

    def new_episode(self) -> None:
        """Forget the scan stack and the mover tracks (the sim was reset)."""
        self.builder = ObservationBuilder(self.builder.cfg)
        self.tracker.reset()
        if self.yielder is not None:
            self.yielder.reset()
        self._yielding = False
        self._finish_goal()  # a stall of the old run says nothing about this one (even for the same goal id)
        if self.state == "driving":
            self._set_state("driving", self._driving_detail())

    # ---- inputs -----------------------------------------------------------------------------
    def set_path(self, path: Path, stamp: float | None = None) -> None:
        if self.recovery is not None:
            if path.goal_id != self.goal_id:  # a new goal: a fresh sequence (counts kept in counters)
                self._finish_goal()
            self.recovery.cancel()  # a plan of the same goal (our replan): the sequence goes on
        self.goal_id = path.goal_id
        self.points = np.asarray(path.points, np.float32).reshape(-1, 2)
        self.index = 0
        self._fresh = True  # pick the starting waypoint on the first scan (see _resume_index)
        self.controller.reset()
        if path.status == "no_path" or len(self.points) == 0:
            self._set_state("failed", f"planner: {path.status}")
        else:
            self._path_detail = path.status
            self._set_state("driving", self._driving_detail())
        self._reset_counters(path.stamp if stamp is None else stamp)

    def fail(self, detail: str) -> None:
        """The goal is lost (e.g. the sim reported a collision): stop and say so."""
        if self.state in ("driving", "planning"):
            self._set_state("failed", detail)

    def status_now(self, stamp: float, odom: Odometry) -> NavStatus | None:
        """The NavStatus due at ``stamp`` (only after a change, or periodically while driving)."""
        return self._status(stamp, odom)

    @property
    def counters(self) -> dict[str, int]:
        """Recovery behaviours used over this follower's life, and goals given up ("exhausted")."""
        now = self.recovery.counts if self.recovery is not None else {}
        return {k: v + now.get(k, 0) for k, v in self._finished.items()}

    def _finish_goal(self) -> None:
        if self.recovery is None:
            return
        for k, v in self.recovery.counts.items():
            self._finished[k] += v
        self.recovery.new_goal()

    def _reset_counters(self, stamp: float) -> None:
        self.risk_count = 0
        self.best_dist = math.inf
        self.best_stamp = stamp
        self._held_since: float | None = None
        self._crawl: tuple[float, float, float] | None = None  # (stamp, x, y) the squeeze began at

    def _recovery_note(self) -> str:
        """What recovery has done for this goal, once it has done anything ("" before)."""
        r = self.recovery
        return f"recovery: {r.summary()}" if r is not None and any(r.counts.values()) else ""

    def _driving_detail(self) -> str:
        note = self._recovery_note()
        return f"{self._path_detail}; {note}" if note else self._path_detail

    def _set_state(self, state: str, detail: str = "") -> None:
        if state != self.state or detail != self.detail:
            self._changed = True
        self.state, self.detail = state, detail

    # ---- one scan ---------------------------------------------------------------------------
    def step(self, scan: LaserScan, odom: Odometry) -> StepResult:
        c = self.cfg
        ranges = np.asarray(scan.ranges, np.float32)
        if scan.stamp < self._last_scan_stamp - 1e-6:
            self.new_episode()  # sim time went back: the scans and tracks belong to the old run
        self._last_scan_stamp = scan.stamp
        self.builder.push_scan(ranges)
        movers = (self.tracker.update(scan.stamp, odom.x, odom.y, odom.theta, ranges, scan.angle_min,
                                      scan.angle_increment) if c.dynamic_avoidance else [])
        if self.state != "driving":
            return StepResult(self._zero(scan), self._status(scan.stamp, odom))
        self._advance(odom)
        goal = self.points[-1]
        if self.index == len(self.points) - 1 and math.hypot(goal[0] - odom.x, goal[1] - odom.y) <= c.d_goal:
            self._set_state("reached", self._recovery_note())
            return StepResult(self._zero(scan), self._status(scan.stamp, odom))
        min_r = _finite_min(ranges)
        # consecutive scans at collision risk (eq. (3)'s count): passing a wall is not being stuck
        self.risk_count = self.risk_count + 1 if min_r <= c.d_collision else 0
        cr = self._crawl
        if min_r > c.crawl_near or (cr is not None and math.hypot(odom.x - cr[1], odom.y - cr[2]) >= c.crawl_dist):
            self._crawl = None  # in the open, or moving on well: not a crawl
        if min_r <= c.crawl_near and self._crawl is None:
            self._crawl = (scan.stamp, odom.x, odom.y)
        rec = self.recovery
        if self.yielder is not None:
            yielded = self._yield(scan, odom, ranges, movers)
            if yielded is not None:
                return yielded
        if rec is not None and rec.active:
            done = self._recover(rec.step(self._recovery_input(scan, odom, ranges, movers)), scan, odom, ranges,
                                 movers, self._zero(scan))
            if done is not None:
                return done
        elif self._blocked(scan.stamp, odom):
            if rec is None:
                self._set_state("planning", "blocked")
                return StepResult(self._zero(scan), self._status(scan.stamp, odom), self._replan(scan, odom))
            done = self._recover(rec.stall(self._recovery_input(scan, odom, ranges, movers)), scan, odom, ranges,
                                 movers, self._zero(scan))
            if done is not None:
                return done
        elif rec is not None and rec.watching:
            rec.moved(self.distance_to_goal(odom))
        v, w = self._command(scan, odom, ranges)
        own = (v, w)  # the controller's command: what follows may change it (Twist.source says so)
        if c.safety_stop:
            wanted = v
            v = self._safety_cap(scan, ranges, v, min_r)
            if wanted - v > 0.05 and v < 0.05:
                w = self._spin_recovery(odom, w)
            # held still against the controller's wish, and not turning out of it either: a stall
            held = wanted - v > 0.02 and v < 0.05 and abs(w) < 0.25
            if not held:
                self._held_since = None
            elif self._held_since is None:
                self._held_since = scan.stamp
        v, w = self._shielded(v, w, odom, movers)
        src = command_source(own, (v, w), self.controller.last_source)
        return StepResult(Twist(stamp=scan.stamp, v=v, w=w, seq=scan.seq, source=src), self._status(scan.stamp, odom))

    @staticmethod
    def _zero(scan: LaserScan) -> Twist:
        """The follower's stop answering ``scan`` (built only on the steps that answer with it)."""
        return Twist(stamp=scan.stamp, v=0.0, w=0.0, seq=scan.seq, source="follower")

    def _safety_cap(self, scan: LaserScan, ranges: np.ndarray, v: float, min_r: float | None = None,
                    margin: float | None = None) -> float:
        """v after the front stop and the braking cap; ``min_r``: the scan's nearest finite return, if known;
        ``margin``: the cap's margin in place of ``brake_margin``."""
        # the front beams are some of the beams, so their nearest finite return is no nearer than
        # min_r: with min_r at or beyond safety_min the front stop cannot bind (the same answer)
        if ((min_r is None or not min_r >= self.cfg.safety_min)
                and self._front_min(scan, ranges) < self.cfg.safety_min):
            return 0.0  # hard stop of forward motion; rotation in place is still allowed
        if not v > 0.0 or self._braking_clear(v, _finite_min(ranges) if min_r is None else min_r, margin):
            return v  # what min(v, braking speed) gives: the cap cannot bind (the cap is >= 0)
        return min(v, self._braking_speed(scan, ranges, margin))

    def _braking_clear(self, v: float, min_r: float, margin: float | None = None) -> bool:
        """Whether every return is so far that the braking cap is surely above v (open space).

        A return the disc would sweep (x > 0, |y| < reach) at range r has x = sqrt(r^2 - y^2) >
        sqrt(r^2 - reach^2) and travel = x - sqrt(reach^2 - y^2) > sqrt(r^2 - reach^2) - reach, so
        with r >= min_r the cap is above sqrt(2 decel (that - brake_margin)). The 1e-6 m given away
        covers the float rounding of the exact computation many times over; v > 0 here."""
        c = self.cfg
        reach = c.robot_radius + 0.02
        if not (c.decel > 0.0 and min_r > reach and math.isfinite(min_r)):
            return min_r == math.inf and c.decel > 0.0  # no finite return at all: nothing to brake for
        gap = math.sqrt(min_r * min_r - reach * reach) - reach - (c.brake_margin if margin is None else margin) - 1e-6
        return gap > 0.0 and math.sqrt(2.0 * c.decel * gap) > v * (1.0 + 1e-9)

    def _shielded(self, v: float, w: float, odom: Odometry, movers) -> tuple[float, float]:
        c = self.cfg
        trail = self.tracker.trail() if c.dynamic_avoidance else np.zeros((0, 3))
        if movers or len(trail):
            static = self.tracker.points[~self.tracker.moving_mask]
            goal = (float(self.points[-1][0]), float(self.points[-1][1]))
            v, w = self.shield.filter((v, w), (odom.x, odom.y, odom.theta), (odom.v, odom.w), movers, static,
                                      trail, goal)
        return v, w

    # ---- yielding to a mover ----------------------------------------------------------------
    def _yield(self, scan: LaserScan, odom: Odometry, ranges: np.ndarray, movers) -> StepResult | None:
        """The yield's command while one runs (front stop and braking cap on it; the shield on its
        wait), else None; its end resets the stall rules (backing off is no stall)."""
        y = self.yielder
        assert y is not None
        pose = (odom.x, odom.y, odom.theta)
        side = self._side_room(scan, ranges)
        y.record(pose, *side)
        act = y.step(scan.stamp, pose, odom.v, movers, self.tracker.points[~self.tracker.moving_mask], side) \
            if movers or y.active else None
        if act is None:
            if self._yielding:
                self._yielding = False
                self._reset_counters(scan.stamp)
                if self.recovery is not None and self.recovery.active:
                    self.recovery.cancel()
                self._set_state("driving", self._driving_detail())
            return None
        self._yielding = True
        phase, v, w = act
        if phase == "aside":  # pulling in beside a wall: slowly, so a short margin brakes in time
            v = min(v, y.cfg.aside_speed)
        if self.cfg.safety_stop:
            v = self._safety_cap(scan, ranges, v, margin=y.cfg.aside_margin if phase == "aside" else None)
        if phase == "wait":
            v, w = self._shielded(v, w, odom, movers)
        self._set_state("driving", f"yielding to a mover: {phase}")
        return StepResult(Twist(stamp=scan.stamp, v=v, w=w, seq=scan.seq, source="follower"),
                          self._status(scan.stamp, odom))

    def _side_room(self, scan: LaserScan, ranges: np.ndarray) -> tuple[float, float]:
        """Free space to the left and to the right (the beams nearest +-90 degrees; 0 where the scan
        does not look that way)."""
        out = []
        for side in (math.pi / 2, -math.pi / 2):
            i = int(round((side - scan.angle_min) / scan.angle_increment))
            i = min(max(i, 0), len(ranges) - 1)
            if abs(scan.angle_min + i * scan.angle_increment - side) > 0.1:
                out.append(0.0)
                continue
            r = ranges[max(i - 2, 0):i + 3]
            r = r[np.isfinite(r)]
            out.append(float(r.min()) if r.size else float(scan.range_max))
        return out[0], out[1]

    # ---- recovery ---------------------------------------------------------------------------
    def _recovery_input(self, scan: LaserScan, odom: Odometry, ranges: np.ndarray, movers) -> RecoveryInput:
        b = self._beams(scan, ranges)
        ok = np.isfinite(ranges) & (ranges < scan.range_max)
        pts = np.stack([ranges[ok] * b.cos[ok], ranges[ok] * b.sin[ok]], axis=1).astype(np.float64)
        p = self.points[self.index]
        bearing = wrap_angle(math.atan2(p[1] - odom.y, p[0] - odom.x) - odom.theta)
        return RecoveryInput(stamp=scan.stamp, pose=(odom.x, odom.y, odom.theta), points=pts, bearing=bearing,
                             distance=math.hypot(p[0] - odom.x, p[1] - odom.y), movers=tuple(movers),
                             remaining=self.distance_to_goal(odom))

    def _recover(self, act: RecoveryAction, scan: LaserScan, odom: Odometry, ranges: np.ndarray, movers,
                 zero: Twist) -> StepResult | None:
        """Carry out what recovery asks; None when the robot is free and the controller drives again."""
        rec = self.recovery
        assert rec is not None
        if act.kind == "drive":
            self._set_state("driving", f"recovering: {act.behaviour} ({rec.summary()})")
            v, w = act.v, act.w
            if self.cfg.safety_stop:  # recovery asks; the safety rules decide, as for any controller
                v = self._safety_cap(scan, ranges, v)
            v, w = self._shielded(v, w, odom, movers)
            tw = Twist(stamp=scan.stamp, v=v, w=w, seq=scan.seq, source="follower")
            return StepResult(tw, self._status(scan.stamp, odom))
        if act.kind == "replan":
            self._set_state("planning", f"blocked ({rec.summary()})")
            return StepResult(zero, self._status(scan.stamp, odom), self._replan(scan, odom))
        if act.kind == "failed":
            self._finished["exhausted"] += 1
            self._set_state("failed", f"stalled: recovery exhausted ({rec.summary()})")
            return StepResult(zero, self._status(scan.stamp, odom))
        # resume: the controller drives again, and the stall rules start over from here
        self._reset_counters(scan.stamp)
        self._set_state("driving", self._driving_detail())
        return None

    def _beams(self, scan: LaserScan, ranges: np.ndarray) -> _Beams:
        key = (scan.angle_min, scan.angle_increment, ranges.shape[0])
        b = self._beam_cache
        if b is None or b.key != key:
            b = self._beam_cache = _Beams.of(key)
        return b

    def _front_min(self, scan: LaserScan, ranges: np.ndarray) -> float:
        """Nearest return within +-60 degrees of the heading: something beside the robot (a mover
        passing, a wall along the aisle) must not freeze it where it stands."""
        return _finite_min(ranges[self._beams(scan, ranges).front])

    def _spin_recovery(self, odom: Odometry, w: float) -> float:
        """Forward motion is blocked but the controller wants to go: if the waypoint is off to a
        side, turn toward it in place (Nav2's spin recovery) rather than push at the obstacle."""
        p = self.points[self.index]
        bearing = wrap_angle(math.atan2(p[1] - odom.y, p[0] - odom.x) - odom.theta)
        if abs(bearing) < self.cfg.spin_bearing:
            return w
        return math.copysign(max(abs(w), self.cfg.spin_speed), bearing)

    def _braking_speed(self, scan: LaserScan, ranges: np.ndarray, margin: float | None = None) -> float:
        """The largest v from which the robot still stops before the nearest return in its path."""
        c = self.cfg
        b = self._beams(scan, ranges)
        r = ranges.astype(np.float64)  # exact; float32 * float64 would cast the same way, per call and slower
        if b.nonzero:  # an inf or NaN range gives an inf or NaN x or y: never "ahead" below
            x, y = r * b.cos, r * b.sin
        else:
            ok = np.isfinite(r)
            x, y = r[ok] * b.cos[ok], r[ok] * b.sin[ok]
        reach = c.robot_radius + 0.02
        # returns the disc would sweep driving straight on
        ahead = np.flatnonzero((x > 0) & (np.abs(y) < reach))
        if ahead.size == 0:
            return math.inf
        # travel until the disc's front touches a return at lateral offset y: x - sqrt(reach^2 - y^2)
        ya = y[ahead]
        travel = x[ahead] - np.sqrt(reach * reach - ya * ya)
        gap = float(np.minimum.reduce(travel)) - (c.brake_margin if margin is None else margin)
        return math.sqrt(2.0 * c.decel * max(gap, 0.0))

    def _resume_index(self, odom: Odometry) -> int:
        """Index of the first waypoint to drive to: the end of the path segment nearest the robot.

        A fresh plan starts at the robot, so this is 1; a path fetched by a restarted controller
        (the latched plan) resumes where the robot is instead of driving back to the plan's start."""
        p = self.points.astype(np.float64)
        if len(p) < 2:
            return 0
        a, b = p[:-1], p[1:]
        ab = b - a
        q = np.array([odom.x, odom.y])
        t = np.clip(((q - a) * ab).sum(1) / np.maximum((ab * ab).sum(1), 1e-12), 0.0, 1.0)
        d = np.linalg.norm(a + ab * t[:, None] - q, axis=1)
        return int(np.argmin(d)) + 1

    def _advance(self, odom: Odometry) -> None:
        if self._fresh:
            self._fresh = False
            self.index = self._resume_index(odom)
        while self.index < len(self.points) - 1:
            p = self.points[self.index]
            if math.hypot(p[0] - odom.x, p[1] - odom.y) > self.cfg.d_wp:
                break
            self.index += 1
            self.best_dist, self._changed = math.inf, True

    def _blocked(self, stamp: float, odom: Odometry) -> bool:
        p = self.points[self.index]
        d = math.hypot(p[0] - odom.x, p[1] - odom.y)
        if d < self.best_dist - self.cfg.progress_eps or not math.isfinite(self.best_dist):
            self.best_dist, self.best_stamp = d, stamp
        stalled = stamp - self.best_stamp > self.cfg.no_progress_s
        held = self._held_since is not None and stamp - self._held_since >= self.cfg.held_s
        crawl = self._crawl is not None and stamp - self._crawl[0] >= self.cfg.crawl_s
        return stalled or held or crawl or self.risk_count > self.cfg.risk_threshold

    def _command(self, scan: LaserScan, odom: Odometry, ranges: np.ndarray) -> tuple[float, float]:
        p = self.points[self.index]
        target = (float(p[0]), float(p[1]))
        obs = self.builder.build(odom.x, odom.y, odom.theta, odom.v, odom.w, target)
        s = self.builder.cfg.target_scale
        inp = ControlInput(obs=obs, target=(float(obs[-2]) * s, float(obs[-1]) * s), v=odom.v, w=odom.w,
                           dt=self.cfg.dt, ranges=ranges, angle_min=scan.angle_min,
                           angle_increment=scan.angle_increment)
        return self.controller.act(inp)

    # ---- outputs ----------------------------------------------------------------------------
    def _replan(self, scan: LaserScan, odom: Odometry) -> Replan:
        pts = scan_points(odom.x, odom.y, odom.theta, scan.ranges, scan.angle_min, scan.angle_increment,
                          max_range=scan.range_max)
        near = pts[np.hypot(pts[:, 0] - odom.x, pts[:, 1] - odom.y) <= self.cfg.replan_radius]
        return Replan(stamp=scan.stamp, goal_id=self.goal_id, reason="blocked", x=odom.x, y=odom.y,
                      obstacles=near.astype(np.float32).reshape(-1, 2))

    def distance_to_goal(self, odom: Odometry) -> float:
        if len(self.points) == 0:
            return 0.0
        # remaining path: to the current waypoint, then along the rest
        rest = self.points[self.index:]
        d = math.hypot(rest[0][0] - odom.x, rest[0][1] - odom.y)
        if len(rest) < 2:
            return float(d)
        memo = self._rest_len
        if memo[0] is not self.points or memo[1] != self.index:  # it changes only with the index or path
            memo = self._rest_len = (self.points, self.index, np.linalg.norm(np.diff(rest, axis=0), axis=1).sum())
        return float(d + memo[2])

    def _status(self, stamp: float, odom: Odometry) -> NavStatus | None:
        due = self.state == "driving" and stamp - self._last_status >= self.cfg.status_period
        if not (self._changed or due):
            return None
        self._changed, self._last_status = False, stamp
        return NavStatus(stamp=stamp, goal_id=self.goal_id, state=self.state, waypoint_index=self.index,
                         n_waypoints=len(self.points), distance_to_goal=self.distance_to_goal(odom),
                         detail=self.detail)
