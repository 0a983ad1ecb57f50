"""Recovery for a stalled robot: what Nav2's behaviour tree tries before it gives a goal up.

The waypoint follower used to answer every stall with a Replan. At an aisle mouth that is the same
plan again: the robot, within centimetres of a shelf end that its braking cap will not let it pass,
stalls at once and replans forever (issue 12). :class:`Recovery` is the sequence the follower runs
instead, one behaviour at a time, in ``RecoveryConfig.order``:

- ``rotate``: turn in place toward the heading nearest the path's bearing whose straight corridor
  is clear (the path heading itself when it is clear, else the free side). Rotating in place is
  always safe for a disc robot, and it is what frees a robot facing an obstacle at a shallow angle.
  Skipped (not counted) when the robot already points along a clear path: the controller stalled
  by itself, and turning will not help.
- ``creep``: drive slowly (``creep_speed``) along that clear heading, steered toward the bearing and
  away from the nearer side, for ``creep_distance``; not when the clear heading is more than
  ``creep_max_off`` off the bearing (then the plan is blocked, and replanning is what helps).
  The robot cannot reverse (v >= 0, DESIGN.md section 4), so this is forward-sideways, not Nav2's
  back-up.
- ``wait``: when a tracked mover is near, stand still (the shield may still move the robot out of
  its way) until it has gone; skipped, and not counted, when no mover is near. A stall with a mover
  near waits first, before the rest of the pass: turning or creeping toward a mover helps nobody.
- ``replan``: hand over to the global planner (the follower emits its Replan).

A behaviour ends in one of three ways: the robot is *free* (pointed within ``align_tol`` of the
path's bearing with a clear corridor, or a creep covered its distance, or the mover has gone) and
the controller takes over again; it runs out of time (or, for rotate, reaches its heading) and the
next behaviour starts at once; or it is ``replan``. A later stall goes on with the next behaviour
of the pass, round robin, as Nav2's recovery node does. Once the robot is ``progress_reset``
nearer the goal along its plan than when the stalls began (or than when the last plan came), it is
unstuck and the sequence starts afresh.
After ``rounds`` passes of the order that did not help, the goal has failed.

Pure logic: no zenoh, no clock; the caller passes the stamp, the pose, the scan in the robot frame
and the movers. The commands this returns are wishes: the follower passes them through the same
braking cap, front stop and mover shield as any controller's.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

BEHAVIOURS = ("rotate", "creep", "wait", "replan")


@dataclass(frozen=True)
class RecoveryConfig:
    order: tuple[str, ...] = BEHAVIOURS
    rounds: int = 3                  # passes of the order (so replans, with the default order) before failing
    progress_reset: float = 1.0      # m nearer the goal (along the plan) than at the stall: start afresh
    # geometry: the follower sets robot_radius and front_stop from its own config (its safety rules)
    robot_radius: float = 0.2
    side_margin: float = 0.05        # m beyond the radius a corridor must be clear (the cap's is 0.02)
    front_stop: float = 0.25         # m: the follower's front stop (safety_min) ...
    front_half_angle: float = math.pi / 3  # ... within this much of the heading
    clear_distance: float = 0.6      # m a heading's corridor must be clear for (or to the waypoint) ...
    min_clear: float = 0.35          # ... but never less than this (the braking cap's 0.3 m margin + creep)
    max_heading: float = 1.2         # rad: headings looked at, within the 180 degree lidar's view
    heading_step: float = 0.05       # rad between them
    align_tol: float = 0.12          # rad: pointed at a heading
    rotate_speed: float = 0.8        # rad/s, at most ...
    rotate_min_speed: float = 0.3    # ... and at least, while turning
    rotate_gain: float = 2.0         # rad/s per rad of heading error
    rotate_s: float = 6.0            # s before rotating gives up (most of a full turn at rotate_speed)
    creep_speed: float = 0.2         # m/s (the braking cap lowers it near anything ahead)
    creep_gain: float = 1.5          # rad/s per rad toward the clear heading
    creep_centre_gain: float = 1.0   # rad/s per m of clearance difference, toward the freer side
    creep_turn_first: float = 0.5    # rad: further off the clear heading than this, turn before moving
    creep_max_off: float = 1.0       # rad: a clear heading further than this off the plan's bearing: no creep
    creep_w_max: float = 0.8
    creep_distance: float = 1.5      # m driven: free (past an aisle mouth and centred in the aisle)
    creep_s: float = 12.0
    wait_reach: float = 1.5          # m: a mover this near (now or within wait_predict s) is what blocks
    wait_predict: float = 2.0
    wait_clear_s: float = 0.5        # s without one: it has passed
    wait_s: float = 8.0

    def __post_init__(self) -> None:
        unknown = [b for b in self.order if b not in BEHAVIOURS]
        if not self.order or unknown or len(set(self.order)) != len(self.order):
            raise ValueError(f"recovery order must be distinct names from {BEHAVIOURS}, got {self.order!r}")
        if self.rounds < 1:
            raise ValueError(f"recovery rounds must be >= 1, got {self.rounds}")


@dataclass(frozen=True, eq=False)
class RecoveryInput:
    stamp: float
    pose: tuple[float, float, float]          # x, y, theta (odometry)
    points: np.ndarray                         # [k, 2] scan returns in the robot frame (x ahead, y left)
    bearing: float                             # to the current waypoint, robot frame (rad)
    distance: float                            # to the current waypoint (m)
    movers: Sequence = ()                      # tracked movers: .center (world, (2,)), .velocity, .radius
    remaining: float = math.inf                # the plan's length left to the goal (m)


@dataclass(frozen=True)
class RecoveryAction:
    kind: str                                  # "drive" (v, w), "resume", "replan", "failed"
    v: float = 0.0
    w: float = 0.0
    behaviour: str = ""                        # the behaviour that acts (or ended)


@dataclass
class _Running:
    name: str
    t0: float
    direction: float = 0.0                     # the free side, +1 left / -1 right, chosen at the start
    travelled: float = 0.0                     # creep: metres so far
    last_xy: tuple[float, float] | None = None
    clear_since: float | None = None           # wait: when the last blocking mover went


@dataclass
class Recovery:
    cfg: RecoveryConfig = field(default_factory=RecoveryConfig)

    def __post_init__(self) -> None:
        self.counts: dict[str, int] = {b: 0 for b in BEHAVIOURS}
        self.new_goal()

    # ---- the cycle ----------------------------------------------------------------------------
    def new_goal(self) -> None:
        """Forget the cycle (a new goal); the per-behaviour counts are the goal's too."""
        self.counts = {b: 0 for b in BEHAVIOURS}
        self._pass = 0                 # passes of the order begun since the stalls began ...
        self._done: set[str] = set()   # ... and the behaviours of this pass already tried
        # the plan's remaining length when the stalls began (or when a plan came since): progress
        # is measured from here, and only progress toward the goal counts (a creep along a wall
        # that leads away must not reset the order, or the replan never comes)
        self._anchor: float | None = None
        self._reanchor = False
        self.running: _Running | None = None

    @property
    def active(self) -> bool:
        return self.running is not None

    @property
    def behaviour(self) -> str:
        return self.running.name if self.running else ""

    def cancel(self) -> None:
        """A new path came (after our replan, or from elsewhere): stop the behaviour, keep the cycle;
        progress is measured along the new plan from where the robot takes it."""
        self.running = None
        self._reanchor = self._anchor is not None

    @property
    def watching(self) -> bool:
        """Whether :meth:`moved` has anything to do (a stall began and the robot is not unstuck yet):
        the follower works out the remaining distance only then."""
        return self._anchor is not None

    def moved(self, remaining: float) -> None:
        """Driving normally with ``remaining`` metres of plan to go: once that is ``progress_reset``
        less than when the stalls began, the robot is unstuck and the order starts afresh."""
        if self._anchor is None:
            return
        if self._reanchor:
            self._anchor, self._reanchor = remaining, False
        elif remaining <= self._anchor - self.cfg.progress_reset:
            self._anchor, self._pass, self._done = None, 0, set()

    def summary(self) -> str:
        return ", ".join(f"{b} {self.counts[b]}" for b in BEHAVIOURS)

    def stall(self, inp: RecoveryInput) -> RecoveryAction:
        """The follower found the robot stalled: start the next behaviour, and say what to do now."""
        if self._anchor is None or self._reanchor:
            self._anchor, self._reanchor = inp.remaining, False
        return self._next(inp)

    def step(self, inp: RecoveryInput) -> RecoveryAction:
        """One scan of the running behaviour (call only while :attr:`active`)."""
        r = self.running
        assert r is not None, "no recovery behaviour is running"
        c = self.cfg
        if r.direction == 0.0:  # the free side, chosen once: turning back and forth finds nothing
            r.direction = self.free_side(inp)
        if r.name == "rotate":
            if self.free(inp):
                if inp.stamp == r.t0:  # free from the start: the controller stalled by itself, and
                    return self._skip(inp)  # turning will not help
                return self._end("resume")
            if inp.stamp - r.t0 >= c.rotate_s:
                return self._next(inp)
            phi, clear = self.best_heading(inp)
            if not clear:  # nothing clear in view: keep turning to the free side until something is
                return RecoveryAction("drive", 0.0, r.direction * c.rotate_speed, "rotate")
            if abs(phi) <= c.align_tol:  # pointed along a clear heading that is not the path's: creep
                return self._next(inp)
            w = math.copysign(min(c.rotate_speed, max(c.rotate_min_speed, c.rotate_gain * abs(phi))), phi)
            return RecoveryAction("drive", 0.0, w, "rotate")
        if r.name == "creep":
            x, y = inp.pose[0], inp.pose[1]
            if r.last_xy is not None:
                r.travelled += math.hypot(x - r.last_xy[0], y - r.last_xy[1])
            r.last_xy = (x, y)
            if r.travelled >= c.creep_distance:
                return self._end("resume")
            if inp.stamp - r.t0 >= c.creep_s:
                return self._next(inp)
            phi, clear = self.best_heading(inp)
            if not clear:  # no way ahead to creep along: turn toward the free side, in place
                return RecoveryAction("drive", 0.0, r.direction * c.rotate_min_speed, "creep")
            if abs(math.remainder(phi - inp.bearing, math.tau)) > c.creep_max_off:
                # the only way on leads off the plan (a wall across it, not a corner to squeeze
                # round): creeping there explores, which is the planner's job
                return self._skip(inp) if inp.stamp == r.t0 else self._next(inp)
            left, right = self.side_clearance(inp.points)
            w = c.creep_gain * phi + c.creep_centre_gain * float(np.clip(left - right, -0.5, 0.5))
            v = c.creep_speed if abs(phi) <= c.creep_turn_first else 0.0
            return RecoveryAction("drive", v, float(np.clip(w, -c.creep_w_max, c.creep_w_max)), "creep")
        # wait
        if self.blocking_movers(inp):
            r.clear_since = None
        elif r.clear_since is None:
            r.clear_since = inp.stamp
        if r.clear_since is not None and inp.stamp - r.clear_since >= c.wait_clear_s - 1e-6:
            return self._end("resume")
        if inp.stamp - r.t0 >= c.wait_s:
            return self._next(inp)
        return RecoveryAction("drive", 0.0, 0.0, "wait")

    def _skip(self, inp: RecoveryInput) -> RecoveryAction:
        """The running behaviour cannot help from where it starts: not counted, on to the next."""
        self.counts[self.behaviour] -= 1
        return self._next(inp)

    def _end(self, kind: str) -> RecoveryAction:
        name = self.behaviour
        self.running = None
        return RecoveryAction(kind, behaviour=name)

    def _next(self, inp: RecoveryInput) -> RecoveryAction:
        """Start the next behaviour of the order (skipping a wait with no mover near)."""
        c = self.cfg
        self.running = None
        mover = self.blocking_movers(inp)
        while True:  # ends: each turn marks one behaviour done, and past the last pass the goal has failed
            left = [b for b in c.order if b not in self._done]
            if not left:
                self._pass, self._done = self._pass + 1, set()
                continue
            if self._pass >= c.rounds:
                return RecoveryAction("failed", behaviour="exhausted")
            # a mover in the way is waited for first: turning or creeping toward it helps nobody
            name = "wait" if mover and "wait" in left else left[0]
            self._done.add(name)
            if name == "wait" and not mover:
                continue  # nothing to wait for: skipped, not counted
            self.counts[name] += 1
            if name == "replan":
                return RecoveryAction("replan", behaviour="replan")
            self.running = _Running(name, inp.stamp)
            return self.step(inp)

    # ---- what the scan says ---------------------------------------------------------------------
    def corridor_free(self, points: np.ndarray, headings: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Along each relative heading: how far the disc (radius + side margin) can drive straight
        on, and the nearest return within the front stop's sector of that heading (inf: none)."""
        c = self.cfg
        h = np.atleast_1d(np.asarray(headings, np.float64))[:, None]
        if len(points) == 0:
            return np.full(h.shape[0], math.inf), np.full(h.shape[0], math.inf)
        px, py = points[None, :, 0], points[None, :, 1]
        x = px * np.cos(h) + py * np.sin(h)          # [H, k]: the returns in each heading's frame
        y = -px * np.sin(h) + py * np.cos(h)
        half = c.robot_radius + c.side_margin
        ahead = (x > 0) & (np.abs(y) < half)
        travel = np.where(ahead, x - np.sqrt(np.maximum(half * half - y * y, 0.0)), math.inf).min(axis=1)
        sector = np.abs(np.arctan2(y, x)) <= c.front_half_angle
        front = np.where(sector, np.hypot(px, py), math.inf).min(axis=1)
        return travel, front

    def _need(self, distance: float) -> float:
        return max(self.cfg.min_clear, min(self.cfg.clear_distance, distance))

    def heading_clear(self, points: np.ndarray, heading: float, distance: float) -> bool:
        travel, front = self.corridor_free(points, np.array([heading]))
        return bool(travel[0] >= self._need(distance) and front[0] >= self.cfg.front_stop)

    def free(self, inp: RecoveryInput) -> bool:
        """Pointed at the waypoint with a clear corridor: the controller can drive from here."""
        return abs(inp.bearing) <= self.cfg.align_tol and self.heading_clear(inp.points, 0.0, inp.distance)

    def best_heading(self, inp: RecoveryInput) -> tuple[float, bool]:
        """The clear relative heading nearest the waypoint's bearing, and True; (0, False) when no
        heading in view is clear."""
        c = self.cfg
        cand = np.arange(-c.max_heading, c.max_heading + 1e-9, c.heading_step)
        travel, front = self.corridor_free(inp.points, cand)
        clear = (travel >= self._need(inp.distance)) & (front >= c.front_stop)
        if not clear.any():
            return 0.0, False
        off = np.abs(np.angle(np.exp(1j * (cand - inp.bearing))))  # wrapped difference to the bearing
        return float(cand[int(np.argmin(np.where(clear, off, math.inf)))]), True

    def free_side(self, inp: RecoveryInput) -> float:
        """+1 (left) or -1 (right): the clear heading's side, else the side that sees more open
        space (returns capped at 3 m, no return counts 3 m); a tie goes to the waypoint's side."""
        phi, clear = self.best_heading(inp)
        if clear and abs(phi) > 1e-9:
            return math.copysign(1.0, phi)
        n = 180  # the lidar's half-views, as a fan of bearings with the nearest return on each
        ang = np.linspace(-math.pi / 2, math.pi / 2, 2 * n)
        d = np.full(2 * n, 3.0)
        if len(inp.points):
            pa = np.arctan2(inp.points[:, 1], inp.points[:, 0])
            pd = np.minimum(np.hypot(inp.points[:, 0], inp.points[:, 1]), 3.0)
            idx = np.clip(np.searchsorted(ang, pa), 0, 2 * n - 1)
            np.minimum.at(d, idx, pd)
        left, right = float(d[ang > 0].mean()), float(d[ang < 0].mean())
        if abs(left - right) > 1e-3:
            return 1.0 if left > right else -1.0
        return 1.0 if inp.bearing >= 0 else -1.0

    def side_clearance(self, points: np.ndarray) -> tuple[float, float]:
        """Nearest return to the left and to the right (30 to 90 degrees off the heading), capped at 1 m."""
        if len(points) == 0:
            return 1.0, 1.0
        ang = np.arctan2(points[:, 1], points[:, 0])
        d = np.hypot(points[:, 0], points[:, 1])
        side = np.abs(ang) >= math.pi / 6
        left, right = d[side & (ang > 0)], d[side & (ang < 0)]
        return (min(1.0, float(left.min())) if left.size else 1.0,
                min(1.0, float(right.min())) if right.size else 1.0)

    def blocking_movers(self, inp: RecoveryInput) -> bool:
        """A tracked mover within ``wait_reach`` of the robot, now or over the next ``wait_predict`` s."""
        c = self.cfg
        p = np.array(inp.pose[:2], np.float64)
        for m in inp.movers:
            for t in (0.0, 0.5 * c.wait_predict, c.wait_predict):
                q = np.asarray(m.center, np.float64) + np.asarray(m.velocity, np.float64) * t
                if float(np.hypot(*(q - p))) - float(m.radius) <= c.wait_reach:
                    return True
        return False
