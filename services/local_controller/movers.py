"""Moving obstacles: find them in the scan, and keep any controller's command out of their way.

The follower's static rules (the braking cap, the front stop) assume the world holds still. A
robot that brakes in front of a mover, or waits half inside a mover's lane, is then hit by it: in
``arena_dynamic`` every collision of session 1's stack was of that kind. This layer sits under any
controller, as Nav2's collision monitor does, and works from the laser scan and odometry alone.

1. :class:`MoverTracker` cuts each scan into segments (neighbouring returns closer than a gap).
   A segment small enough to be a mover is a detection. It is *moving* when most of its points lie
   away from every return of the scan ``lookback`` seconds earlier, both in the world frame: a
   static object's surface stays where it was however the robot moves, while the visible face (and
   so the centroid) of a static cylinder slides as the robot drives round it, so centroid motion
   alone would call it a mover. Detections are matched to tracks by the nearest centre; a track's
   velocity is the smoothed displacement of its centre over time.
2. :class:`MoverShield` rolls the robot forward (unicycle, the sim's acceleration limits) and each
   moving track (constant velocity) over ``horizon`` seconds. A command whose rollout stays clear
   of every mover is passed through unchanged. Otherwise the shield picks, on a lattice of (v, w),
   the command nearest the wanted one that stays clear and does not close on a static return; if
   none stays clear, the one that meets the mover latest (for a forward-only robot, waiting in a
   mover's lane is the worst choice there is).
3. Two commitments per command. Each command is rolled out held for ``commit`` s then a stop,
   and held for ``cross_commit`` s (the whole horizon); it is clear when either rollout is. With
   the short one alone, crossing a lane ahead of a mover looks unsafe at every step (the rollout
   stops in the lane), so the robot edged up to lanes and waited at their edge, where the mover
   came back and hit it. Holding on is what a person crossing a road does.
4. Lanes. The tracker remembers every cell a confirmed mover was seen in (:meth:`MoverTracker.trail`);
   no rollout may come to rest within reach of that lane memory (except at the goal), because a
   mover out of sight, or about to turn back at the end of its lane, is still a mover there.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from common.geometry import wrap_angle


@dataclass(frozen=True)
class MoverConfig:
    sense_range: float = 4.0       # m: returns further out are not tracked
    gap: float = 0.12              # m (+ the beam spacing): a larger jump starts a new segment
    max_extent: float = 0.9        # m: longer segments are walls
    foreground_jump: float = 0.3   # m: the beams beside a segment must see at least this much further
    min_points: int = 4
    lookback: float = 0.5          # s between the scans compared for motion
    moved_dist: float = 0.04       # m: grid cell; no older return in the 3 x 3 cells round a return: it moved
    moved_fraction: float = 0.5    # share of a segment's returns that must have moved
    gate: float = 0.4              # m: largest jump of a track's centre between scans
    window: float = 0.8            # s of a track's centres its velocity is fitted over
    min_hits: int = 2              # consecutive moving detections before a track counts
    min_speed: float = 0.08        # m/s
    forget: float = 0.5            # s a track survives unseen ...
    forget_mover: float = 3.0      # ... or a confirmed mover, predicted on, while out of sight
    trail_cell: float = 0.1        # m: grid of the lane memory (where confirmed movers have been)


@dataclass(frozen=True)
class ShieldConfig:
    commit: float = 2.0            # s a candidate command is held (long enough to cross a lane) ...
    horizon: float = 4.5           # ... then the robot brakes and waits; s of prediction in all
    reversal: bool = True          # also predict each mover turning back now, or stopping (pingpong, a person)
    alt_horizon: float = 2.5       # s those two are looked ahead (the mover goes on is looked at to the horizon)
    dt: float = 0.1
    robot_radius: float = 0.2
    margin: float = 0.12           # m kept between the robot and a mover's estimated disc
    growth: float = 0.0            # m/s: the disc grows with the look-ahead (speed and turn errors)
    static_clearance: float = 0.05  # m: candidates must keep this from static returns ...
    static_horizon: float = 2.5    # ... over this much of the rollout (the commit and the stop)
    v_max: float = 0.5
    w_max: float = 1.0
    accel_v: float = 1.0
    accel_w: float = 2.0
    n_v: int = 6
    n_w: int = 9
    lanes: bool = True             # do not stop within reach of a remembered mover lane ...
    cross_commit: float = 4.5      # ... but cross one by holding a command this long (s; 4.5 = the horizon)
    w_weight: float = 0.2          # cost of deviating in w relative to v (per unit range)


@dataclass
class Mover:
    center: np.ndarray             # (2,) world frame
    velocity: np.ndarray           # (2,) m/s
    radius: float


@dataclass(eq=False)
class _Track:
    center: np.ndarray
    stamp: float
    radius: float
    velocity: np.ndarray = field(default_factory=lambda: np.zeros(2))
    moving_hits: int = 0
    history: deque = field(default_factory=deque)  # (stamp, centre) over the fit window
    confirmed: bool = False        # seen moving min_hits times in a row: a mover while tracked

    def at(self, stamp: float) -> np.ndarray:
        """Where it should be at ``stamp``, moved on at its velocity since it was last seen."""
        return self.center + self.velocity * (stamp - self.stamp)


@dataclass
class _Segment:
    centroid: np.ndarray
    ray: np.ndarray                # unit vector from the robot to the centroid
    radius: float
    moved: bool

    def center_for(self, radius: float) -> np.ndarray:
        """The object's centre, for an object of this radius: the visible face lies in front of
        the centre, so the centroid of the returns is pushed back along the ray."""
        return self.centroid + self.ray * 0.5 * radius

    @property
    def center(self) -> np.ndarray:
        return self.center_for(self.radius)


class MoverTracker:
    def __init__(self, cfg: MoverConfig = MoverConfig()) -> None:
        self.cfg = cfg
        self._history: deque[tuple[float, np.ndarray]] = deque()
        self.tracks: list[_Track] = []
        self.points = np.zeros((0, 2))       # this scan's world points (within sense_range)
        self.moving_mask = np.zeros(0, bool)  # which of them belong to a moving segment
        self._trail: dict[tuple[int, int], float] = {}  # cell -> largest mover radius seen there
        self._trail_array: np.ndarray | None = None     # trail() as built last, until a cell changes

    def reset(self) -> None:
        self._history.clear()
        self.tracks = []
        self._trail = {}
        self._trail_array = None
        self.points = np.zeros((0, 2))
        self.moving_mask = np.zeros(0, bool)

    def update(self, stamp: float, x: float, y: float, theta: float, ranges: np.ndarray,
               angle_min: float, angle_increment: float) -> list[Mover]:
        if self._history and stamp < self._history[-1][0] - 1e-9:
            self.reset()  # time went back: a new episode
        r = np.asarray(ranges, np.float64)
        pts, beam = self._points(x, y, theta, r, angle_min, angle_increment)
        older = self._older(stamp)
        found = self._segments(pts, beam, np.array([x, y]), angle_increment, older, r)
        self._history.append((stamp, pts))
        self.points = pts
        self.moving_mask = np.zeros(len(pts), bool)
        for seg, span in found:
            if seg.moved:
                self.moving_mask[span] = True
        self._match(stamp, [seg for seg, _ in found], (x, y, theta), r, angle_min, angle_increment)
        return self.movers(stamp)

    def trail(self) -> np.ndarray:
        """The lane memory [k, 3]: (x, y, radius) of every cell a confirmed mover was seen in this
        episode. Movers here run along fixed lanes (and people along habitual ones): where one has
        been, one may come again, however long it has been out of sight."""
        if self._trail_array is None:  # asked for on every scan, changed only when a mover enters a cell
            c = self.cfg.trail_cell
            self._trail_array = np.array([((i + 0.5) * c, (j + 0.5) * c, r)
                                          for (i, j), r in self._trail.items()]).reshape(-1, 3)
        return self._trail_array

    def _remember(self, t: _Track) -> None:
        key = (int(math.floor(t.center[0] / self.cfg.trail_cell)), int(math.floor(t.center[1] / self.cfg.trail_cell)))
        if t.radius > self._trail.get(key, 0.0):
            self._trail[key] = t.radius
            self._trail_array = None

    def movers(self, stamp: float | None = None) -> list[Mover]:
        """Confirmed movers at ``stamp`` (a track not seen since is moved on at its velocity)."""
        c = self.cfg
        return [Mover(t.center.copy() if stamp is None else t.at(stamp), t.velocity.copy(), t.radius)
                for t in self.tracks
                if t.confirmed and float(np.hypot(*t.velocity)) >= c.min_speed]

    # ---- steps --------------------------------------------------------------------------------
    def _points(self, x, y, theta, r: np.ndarray, angle_min, angle_increment) -> tuple[np.ndarray, np.ndarray]:
        beam = np.nonzero(np.isfinite(r) & (r < self.cfg.sense_range))[0]
        if beam.size == 0:  # nothing within reach (open space): no trigonometry to do
            return np.zeros((0, 2)), beam
        ang = theta + angle_min + angle_increment * beam
        pts = np.stack([x + r[beam] * np.cos(ang), y + r[beam] * np.sin(ang)], axis=1)
        return pts, beam

    def _older(self, stamp: float) -> np.ndarray | None:
        """The newest scan at least ``lookback`` old (older ones are dropped)."""
        h = self._history
        while len(h) >= 2 and h[1][0] <= stamp - self.cfg.lookback + 1e-9:
            h.popleft()
        if h and h[0][0] <= stamp - self.cfg.lookback + 1e-9:
            return h[0][1]
        return None

    def _segments(self, pts: np.ndarray, beam: np.ndarray, robot: np.ndarray, inc: float,
                  older: np.ndarray | None, ranges: np.ndarray) -> list[tuple[_Segment, slice]]:
        c = self.cfg
        if len(pts) < c.min_points:
            return []
        step = np.linalg.norm(np.diff(pts, axis=0), axis=1)
        rng = np.linalg.norm(pts[1:] - robot, axis=1)
        # a dropped beam or two inside an object does not split it; a jump in range does
        breaks = (step > c.gap + 2.0 * rng * inc * np.diff(beam)) | (np.diff(beam) > 3)
        starts = np.concatenate([[0], np.nonzero(breaks)[0] + 1, [len(pts)]])
        moved_pts = _moved(pts, older, c.moved_dist) if older is not None else np.zeros(len(pts), bool)
        out = []
        for a, b in zip(starts[:-1], starts[1:]):
            if b - a < c.min_points:
                continue
            seg = pts[a:b]
            extent = float(np.linalg.norm(seg[-1] - seg[0]))
            if extent > c.max_extent or not self._foreground(ranges, int(beam[a]), int(beam[b - 1])):
                continue
            centroid = seg.mean(axis=0)
            u = centroid - robot
            u /= max(float(np.hypot(*u)), 1e-9)
            radius = max(extent / 2.0, 0.1)
            moved = older is not None and float(np.mean(moved_pts[a:b])) >= c.moved_fraction
            out.append((_Segment(centroid, u, radius, moved), slice(a, b)))
        return out

    def _foreground(self, ranges: np.ndarray, first: int, last: int) -> bool:
        """Whether the beams just outside the segment both see further: an object standing free.

        A piece of wall cut short by something in front of it, or by the edge of the view, is not
        one, and as the robot moves its visible part slides along the wall like a mover would."""
        k, jump = 3, self.cfg.foreground_jump
        if first < k or last >= len(ranges) - k:
            return False  # cut by the edge of the field of view
        left, right = ranges[first - k:first], ranges[last + 1:last + 1 + k]
        near_left = np.isfinite(left) & (left < ranges[first] + jump)
        near_right = np.isfinite(right) & (right < ranges[last] + jump)
        return not (near_left.any() or near_right.any())

    def _match(self, stamp: float, segments: list[_Segment], pose: tuple[float, float, float],
               ranges: np.ndarray, angle_min: float, angle_increment: float) -> None:
        c = self.cfg
        free = list(self.tracks)
        kept: list[_Track] = []
        for s in segments:
            best, best_d = None, c.gate
            for t in free:
                d = float(np.hypot(*(s.center - t.at(stamp))))
                if d < best_d:
                    best, best_d = t, d
            if best is None:
                kept.append(_Track(s.center, stamp, s.radius, moving_hits=int(s.moved),
                                   history=deque([(stamp, s.center)])))
                continue
            free.remove(best)
            best.radius = max(s.radius, best.radius)  # seen close up, only part of it shows
            center = s.center_for(best.radius)
            best.history.append((stamp, center))
            while best.history and best.history[0][0] < stamp - c.window - 1e-9:
                best.history.popleft()
            best.velocity = _fit_velocity(best.history)
            best.moving_hits = best.moving_hits + 1 if s.moved else 0
            # the motion test is unsure when a mover slides along its own outline: once confirmed,
            # a track stays a mover (its speed still decides whether it matters)
            best.confirmed = best.confirmed or best.moving_hits >= c.min_hits
            best.center, best.stamp = center, stamp
            if best.confirmed and float(np.hypot(*best.velocity)) >= c.min_speed:
                self._remember(best)
            kept.append(best)
        for t in free:  # not seen this scan
            limit = c.forget_mover if t.confirmed else c.forget
            if stamp - t.stamp <= limit and not self._seen_through(t, stamp, pose, ranges, angle_min,
                                                                   angle_increment):
                kept.append(t)
        self.tracks = kept

    def _seen_through(self, t: _Track, stamp: float, pose, ranges, angle_min, angle_increment) -> bool:
        """Whether the scan looks past where the track should be now (so it is not there)."""
        p = t.at(stamp)
        dx, dy = p[0] - pose[0], p[1] - pose[1]
        d = math.hypot(dx, dy)
        rel = wrap_angle(math.atan2(dy, dx) - pose[2])
        i = int(round((rel - angle_min) / angle_increment))
        if not 2 <= i < len(ranges) - 2 or d > self.cfg.sense_range:
            return False  # out of the field of view: keep predicting it
        near = ranges[i - 2:i + 3]
        return bool(np.all(~np.isfinite(near) | (near > d + t.radius + 0.2)))


_KEY = 1_000_003  # cell (i, j) -> i * _KEY + j: unique for maps under 10 km at 4 cm
_NEIGHBOURS = np.array([(dx, dy) for dx in (-1, 0, 1) for dy in (-1, 0, 1)], np.int64)


def _moved(pts: np.ndarray, older: np.ndarray, dist: float) -> np.ndarray:
    """Per point: no older point in its own or a neighbouring cell of a ``dist`` grid (so none
    within ``dist``, and none beyond 2 * ``dist`` is mistaken for near). A hash lookup, not an
    all-pairs distance."""
    if len(older) == 0:
        return np.ones(len(pts), bool)
    old = np.floor(older / dist).astype(np.int64)
    old_keys = np.sort(old[:, 0] * _KEY + old[:, 1])
    cell = np.floor(pts / dist).astype(np.int64)
    keys = ((cell[:, 0:1] + _NEIGHBOURS[:, 0]) * _KEY + (cell[:, 1:2] + _NEIGHBOURS[:, 1])).ravel()
    i = np.minimum(np.searchsorted(old_keys, keys), len(old_keys) - 1)
    return ~(old_keys[i] == keys).reshape(len(pts), 9).any(axis=1)


def _nearest_per_bearing(pts: np.ndarray, pose: tuple[float, float, float], reach: float,
                         bins: int = 90) -> np.ndarray:
    """Of the points within ``reach`` of the robot, the nearest one in each of ``bins`` bearings."""
    if len(pts) == 0:
        return pts
    dx, dy = pts[:, 0] - pose[0], pts[:, 1] - pose[1]
    d = np.hypot(dx, dy)
    keep = d < reach
    if not keep.any():
        return pts[:0]
    pts, d = pts[keep], d[keep]
    b = ((np.arctan2(dy[keep], dx[keep]) + math.pi) / (2 * math.pi) * bins).astype(int) % bins
    order = np.lexsort((d, b))
    first = np.ones(len(order), bool)
    first[1:] = b[order][1:] != b[order][:-1]
    return pts[order[first]]


def _ramp(start: float, target: np.ndarray, step: float, k: np.ndarray, n_commit: int) -> np.ndarray:
    """Velocity at steps k = 1..n [m, n]: from ``start`` toward ``target`` by at most ``step`` per
    step while k <= n_commit, then toward 0 the same way."""
    held = start + np.clip(target - start, -step * k, step * k)
    end = start + np.clip(target - start, -step * n_commit, step * n_commit)
    after = np.sign(end) * np.maximum(np.abs(end) - step * (k - n_commit), 0.0)
    return np.where(k <= n_commit, held, after)


def _fit_velocity(history: deque) -> np.ndarray:
    """Least-squares slope of the centres over time: steadier than a difference of two scans."""
    if len(history) < 3:
        return np.zeros(2)
    t = np.array([h[0] for h in history])
    p = np.array([h[1] for h in history])
    t = t - t.mean()
    den = float((t * t).sum())
    if den < 1e-9:
        return np.zeros(2)
    return (t[:, None] * (p - p.mean(axis=0))).sum(axis=0) / den


class MoverShield:
    def __init__(self, cfg: ShieldConfig = ShieldConfig()) -> None:
        self.cfg = cfg
        v = np.linspace(0.0, cfg.v_max, cfg.n_v)
        w = np.linspace(-cfg.w_max, cfg.w_max, cfg.n_w)
        self.lattice = np.stack(np.meshgrid(v, w, indexing="ij"), axis=-1).reshape(-1, 2)
        self.last_override = False

    def rollout(self, pose: tuple[float, float, float], vel: tuple[float, float],
                commands: np.ndarray, commit: float | None = None) -> np.ndarray:
        """Robot centres [m, n_steps, 2]: each command held for ``commit`` s, then a stop (at the
        acceleration limits) and a wait. Judging the wait too is what keeps the robot from creeping,
        one safe-looking step at a time, into a place where a mover's lane meets it."""
        c = self.cfg
        n = int(round(c.horizon / c.dt))
        n_commit = int(round((c.commit if commit is None else commit) / c.dt))
        k = np.arange(1, n + 1)[None, :].astype(np.float64)
        v = _ramp(vel[0], commands[:, 0:1], c.accel_v * c.dt, k, n_commit)
        w = _ramp(vel[1], commands[:, 1:2], c.accel_w * c.dt, k, n_commit)
        th = pose[2] + np.cumsum(w, axis=1) * c.dt
        out = np.empty((len(commands), n, 2))
        out[:, :, 0] = pose[0] + np.cumsum(v * np.cos(th), axis=1) * c.dt
        out[:, :, 1] = pose[1] + np.cumsum(v * np.sin(th), axis=1) * c.dt
        return out

    def time_to_contact(self, paths: np.ndarray, movers: list[Mover]) -> np.ndarray:
        """Per rollout, the first predicted time within reach of a mover (inf: none)."""
        c = self.cfg
        n = paths.shape[1]
        t = (np.arange(n) + 1) * c.dt
        ttc = np.full(paths.shape[0], math.inf)
        # hypotheses: goes on; and, unless told otherwise, turns back, or stops where it is (which
        # also keeps the robot from brushing past a mover that might turn, as at a route's corner)
        signs = (1.0, -1.0, 0.0) if c.reversal else (1.0,)
        for mv, sign in ((m, s) for m in movers for s in signs):
            traj = mv.center[None, :] + sign * mv.velocity[None, :] * t[:, None]  # [n, 2]
            d = np.linalg.norm(paths - traj[None], axis=2)  # [m, n]
            hit = d < c.robot_radius + mv.radius + c.margin + c.growth * t[None, :]
            if sign != 1.0:  # turning back or stopping is judged over a shorter look-ahead
                hit &= t[None, :] <= c.alt_horizon
            first = np.where(hit.any(axis=1), t[np.argmax(hit, axis=1)], math.inf)
            ttc = np.minimum(ttc, first)
        return ttc

    def static_ok(self, paths: np.ndarray, pose: tuple[float, float, float], static_pts: np.ndarray) -> np.ndarray:
        """Rollouts that keep ``static_clearance`` from the static returns over ``static_horizon``
        (or, when already closer, do not close in further). The returns are thinned to the nearest
        per 4 degrees around the robot: the disc cannot pass between two neighbours of those."""
        c = self.cfg
        near = _nearest_per_bearing(static_pts, pose, c.v_max * c.static_horizon + c.robot_radius + 0.3)
        if len(near) == 0:
            return np.ones(paths.shape[0], bool)
        now = float(np.min(np.hypot(near[:, 0] - pose[0], near[:, 1] - pose[1])))
        need = min(c.robot_radius + c.static_clearance, now - 0.01)
        k = max(1, int(round(c.static_horizon / c.dt)))
        p = paths[:, 1:k:2, :] if k > 2 else paths[:, :k, :]  # every other step: 10 cm apart at most
        d2 = ((p[:, :, None, :] - near[None, None, :, :]) ** 2).sum(-1).min(axis=(1, 2))
        return d2 >= need * need

    def parking_ok(self, paths: np.ndarray, pose: tuple[float, float, float], trail: np.ndarray,
                   goal: tuple[float, float] | None = None) -> np.ndarray:
        """Rollouts that do not come to rest within reach of a remembered mover lane (or, when the
        robot stands in one already, do not rest deeper in it). Resting at the goal is allowed."""
        if len(trail) == 0:
            return np.ones(paths.shape[0], bool)
        c = self.cfg

        def spare(p: np.ndarray) -> np.ndarray:  # [..., 2] -> distance to spare from the lanes
            d = np.linalg.norm(p[..., None, :] - trail[:, :2], axis=-1) - trail[:, 2]
            return d.min(axis=-1) - (c.robot_radius + c.margin)

        end = paths[:, -1, :]
        now = float(spare(np.array(pose[:2])))
        ok = spare(end) >= min(0.0, now - 0.01)
        if goal is not None:
            ok |= np.hypot(end[:, 0] - goal[0], end[:, 1] - goal[1]) <= 0.3
        return ok

    def filter(self, wanted: tuple[float, float], pose: tuple[float, float, float], vel: tuple[float, float],
               movers: list[Mover], static_pts: np.ndarray, trail: np.ndarray | None = None,
               goal: tuple[float, float] | None = None) -> tuple[float, float]:
        """The command to execute: ``wanted`` when its rollout stays clear of the movers (and does
        not stop in a remembered lane), else the lattice command nearest to it that does (or, if
        none does, the one that meets a mover last).

        Every command is rolled out twice: held for ``commit`` s, and for ``cross_commit`` s (long
        enough to get across a lane, rather than stop in it, from a standstill at its edge); a
        command is clear when either rollout is."""
        self.last_override = False
        c = self.cfg
        trail = np.zeros((0, 3)) if trail is None or not c.lanes else trail
        if not movers and len(trail) == 0:
            return wanted
        want = np.asarray([wanted], np.float64)
        if self._clear(want, pose, vel, movers, trail, goal, c.commit)[0] or (
                self._two_commits(trail) and self._clear(want, pose, vel, movers, trail, goal, c.cross_commit)[0]):
            return wanted
        self.last_override = True
        cand = np.concatenate([want, self.lattice])
        paths = self.rollout(pose, vel, cand)
        ttc = self.time_to_contact(paths, movers) if movers else np.full(len(cand), math.inf)
        ok = self.static_ok(paths, pose, static_pts)
        cost = ((cand[:, 0] - wanted[0]) / c.v_max) ** 2 + c.w_weight * ((cand[:, 1] - wanted[1]) / c.w_max) ** 2
        clear = np.isinf(ttc) & ok & self.parking_ok(paths, pose, trail, goal)
        if self._two_commits(trail):
            long = self.rollout(pose, vel, cand, c.cross_commit)
            clear |= self._clear(cand, pose, vel, movers, trail, goal, c.cross_commit, long) & \
                self.static_ok(long, pose, static_pts)
        if clear.any():
            i = int(np.argmin(np.where(clear, cost, math.inf)))
        else:  # nothing stays clear: meet the mover as late as possible (static-safe ones first)
            score = np.where(ok, np.where(np.isinf(ttc), 1e3, ttc), -1.0) - 1e-3 * cost
            i = int(np.argmax(score))
        return float(cand[i, 0]), float(cand[i, 1])

    def _two_commits(self, trail: np.ndarray) -> bool:
        return self.cfg.cross_commit > 0 and (len(trail) > 0 or not self.cfg.lanes)

    def _clear(self, cmds: np.ndarray, pose, vel, movers: list[Mover], trail: np.ndarray,
               goal, commit: float, paths: np.ndarray | None = None) -> np.ndarray:
        """Rollouts (held ``commit`` s) that meet no mover and do not rest in a lane."""
        paths = self.rollout(pose, vel, cmds, commit) if paths is None else paths
        ok = self.parking_ok(paths, pose, trail, goal)
        if movers:
            ok &= np.isinf(self.time_to_contact(paths, movers))
        return ok
