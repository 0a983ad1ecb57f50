"""Yielding to a mover that comes head-on where the robot cannot let it by.

The generated benchmark's collisions (issue 12) were nearly all of one kind: a mover on its fixed
lane came head-on at the robot in a corridor or aisle, the shield stopped the robot (it drives
forward only, so stopping is the latest-contact choice it has), and the mover, which ignores the
robot, drove into it. 14 of 18 sac + oddpg collisions had the robot at rest or turning in place,
every one was a mover closing on the robot, 11 head-on. Standing still in a mover's lane is the
worst place to be; what a driver does in a single-lane passage is back off to the last wider spot,
pull in, and let the other by. :class:`Yield` does that, from the tracked movers and the scan. It
is opt-in (``FollowerConfig.yielding``): on the benchmark it turned the narrow corridors'
collisions into timeouts but lost successes elsewhere (README, issue 12).

1. **Trigger**: a confirmed mover whose constant-velocity line passes within ``r + r_m +
   hit_margin`` of the robot, coming toward its front (within ``head_on_angle`` of head-on; a
   crossing mover is the shield's), meeting it within ``trigger_ttc`` s (the robot needs about
   3.5 s to turn round), while the robot is in a passage narrower than ``narrow`` (its side beams).
2. **Room here?** The scan's static returns within ``band`` of the robot along the mover's line
   give the walls on either side of that line. If one side has room for the robot clear of the
   mover's disc (``r_m + margin`` from the line, plus ``2 r``), the shield's own avoidance is left
   to it; with ``step_aside`` a robot already halted in front of the mover steps aside there.
3. **Else retreat**: turn round and drive back along the path already driven (the breadcrumbs,
   known free) to the middle of the nearest stretch that had room on a side (``refuge_room`` from
   the crumb, read off the scan's side beams when the robot was there: a junction, a side opening,
   a wider stretch), or to the end of the crumbs; pull in by ``r_m + margin + r`` toward the free
   side.
4. **Wait** there facing where the mover comes from, until no mover has come toward the robot
   for ``clear_s`` (it has passed, or turned back), or ``wait_s`` at most. Then the controller
   drives again.

Pure logic: no clock, no zenoh. The follower passes the stamp, pose, tracked movers and the scan's
static returns, and puts the driving commands through its front stop and braking cap.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from common.geometry import wrap_angle


@dataclass(frozen=True)
class YieldConfig:
    robot_radius: float = 0.2
    hit_margin: float = 0.15     # m: a mover line passing nearer than r + r_m + this comes at the robot ...
    head_on_angle: float = 1.05  # rad: ... when its heading is within this of the robot's, reversed
    margin: float = 0.1          # m kept between the robot's disc and the mover's when aside
    band: float = 0.6            # m along the mover's line round the robot where its walls are read
    trigger_ttc: float = 6.0     # s: a head-on mover meeting the robot within this is yielded to ...
    narrow: float = 1.25         # ... in a passage narrower than this (m, wall to wall across the robot)
    step_aside: bool = False     # halted in front of it with room beside its line: step aside here ...
    aside_ttc: float = 5.0       # ... this late at most (off: in the benchmark the shield did better)
    halted_v: float = 0.1        # m/s
    min_speed: float = 0.12      # m/s: slower movers are the shield's business
    sense_range: float = 4.5     # m
    crumb_step: float = 0.1      # m between breadcrumbs of the driven path
    max_crumbs: int = 800
    refuge_room: float = 0.9     # m from the crumb to a side wall: room to pull in (r_m + margin + 2 r) ...
    refuge_span: float = 0.15    # ... along 2 r + this of the driven path
    lookahead: float = 0.45      # m back along the crumbs steered at
    v_max: float = 0.5
    w_max: float = 1.0
    w_min: float = 0.3           # rad/s while turning in place
    gain_w: float = 2.0
    turn_first: float = 0.5      # rad: further off than this, turn in place before driving
    arrive: float = 0.08         # m
    aside_speed: float = 0.2     # m/s at most while pulling in ...
    aside_margin: float = 0.05   # ... so the follower's braking cap keeps this (not its 0.3 m) to a wall
    wall_keep: float = 0.08      # m between the robot's disc and the wall it pulls in beside
    aside_s: float = 8.0         # s pulling in at most (then it waits where it got to)
    retreat_s: float = 25.0      # s backing off at most
    face_tol: float = 0.2        # rad
    clear_s: float = 1.5         # s with no mover coming toward the robot: it has passed
    wait_s: float = 20.0
    max_s: float = 45.0          # a whole yield, at most


@dataclass
class _Threat:
    center: np.ndarray
    velocity: np.ndarray
    radius: float
    stamp: float

    @property
    def direction(self) -> np.ndarray:
        return self.velocity / max(float(np.hypot(*self.velocity)), 1e-9)


@dataclass
class _Crumb:
    x: float
    y: float
    heading: float
    left: float                  # m of free space to the left of the crumb (perpendicular), as seen
    right: float


@dataclass
class YieldState:
    phase: str                   # "retreat", "aside", "face", "wait"
    t0: float
    threat: _Threat
    target: np.ndarray | None = None      # the point to pull in to (aside)
    refuge: int = -1             # crumb index driven back to (retreat)
    pointer: int = -1            # crumb the retreat is at
    face: float = 0.0            # heading to wait at (toward the mover's approach)
    clear_since: float | None = None
    wait_t0: float = 0.0
    phase_t0: float = 0.0


def head_on(mover, pose: tuple[float, float, float], v: float, cfg: YieldConfig) -> float:
    """Seconds until a mover on its constant-velocity line meets the robot (inf: it does not come
    at it). ``mover``: .center, .velocity, .radius (world frame)."""
    vel = np.asarray(mover.velocity, np.float64)
    s = float(np.hypot(*vel))
    if s < cfg.min_speed:
        return math.inf
    u = vel / s
    rel = np.array([pose[0], pose[1]]) - np.asarray(mover.center, np.float64)
    along = float(rel @ u)
    lateral = abs(float(u[0] * rel[1] - u[1] * rel[0]))
    reach = cfg.robot_radius + float(mover.radius)
    if along <= 0.0 or along > cfg.sense_range or lateral >= reach + cfg.hit_margin:
        return math.inf
    facing = -(math.cos(pose[2]) * u[0] + math.sin(pose[2]) * u[1])  # 1: it comes straight at the robot's front
    if facing < math.cos(cfg.head_on_angle):
        return math.inf  # crossing, or from behind: the shield's business
    return max(along - reach, 0.0) / (s + max(0.0, v * facing))


def side_walls(points: np.ndarray, pose: tuple[float, float, float], threat: _Threat,
               band: float) -> tuple[float, float, float]:
    """(robot's signed offset from the mover's line, nearest wall on the + side, on the - side):
    signed offsets of the static returns within ``band`` of the robot along the line (inf: none)."""
    u = threat.direction
    rel_r = np.array(pose[:2]) - threat.center
    s_r = float(u[0] * rel_r[1] - u[1] * rel_r[0])
    if len(points) == 0:
        return s_r, math.inf, math.inf
    rel = np.asarray(points, np.float64) - threat.center
    along = rel @ u
    lat = u[0] * rel[:, 1] - u[1] * rel[:, 0]
    near = np.abs(along - float(rel_r @ u)) <= band
    lat = lat[near]
    plus, minus = lat[lat > 0.0], -lat[lat < 0.0]
    return s_r, float(plus.min()) if plus.size else math.inf, float(minus.min()) if minus.size else math.inf


def aside_point(points: np.ndarray, pose: tuple[float, float, float], threat: _Threat,
                cfg: YieldConfig) -> np.ndarray | None:
    """Where to stand clear of the mover's line near the robot (the nearer side that has room), or
    None where neither side has."""
    s_r, plus, minus = side_walls(points, pose, threat, cfg.band)
    need = cfg.robot_radius + threat.radius + cfg.margin      # offset from the line, robot centre
    u = threat.direction
    n = np.array([-u[1], u[0]])                               # + side
    best: tuple[float, float] | None = None
    for sign, wall in ((1.0, plus), (-1.0, minus)):
        room = wall - cfg.robot_radius - cfg.wall_keep        # furthest the centre may go that side
        if room < need:
            continue
        target = sign * min(max(need, sign * s_r), room)      # stay put if already clear
        move = abs(target - s_r)
        if best is None or move < best[0]:
            best = (move, target)
    if best is None:
        return None
    return np.array(pose[:2]) + n * (best[1] - s_r)


class Yield:
    def __init__(self, cfg: YieldConfig = YieldConfig()) -> None:
        self.cfg = cfg
        self.crumbs: list[_Crumb] = []
        self.state: YieldState | None = None
        self.count = 0           # yields begun (this follower's life)

    @property
    def active(self) -> bool:
        return self.state is not None

    def reset(self) -> None:
        """A new episode: no driven path, nothing to yield to."""
        self.crumbs = []
        self.state = None

    # ---- the driven path --------------------------------------------------------------------
    def record(self, pose: tuple[float, float, float], left: float, right: float) -> None:
        """Note the pose while driving (every ``crumb_step`` m) with the free space either side."""
        if self.state is not None:
            return
        c = self.crumbs
        if c and math.hypot(pose[0] - c[-1].x, pose[1] - c[-1].y) < self.cfg.crumb_step:
            return
        c.append(_Crumb(float(pose[0]), float(pose[1]), float(pose[2]), float(left), float(right)))
        if len(c) > self.cfg.max_crumbs:
            del c[0]

    # ---- one scan ---------------------------------------------------------------------------
    def step(self, stamp: float, pose: tuple[float, float, float], v: float, movers,
             static_pts: np.ndarray, side: tuple[float, float] | None = None) -> tuple[str, float, float] | None:
        """None: not yielding (the controller drives). Else (phase, v, w): the yield's command;
        phase "wait" is a stand (the follower may let the shield move it). ``side``: the free space
        to the left and right of the robot now (a yield begins only in a passage narrower than
        ``narrow``)."""
        c = self.cfg
        st = self.state
        if st is None:
            if side is not None and side[0] + side[1] >= c.narrow:
                return None
            st = self._trigger(stamp, pose, v, movers, static_pts)
            if st is None:
                return None
            self.state = st
            self.count += 1
        else:
            self._track(stamp, pose, v, movers)
        if stamp - st.t0 > c.max_s:
            return self._end()
        if st.phase == "retreat":
            out = self._retreat(pose) if stamp - st.t0 <= c.retreat_s else None
            if out is not None:
                return ("retreat", *out)
            st.phase, st.phase_t0 = "aside", stamp
            st.target = self._pull_in_point(st.refuge, st.threat)
        if st.phase == "aside":
            out = (self._drive_to(pose, st.target)
                   if st.target is not None and stamp - st.phase_t0 <= c.aside_s else None)
            if out is not None:
                return ("aside", *out)
            st.phase = "face"
        if st.phase == "face":
            err = wrap_angle(st.face - pose[2])
            if abs(err) > c.face_tol and stamp - st.t0 <= c.max_s:
                return ("face", 0.0, self._turn(err))
            st.phase, st.wait_t0 = "wait", stamp
            if st.clear_since is not None:  # nothing coming in sight: watch for clear_s from here
                st.clear_since = stamp
        # wait: no mover coming toward the robot for clear_s, or wait_s at most
        if (st.clear_since is not None and stamp - st.clear_since >= c.clear_s) or stamp - st.wait_t0 >= c.wait_s:
            return self._end()
        return ("wait", 0.0, 0.0)

    def _end(self) -> None:
        if self.state is not None and self.state.pointer >= 0:
            del self.crumbs[self.state.pointer + 1:]  # the crumbs ahead were driven back over
        self.state = None
        return None

    def _trigger(self, stamp, pose, v, movers, static_pts) -> YieldState | None:
        c = self.cfg
        best, best_t = None, math.inf
        for m in movers:
            t = head_on(m, pose, v, c)
            if t < best_t:
                best, best_t = m, t
        if best is None or best_t > c.trigger_ttc:
            return None
        threat = _Threat(np.asarray(best.center, np.float64).copy(), np.asarray(best.velocity, np.float64).copy(),
                         float(best.radius), stamp)
        face = math.atan2(-threat.velocity[1], -threat.velocity[0])
        here = aside_point(static_pts, pose, threat, c)
        if here is not None:
            if not c.step_aside or best_t > c.aside_ttc or abs(v) > c.halted_v:
                return None  # there is room: the shield's avoidance goes on
            return YieldState("aside", stamp, threat, target=here, face=face, phase_t0=stamp)
        refuge = self._refuge(pose)
        st = YieldState("retreat", stamp, threat, refuge=refuge, pointer=len(self.crumbs) - 1, face=face)
        if refuge < 0:  # nowhere driven to go back to: turn to face it and stand (as the shield would)
            st.phase = "face"
        return st

    def _track(self, stamp, pose, v, movers) -> None:
        """The threat as seen now (the nearest mover coming at the robot), and whether one still is."""
        st = self.state
        assert st is not None
        coming = False
        for m in movers:
            vel = np.asarray(m.velocity, np.float64)
            rel = np.array(pose[:2]) - np.asarray(m.center, np.float64)
            d = float(np.hypot(*rel))
            if d < self.cfg.sense_range and float(vel @ rel) / max(d, 1e-9) > 0.05:
                coming = True  # closing on the robot (a passing one has a closing speed below 0 soon)
                if math.isfinite(head_on(m, pose, v, self.cfg)):
                    st.threat = _Threat(np.asarray(m.center, np.float64).copy(), vel.copy(), float(m.radius), stamp)
        if coming:
            st.clear_since = None
        elif st.clear_since is None:
            st.clear_since = stamp

    # ---- where to go ------------------------------------------------------------------------
    def _refuge(self, pose) -> int:
        """Index of the crumb back along the driven path in the middle of the nearest run of crumbs
        with room on a side at least ``2 r + refuge_span`` long (a side opening the robot fits in,
        not its edge), else the oldest crumb; -1 when there are no crumbs behind the robot."""
        c, cfg = self.crumbs, self.cfg
        if len(c) < 2:
            return -1
        need = 2.0 * cfg.robot_radius + cfg.refuge_span
        end = None  # newest crumb of the run being walked (walking back)
        for i in range(len(c) - 2, -1, -1):
            if max(c[i].left, c[i].right) >= cfg.refuge_room:
                end = i if end is None else end
                if math.hypot(c[end].x - c[i].x, c[end].y - c[i].y) >= need:
                    return (i + end) // 2
            else:
                end = None
        return 0

    def _pull_in_point(self, i: int, threat: _Threat) -> np.ndarray | None:
        """From crumb i, toward its freer side, far enough to leave the lane along the crumbs."""
        if not 0 <= i < len(self.crumbs):
            return None
        k = self.crumbs[i]
        need = self.cfg.robot_radius + threat.radius + self.cfg.margin
        sign = 1.0 if k.left >= k.right else -1.0
        room = max(k.left, k.right) - self.cfg.robot_radius - self.cfg.wall_keep
        shift = min(need, max(room, 0.0))
        ang = k.heading + sign * math.pi / 2
        return np.array([k.x + shift * math.cos(ang), k.y + shift * math.sin(ang)])

    # ---- motion -----------------------------------------------------------------------------
    def _turn(self, err: float) -> float:
        c = self.cfg
        return math.copysign(min(c.w_max, max(c.w_min, c.gain_w * abs(err))), err)

    def _retreat(self, pose) -> tuple[float, float] | None:
        """Back along the crumbs to the refuge; None once there."""
        st = self.state
        assert st is not None
        c = self.cfg
        p = np.array(pose[:2])
        while st.pointer > st.refuge and math.hypot(self.crumbs[st.pointer].x - p[0],
                                                    self.crumbs[st.pointer].y - p[1]) < c.lookahead:
            st.pointer -= 1
        k = self.crumbs[st.pointer]
        if st.pointer <= st.refuge and math.hypot(k.x - p[0], k.y - p[1]) < max(c.arrive, 0.15):
            return None
        return self._toward(pose, np.array([k.x, k.y]), slow=st.pointer <= st.refuge)

    def _drive_to(self, pose, target: np.ndarray) -> tuple[float, float] | None:
        if math.hypot(target[0] - pose[0], target[1] - pose[1]) < self.cfg.arrive:
            return None
        return self._toward(pose, target, slow=True)

    def _toward(self, pose, target: np.ndarray, slow: bool) -> tuple[float, float]:
        c = self.cfg
        dx, dy = target[0] - pose[0], target[1] - pose[1]
        err = wrap_angle(math.atan2(dy, dx) - pose[2])
        if abs(err) > c.turn_first:
            return 0.0, self._turn(err)
        d = math.hypot(dx, dy)
        v = c.v_max if not slow else min(c.v_max, 0.15 + 0.8 * d)
        return v * math.cos(err), max(-c.w_max, min(c.w_max, c.gain_w * err))
