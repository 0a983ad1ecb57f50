"""Monte Carlo localisation on a known map (AMCL's approach), for global localisation.

Written here, on numpy and scipy's ``ndimage.distance_transform_edt``, because it is short (a
likelihood field, a motion model, systematic resampling) and has to run on the scans and grids the
rest of AGV Nav already has; ROS's AMCL would need ROS.

- **Likelihood field** (Thrun et al., *Probabilistic Robotics*, 6.4): each map cell holds the
  distance to the nearest occupied cell; a beam's end point at distance ``d`` scores
  ``z_hit * exp(-d^2 / 2 sigma^2) + z_rand / range_max``. Beams with no return (inf, NaN, beyond
  range) are skipped, as AMCL skips max-range readings. The log-likelihood of a scan is tempered
  (multiplied by ``temper``) because neighbouring beams are not independent: without it the weights
  collapse onto one particle after one scan.
- **Motion model**: the odometry's increment between updates, as rot1 / trans / rot2, each sampled
  with AMCL's four ``alpha`` noise terms (the "diff" model).
- **Resampling** only after the robot moved ``update_min_d`` or turned ``update_min_a`` (AMCL's
  defaults' idea: a robot standing still learns nothing new), and only when the effective sample
  size is under half the count; systematic (low-variance) resampling.
- **Particle count**: ``n_global`` spread uniformly over the free cells (global localisation), cut
  to ``n_track`` once the cloud has converged (a fixed-count stand-in for KLD sampling: two sizes).

:class:`GlobalLocalizer` runs the filter until its cloud converges, then hands the estimate to the
scan-to-map :class:`~services.mapper.core.Localizer` (the mapper's matcher against the fixed map),
which tracks to about 2 cm. A tracker whose matches fail, or whose scans reach through the map's walls
(``max_through``), for ``lost_after`` scans in a row goes back to a uniform search.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy import ndimage

from common.grid import OCCUPIED, GridMap
from services.mapper.core import Estimate, Localizer, wrap


@dataclass(frozen=True)
class AmclConfig:
    n_global: int = 20000             # particles of a uniform spread
    n_track: int = 600                # particles once converged
    candidates: int = 10              # a fresh spread scores this many uniform poses per particle on
                                      # the first scan and keeps the likely ones (sensor resetting)
    beams: int = 40                   # beams per update, evenly picked from the scan
    sigma_hit: float = 0.10           # m: the likelihood field's Gaussian
    z_hit: float = 0.95
    z_rand: float = 0.05
    range_max: float = 10.0           # m
    field_cap: float = 1.0            # m: distances beyond this score as this (far from any wall)
    temper: float = 0.1               # scan log-likelihood multiplier (correlated beams)
    min_updates: int = 30             # filter updates (moves of update_min_d / _a) before it may converge
    alpha: tuple[float, float, float, float] = (0.05, 0.02, 0.05, 0.02)  # AMCL odom_alpha1..4 (diff model)
    update_min_d: float = 0.05        # m moved before a filter update
    update_min_a: float = math.radians(3.0)  # rad turned before a filter update
    clearance: float = 0.2            # m: uniform particles only this far from walls (the robot fits)
    converged_xy: float = 0.10        # m: std of the cloud's position at convergence
    converged_theta: float = math.radians(4.0)
    lost_after: int = 20              # failed or inconsistent scans in a row before the tracker gives up
    through_margin: float = 0.3       # m: a return this much beyond the map's range went through a wall
    max_through: float = 0.15         # share of returns through walls that a right pose never shows
    alpha_slow: float = 0.001         # augmented MCL (AMCL's recovery_alpha_slow / _fast): random
    alpha_fast: float = 0.1           # particles join when the scans fit worse than they used to


class LikelihoodField:
    """Distance (m) from each cell to the nearest occupied cell, capped; log-score lookups."""

    def __init__(self, grid: GridMap, cfg: AmclConfig) -> None:
        occ = np.asarray(grid.data) == OCCUPIED
        self.grid = grid
        dist = ndimage.distance_transform_edt(~occ) * grid.resolution
        d = np.minimum(dist, cfg.field_cap)
        p = cfg.z_hit * np.exp(-0.5 * (d / cfg.sigma_hit) ** 2) + cfg.z_rand / cfg.range_max
        self.log_p = np.log(p).astype(np.float32)
        self.log_p_out = float(np.log(cfg.z_rand / cfg.range_max))  # an end point off the map
        self.dist = dist

    def score(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """log p of end points (any shape)."""
        r, c = self.grid.world_to_cell(x, y)
        h, w = self.log_p.shape
        inside = (r >= 0) & (r < h) & (c >= 0) & (c < w)
        out = np.full(np.shape(x), self.log_p_out, np.float32)
        out[inside] = self.log_p[r[inside], c[inside]]
        return out


def systematic_resample(weights: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """Indices of ``n`` draws by low-variance resampling (one random offset, even steps)."""
    cum = np.cumsum(weights)
    cum[-1] = 1.0
    u = (rng.random() + np.arange(n)) / n
    return np.searchsorted(cum, u)


@dataclass
class ParticleFilter:
    grid: GridMap
    cfg: AmclConfig = AmclConfig()
    seed: int = 0
    particles: np.ndarray = field(init=False)   # [n, 3] x, y, theta
    log_w: np.ndarray = field(init=False)

    def __post_init__(self) -> None:
        self.rng = np.random.default_rng(self.seed)
        self.field = LikelihoodField(self.grid, self.cfg)
        self._last_odom: tuple[float, float, float] | None = None
        self._moved = (0.0, 0.0)
        self.updates = 0
        self._w_slow: float | None = None
        self._w_fast: float | None = None
        self.spread_uniform()

    # ----------------------------------------------------------------- initial clouds

    def spread_uniform(self) -> None:
        """``n_global`` particles over the free cells at least ``clearance`` from any wall."""
        self._set(self._uniform(self.cfg.n_global))
        self._w_slow = self._w_fast = None
        self._fresh = True

    def _uniform(self, n: int) -> np.ndarray:
        rows, cols = np.nonzero(self.field.dist > self.cfg.clearance)
        if len(rows) == 0:
            raise ValueError("the map has no free cell away from its walls")
        pick = self.rng.integers(0, len(rows), n)
        x, y = self.grid.cell_to_world(rows[pick], cols[pick])
        res = self.grid.resolution
        x = x + self.rng.uniform(-res / 2, res / 2, n)
        y = y + self.rng.uniform(-res / 2, res / 2, n)
        return np.stack([x, y, self.rng.uniform(-math.pi, math.pi, n)], 1)

    def _set(self, particles: np.ndarray) -> None:
        self.particles = particles
        self.log_w = np.full(len(particles), -math.log(len(particles)))

    # ----------------------------------------------------------------- motion and sensing

    def _motion(self, odom: tuple[float, float, float]) -> None:
        """Move every particle by the odometry's increment since the last call, with the diff
        model's noise (Probabilistic Robotics, table 5.6)."""
        last = self._last_odom
        self._last_odom = odom
        if last is None:
            return
        dx, dy = odom[0] - last[0], odom[1] - last[1]
        trans = math.hypot(dx, dy)
        rot1 = wrap(math.atan2(dy, dx) - last[2]) if trans > 1e-4 else 0.0
        if abs(rot1) > math.pi / 2:  # driving backwards: keep rot1 small (as AMCL does)
            rot1, trans = wrap(rot1 - math.pi), -trans
        rot2 = wrap(odom[2] - last[2] - rot1)
        a1, a2, a3, a4 = self.cfg.alpha
        n = len(self.particles)
        r1, r2 = min(abs(rot1), abs(wrap(rot1 - math.pi))), min(abs(rot2), abs(wrap(rot2 - math.pi)))
        s_rot1 = math.sqrt(a1 * r1 ** 2 + a2 * trans ** 2)
        s_trans = math.sqrt(a3 * trans ** 2 + a4 * (r1 ** 2 + r2 ** 2))
        s_rot2 = math.sqrt(a1 * r2 ** 2 + a2 * trans ** 2)
        h1 = rot1 - self.rng.normal(0.0, s_rot1, n) if s_rot1 > 0 else np.full(n, rot1)
        t = trans - self.rng.normal(0.0, s_trans, n) if s_trans > 0 else np.full(n, trans)
        h2 = rot2 - self.rng.normal(0.0, s_rot2, n) if s_rot2 > 0 else np.full(n, rot2)
        p = self.particles
        p[:, 0] += t * np.cos(p[:, 2] + h1)
        p[:, 1] += t * np.sin(p[:, 2] + h1)
        p[:, 2] = np.remainder(p[:, 2] + h1 + h2 + math.pi, 2 * math.pi) - math.pi
        self._moved = (self._moved[0] + abs(trans), self._moved[1] + abs(rot1) + abs(rot2))

    def _scan_log_likelihood(self, ranges: np.ndarray, angles: np.ndarray, range_min: float) -> np.ndarray:
        ok = np.isfinite(ranges) & (ranges > range_min) & (ranges < self.cfg.range_max)
        idx = np.nonzero(ok)[0]
        if len(idx) == 0:
            return np.zeros(len(self.particles))
        idx = idx[np.linspace(0, len(idx) - 1, min(self.cfg.beams, len(idx))).astype(int)]
        r, a = ranges[idx], angles[idx]
        p = self.particles
        th = p[:, 2:3] + a[None, :]
        ex = p[:, 0:1] + r[None, :] * np.cos(th)
        ey = p[:, 1:2] + r[None, :] * np.sin(th)
        return self.field.score(ex, ey).sum(axis=1, dtype=np.float64)

    def update(self, odom: tuple[float, float, float], ranges: np.ndarray, angles: np.ndarray,
               range_min: float = 0.0) -> bool:
        """Predict with the odometry; weigh and resample once the robot has moved enough.
        True when the filter updated on this scan."""
        first = self._last_odom is None
        self._motion(odom)
        if not first and self._moved[0] < self.cfg.update_min_d and self._moved[1] < self.cfg.update_min_a:
            return False
        self._moved = (0.0, 0.0)
        if self._fresh:
            self._seed_from_scan(ranges, angles, range_min)
        ll = self.cfg.temper * self._scan_log_likelihood(
            np.asarray(ranges, np.float64), np.asarray(angles, np.float64), range_min)
        self.log_w = self.log_w + ll
        self.log_w -= np.logaddexp.reduce(self.log_w)
        self._track_fit(float(np.mean(ll)))
        self.updates += 1
        w = np.exp(self.log_w)
        n_eff = 1.0 / float(np.sum(w * w))
        n = len(self.particles)
        n_next = self.cfg.n_track if self.converged() else n
        if n_eff < 0.5 * n or n_next != n:
            idx = systematic_resample(w, n_next, self.rng)
            particles = self.particles[idx].copy()
            n_random = int(round(self.random_share() * n_next))
            if n_random:  # the fit got worse than usual: the cloud may be at a look-alike place
                particles[:n_random] = self._uniform(n_random)
            self._set(particles)
        return True

    def _seed_from_scan(self, ranges: np.ndarray, angles: np.ndarray, range_min: float) -> None:
        """Sensor resetting (Lenser & Veloso 2000): draw ``candidates`` times as many uniform poses,
        weigh them by the first scan, and keep ``n_global`` of them by resampling, so that the true
        pose's neighbourhood is not left to the luck of a sparse uniform draw."""
        self._fresh = False
        n = len(self.particles)
        chunks, lls = [], []
        for _ in range(self.cfg.candidates):
            self._set(self._uniform(n))
            chunks.append(self.particles)
            lls.append(self.cfg.temper * self._scan_log_likelihood(
                np.asarray(ranges, np.float64), np.asarray(angles, np.float64), range_min))
        cand, ll = np.concatenate(chunks), np.concatenate(lls)
        w = np.exp(ll - ll.max())
        idx = systematic_resample(w / w.sum(), n, self.rng)
        self._set(cand[idx].copy())

    def _track_fit(self, mean_ll: float) -> None:
        """Augmented MCL's short- and long-term averages of how well the scans fit (Probabilistic
        Robotics, table 8.3), in the log domain."""
        if self._w_slow is None:
            self._w_slow = self._w_fast = mean_ll
            return
        self._w_slow += self.cfg.alpha_slow * (mean_ll - self._w_slow)
        self._w_fast += self.cfg.alpha_fast * (mean_ll - self._w_fast)

    def random_share(self) -> float:
        if self._w_slow is None or self._w_fast is None:
            return 0.0
        return float(min(0.25, max(0.0, 1.0 - math.exp(self._w_fast - self._w_slow))))

    def expected_ranges(self, pose: tuple[float, float, float], angles: np.ndarray) -> np.ndarray:
        """The range each beam would have on the map from ``pose`` (inf past range_max): sphere
        tracing on the distance field (each step advances by the distance to the nearest wall, so a
        beam needs a few dozen steps, all beams at once)."""
        a = np.asarray(angles, np.float64) + pose[2]
        c, s_ = np.cos(a), np.sin(a)
        res = self.grid.resolution
        h, w = self.field.dist.shape
        t = np.zeros(len(a))
        hit = np.zeros(len(a), bool)
        for _ in range(64):
            live = ~hit & (t < self.cfg.range_max)
            if not live.any():
                break
            r, col = self.grid.world_to_cell(pose[0] + t * c, pose[1] + t * s_)
            inside = (r >= 0) & (r < h) & (col >= 0) & (col < w)
            d = np.full(len(a), np.inf)
            d[inside] = self.field.dist[r[inside], col[inside]]
            hit |= live & (d < 0.75 * res)
            # off the map the field is inf: such a beam stops at range_max (no return), never inf
            t = np.where(live & ~hit, np.minimum(t + np.maximum(d - 0.5 * res, 0.5 * res), self.cfg.range_max), t)
        return np.where(hit, t, np.inf)

    def through_walls(self, pose: tuple[float, float, float], ranges: np.ndarray, angles: np.ndarray,
                      range_min: float = 0.0) -> float:
        """The share of a scan's returns that reach further than the map allows from ``pose`` (by
        more than ``through_margin``): beams through walls, which no mover explains. A return short
        of the map's range is a thing in front of a wall (a mover, a pallet), not a wrong pose."""
        ranges = np.asarray(ranges, np.float64)
        ok = np.isfinite(ranges) & (ranges > range_min) & (ranges < self.cfg.range_max)
        idx = np.nonzero(ok)[0]
        if len(idx) == 0:
            return 0.0
        idx = idx[np.linspace(0, len(idx) - 1, min(self.cfg.beams, len(idx))).astype(int)]
        expect = self.expected_ranges(pose, np.asarray(angles, np.float64)[idx])
        return float(np.mean(ranges[idx] > expect + self.cfg.through_margin))

    # ----------------------------------------------------------------- the estimate

    def mean_and_cov(self) -> tuple[tuple[float, float, float], np.ndarray]:
        w = np.exp(self.log_w - self.log_w.max())
        w /= w.sum()
        p = self.particles
        x, y = float(w @ p[:, 0]), float(w @ p[:, 1])
        th = math.atan2(float(w @ np.sin(p[:, 2])), float(w @ np.cos(p[:, 2])))
        d = np.stack([p[:, 0] - x, p[:, 1] - y, np.remainder(p[:, 2] - th + math.pi, 2 * math.pi) - math.pi], 1)
        cov = (d * w[:, None]).T @ d
        return (x, y, th), cov

    def converged(self) -> bool:
        _, cov = self.mean_and_cov()
        return (math.sqrt(max(cov[0, 0], cov[1, 1])) < self.cfg.converged_xy
                and math.sqrt(cov[2, 2]) < self.cfg.converged_theta)


@dataclass
class GlobalLocalizer:
    """Where am I on this map, from nothing: the particle filter until its cloud converges, then
    the scan-to-map tracker (``Localizer``); back to the filter when tracking is lost. ``update``
    returns an Estimate (``matched`` False while searching, with the cloud's covariance)."""

    grid: GridMap
    cfg: AmclConfig = AmclConfig()
    seed: int = 0
    initial: tuple[float, float, float] | None = None  # known roughly: skip the global search

    def __post_init__(self) -> None:
        self.pf = ParticleFilter(self.grid, self.cfg, self.seed)
        self.tracker: Localizer | None = None
        self._fails = 0
        self.converged_at: float | None = None  # stamp of the first convergence
        self.losses = 0
        if self.initial is not None:
            self.tracker = Localizer(self.grid, self.initial)

    @property
    def searching(self) -> bool:
        return self.tracker is None

    def update(self, stamp: float, odom: tuple[float, float, float], ranges: np.ndarray,
               angles: np.ndarray, range_min: float = 0.0) -> Estimate:
        if self.tracker is not None:
            est = self.tracker.update(stamp, odom, ranges, angles, range_min)
            agrees = est.matched and self.pf.through_walls((est.x, est.y, est.theta), ranges, angles,
                                                           range_min) <= self.cfg.max_through
            self._fails = 0 if agrees else self._fails + 1
            if self._fails < self.cfg.lost_after:
                return est
            self.losses += 1  # lost: the estimate may be a look-alike place, so search the whole map again
            self.tracker = None
            self.pf.spread_uniform()
            self.pf._last_odom = None
            self.pf.updates = 0
        self.pf.update(odom, ranges, angles, range_min)
        pose, cov = self.pf.mean_and_cov()
        if self.pf.updates >= self.cfg.min_updates and self.pf.converged():
            if self.converged_at is None:
                self.converged_at = stamp
            # the tracker takes over from the cloud's mean: its first odometry is this one
            self.tracker = Localizer(self.grid, pose)
            self._fails = 0
            est = self.tracker.update(stamp, odom, ranges, angles, range_min)
            return est
        return Estimate(stamp, pose[0], pose[1], pose[2], cov, False, 0.0)

