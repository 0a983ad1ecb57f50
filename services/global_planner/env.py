"""The planning environment: exploration points on a cost map (PAPER.md, "Global planning: SAC").

Pure numpy and vectorised over N episodes on one map, so training needs no simulator.

State (all normalised to about [-1, 1]):
- the target relative to the current point (dx, dy, distance), optionally the absolute point and
  target in the map's extent (``absolute_position``: off by default, so the policy is translation
  invariant and plans on maps it was not trained on);
- ``n_rays`` distances from the point to the nearest blocked cell (C[s] != 1) along fixed directions;
- for the same directions, the progress toward the target (along the grid's shortest-path distance
  to it) that a step of up to ``max_step`` in that direction would make: local geometry of the
  cost-to-go, from the same cost map; with it the policy knows which way around a wall leads to the
  target, which the rays alone cannot tell;
- the remaining shortest-path distance.

``state="paper"`` (the ``sac-paper`` planner) replaces all of the above by the paper's state (PAPER.md,
"Global planning: SAC": "the current exploration point (and the target)") plus what it sees of the
map around the point, with nothing derived from the distance field:
- the target relative to the point (dx, dy, distance), as above;
- the point and the target in the map's extent, (p - centre) / half-size, in [-1, 1];
- a ``patch_cells`` x ``patch_cells`` occupancy patch centred on the point: each value is the share
  of blocked cells of the inflated cost map in a ``patch_res`` square (outside the map = blocked).
The reward and the A* guide of training still use the shortest-path field (eq. (4)'s r_opt and the
paper's "A* integrated in training"): that is how the policy is taught, not what it observes.

Action [dx, dy] in [-1, 1]^2, times ``max_step`` (its norm clipped to ``max_step``).

Reward, eq. (4): ``r_target`` when the point reaches the target (the target is within ``max_step``
of it and in line of sight); ``r_obstacle`` when the new point is not in free space (C[s] != 1) or
the segment to it crosses a blocked cell; else a_opt*r_opt + a_rat*r_rat + a_euq*r_euq with
a_opt + a_rat + a_euq = 1 and (our reading of the undefined terms, PAPER.md):
- r_opt = progress along the shortest-path distance / max_step, in [-1, 1] (dead ends pay nothing);
- r_rat = min(clearance of the new point beyond the inflation radius / ``clearance_ref``, 1) - 1,
  in [-1, 0]: a rational step keeps clear of obstacles;
- r_euq = -|step length - previous step length| / max_step, in [-1, 0]: even step lengths.
r_rat and r_euq are penalties (at most 0) so that no policy can collect reward without progress
(with bonuses, standing still between obstacles paid more than reaching the target).
Failure also when ``max_points`` points are used (truncation: the learner still bootstraps).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from common.grid import CostMap

STATES = ("field", "paper")


@dataclass(frozen=True)
class PlanEnvConfig:
    max_step: float = 0.5        # metres per exploration point
    max_points: int = 80         # more points = failure
    n_rays: int = 16
    ray_range: float = 2.0
    rel_scale: float = 4.0       # metres that map to 1 in the relative-target features
    dist_scale: float = 16.0     # metres that map to 1 in the distance features
    clearance_ref: float = 0.3
    r_target: float = 5.0
    r_obstacle: float = -5.0
    a_opt: float = 0.8           # eq. (4) weights, summing to 1
    a_rat: float = 0.1
    a_euq: float = 0.1
    absolute_position: bool = False
    origin_start_prob: float = 0.5  # training: start at the map's start point this often, else random
    state: str = "field"         # "field": rays + distance-field features; "paper": point, target, patch
    patch_cells: int = 15        # state="paper": the patch is patch_cells x patch_cells values ...
    patch_res: float = 0.2       # ... of patch_res metres each (15 x 0.2 = 3 m: six steps across)

    def __post_init__(self) -> None:
        if abs(self.a_opt + self.a_rat + self.a_euq - 1.0) > 1e-6:
            raise ValueError("eq. (4) weights a_opt + a_rat + a_euq must sum to 1")
        if self.state not in STATES:
            raise ValueError(f"state must be one of {', '.join(STATES)}, got {self.state!r}")
        if self.patch_cells < 1 or self.patch_res <= 0:
            raise ValueError("patch_cells must be >= 1 and patch_res > 0")

    @property
    def obs_dim(self) -> int:
        if self.state == "paper":
            return 7 + self.patch_cells ** 2
        return 4 + 2 * self.n_rays + (4 if self.absolute_position else 0)


def directions(n: int) -> np.ndarray:
    ang = 2.0 * math.pi * np.arange(n) / n
    return np.stack([np.cos(ang), np.sin(ang)], axis=1)


def ray_table(cm: CostMap, n_rays: int, ray_range: float) -> np.ndarray:
    """Distance [H, W, n_rays] from each cell centre to the first blocked cell along each direction.

    Marches in steps of one cell size; outside the map counts as blocked.
    """
    h, w = cm.blocked.shape
    res = cm.resolution
    n_samples = int(math.ceil(ray_range / res))
    pad = n_samples + 1
    blocked = np.pad(cm.blocked, pad, constant_values=True)
    out = np.full((h, w, n_rays), ray_range, np.float32)
    for k, (ux, uy) in enumerate(directions(n_rays)):
        alive = ~cm.blocked
        dist = np.where(cm.blocked, 0.0, ray_range).astype(np.float32)
        for j in range(1, n_samples + 1):
            s = j * res
            dr = int(math.floor(0.5 + s * uy / res))  # cell offset of the sample from a cell centre
            dc = int(math.floor(0.5 + s * ux / res))
            hit = alive & blocked[pad + dr:pad + dr + h, pad + dc:pad + dc + w]
            dist[hit] = (j - 1) * res
            alive &= ~hit
        out[..., k] = dist
    return out


class PlanningMap:
    """A cost map plus what the env needs from it (rays), computed once per map."""

    def __init__(self, cm: CostMap, cfg: PlanEnvConfig = PlanEnvConfig()) -> None:
        self.cm = cm
        self.cfg = cfg
        self.dirs = directions(cfg.n_rays)
        if cfg.state == "paper":
            self._patch_table()
        else:
            self.rays = ray_table(cm, cfg.n_rays, cfg.ray_range)
        xmin, ymin, xmax, ymax = cm.grid.bounds
        self.centre = np.array([(xmin + xmax) / 2, (ymin + ymax) / 2])
        self.half = np.array([(xmax - xmin) / 2, (ymax - ymin) / 2])
        self._free = ~cm.blocked
        self._inv_res = 1.0 / cm.resolution

    def cells(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(row, col) of points, clipped into the grid (callers check freedom separately)."""
        return self._cells(p)[:2]

    def _cells(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(row, col) clipped into the grid, and whether the point is in free space. Written out
        (no np.clip) because planning calls it a few times per exploration point."""
        g = self.cm.grid
        col = np.floor((p[..., 0] - g.origin[0]) * self._inv_res).astype(np.intp)
        row = np.floor((p[..., 1] - g.origin[1]) * self._inv_res).astype(np.intp)
        h, w = self.cm.blocked.shape
        inside = (row >= 0) & (row < h) & (col >= 0) & (col < w)
        row = np.minimum(np.maximum(row, 0), h - 1)
        col = np.minimum(np.maximum(col, 0), w - 1)
        return row, col, inside & self._free[row, col]

    def field_at(self, fields: np.ndarray, idx: np.ndarray, p: np.ndarray) -> np.ndarray:
        """fields[idx[i]] at points p[i, ...] (inf outside free space)."""
        r, c, free = self._cells(p)
        v = fields[idx.reshape(idx.shape + (1,) * (p.ndim - 2)), r, c]
        return np.where(free, v, np.inf)

    def _patch_table(self) -> None:
        """A summed-area table of the blocked cells, padded with blocked cells beyond the map, so a
        patch value is four lookups whatever its size."""
        cfg, res = self.cfg, self.cm.resolution
        self._patch_k = max(1, int(round(cfg.patch_res / res)))  # fine cells per patch cell side
        half = (cfg.patch_cells - 1) / 2.0
        off = (np.arange(cfg.patch_cells) - half) * cfg.patch_res
        ox, oy = np.meshgrid(off, off)  # row-major: row = y offset (lowest first), col = x offset
        self._patch_off = np.stack([ox.ravel(), oy.ravel()], axis=1)  # [M, 2] patch cell centres
        self._pad = int(math.ceil((half + 1) * cfg.patch_res / res)) + self._patch_k + 1
        b = np.pad(self.cm.blocked.astype(np.float64), self._pad, constant_values=1.0)
        sat = np.zeros((b.shape[0] + 1, b.shape[1] + 1))
        sat[1:, 1:] = b.cumsum(0).cumsum(1)
        self._sat = sat

    def patch(self, p: np.ndarray) -> np.ndarray:
        """[N, patch_cells**2]: share of blocked (inflated) cells in each patch cell around p."""
        g, k = self.cm.grid, self._patch_k
        lo = p[:, None, :] + self._patch_off[None] - 0.5 * k * self.cm.resolution  # lower-left corners
        c0 = np.floor((lo[..., 0] - g.origin[0]) * self._inv_res + 0.5).astype(np.intp) + self._pad
        r0 = np.floor((lo[..., 1] - g.origin[1]) * self._inv_res + 0.5).astype(np.intp) + self._pad
        hmax, wmax = self._sat.shape[0] - 1 - k, self._sat.shape[1] - 1 - k
        c0 = np.minimum(np.maximum(c0, 0), wmax)  # far outside the map: the padding's corner (blocked)
        r0 = np.minimum(np.maximum(r0, 0), hmax)
        s = self._sat
        tot = s[r0 + k, c0 + k] - s[r0, c0 + k] - s[r0 + k, c0] + s[r0, c0]
        return tot / (k * k)

    def observe(self, p: np.ndarray, g: np.ndarray, fields: np.ndarray) -> np.ndarray:
        """Observations [N, obs_dim] for points p [N, 2], targets g [N, 2] and their fields [N, H, W]
        (state "paper" ignores the fields).

        Written for speed (planning calls it once per exploration point): one cell lookup for p,
        no np.clip, one output array filled in place.
        """
        cfg = self.cfg
        if cfg.state == "paper":
            return self._observe_paper(p, g)
        n, k = len(p), cfg.n_rays
        idx = np.arange(n)
        rel = g - p
        dist = np.sqrt(rel[:, 0] ** 2 + rel[:, 1] ** 2)
        r, c, free = self._cells(p)
        rays = self.rays[r, c]  # [N, K]
        d_here = np.where(free, fields[idx, r, c], np.inf)
        # progress toward the target of a step along each direction, up to an obstacle or max_step
        reach = np.minimum(np.maximum(rays - self.cm.resolution, 0.0), cfg.max_step)
        probes = p[:, None, :] + reach[..., None] * self.dirs[None]
        d_probe = self.field_at(fields, idx, probes)
        with np.errstate(invalid="ignore"):  # inf - inf: both blocked, counted as -1 below
            prog = np.minimum(np.maximum((d_here[:, None] - d_probe) / cfg.max_step, -1.0), 1.0)
        out = np.empty((n, cfg.obs_dim), np.float32)
        out[:, 0:2] = np.minimum(np.maximum(rel / cfg.rel_scale, -1.0), 1.0)
        out[:, 2] = np.minimum(dist / cfg.dist_scale, 1.0)
        out[:, 3] = np.minimum(np.where(np.isfinite(d_here), d_here, cfg.dist_scale) / cfg.dist_scale, 1.0)
        out[:, 4:4 + k] = rays / cfg.ray_range
        out[:, 4 + k:4 + 2 * k] = np.where(np.isnan(prog), -1.0, prog)
        if cfg.absolute_position:
            out[:, 4 + 2 * k:6 + 2 * k] = (p - self.centre) / self.half
            out[:, 6 + 2 * k:8 + 2 * k] = (g - self.centre) / self.half
        return out

    def _observe_paper(self, p: np.ndarray, g: np.ndarray) -> np.ndarray:
        """The paper's state: point and target (relative and absolute) and the occupancy patch."""
        cfg = self.cfg
        rel = g - p
        dist = np.sqrt(rel[:, 0] ** 2 + rel[:, 1] ** 2)
        out = np.empty((len(p), cfg.obs_dim), np.float32)
        out[:, 0:2] = np.minimum(np.maximum(rel / cfg.rel_scale, -1.0), 1.0)
        out[:, 2] = np.minimum(dist / cfg.dist_scale, 1.0)
        out[:, 3:5] = np.minimum(np.maximum((p - self.centre) / self.half, -1.0), 1.0)
        out[:, 5:7] = np.minimum(np.maximum((g - self.centre) / self.half, -1.0), 1.0)
        out[:, 7:] = self.patch(p)
        return out

    def displacement(self, a: np.ndarray) -> np.ndarray:
        """Normalised action [-1, 1]^2 -> metres, norm clipped to max_step."""
        d = np.asarray(a, np.float64) * self.cfg.max_step
        norm = np.linalg.norm(d, axis=-1, keepdims=True)
        return d * np.minimum(1.0, self.cfg.max_step / np.maximum(norm, 1e-9))

    def reaches(self, q: np.ndarray, g: np.ndarray) -> np.ndarray:
        """The target is within one step of q and in line of sight."""
        near = np.linalg.norm(g - q, axis=1) <= self.cfg.max_step + 1e-9
        out = np.zeros(len(q), bool)
        if near.any():
            out[near] = self.cm.line_of_sight_many(q[near], g[near])
        return out

    def reward(self, p: np.ndarray, q: np.ndarray, g: np.ndarray, d_p: np.ndarray, d_q: np.ndarray,
               prev_len: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Eq. (4) for steps p -> q: (reward, collided, reached)."""
        cfg = self.cfg
        ok = self.cm.line_of_sight_many(p, q) & np.isfinite(d_q)
        reached = ok & self.reaches(q, g)
        step_len = np.linalg.norm(q - p, axis=1)
        r_opt = np.clip((d_p - np.where(ok, d_q, d_p)) / cfg.max_step, -1.0, 1.0)
        clear = self.cm.clearance_at(q[:, 0], q[:, 1]) - self.cm.inflation_radius
        r_rat = np.clip(clear / cfg.clearance_ref, 0.0, 1.0) - 1.0
        r_euq = np.where(prev_len > 0, -np.minimum(np.abs(step_len - prev_len) / cfg.max_step, 1.0), 0.0)
        rew = cfg.a_opt * r_opt + cfg.a_rat * r_rat + cfg.a_euq * r_euq
        rew = np.where(reached, cfg.r_target, np.where(ok, rew, cfg.r_obstacle))
        return rew.astype(np.float32), ~ok, reached

    def guide(self, p: np.ndarray, fields: np.ndarray, max_cells: int | None = None) -> np.ndarray:
        """A*-guided actions [N, 2] (normalised): a step along an optimal grid path to the target.

        The path is the steepest descent of the shortest-path distance field (the same optimal
        8-connected path A* finds); the step goes to the furthest path cell within max_step that is
        in line of sight.
        """
        cfg = self.cfg
        n = len(p)
        h, w = self.cm.blocked.shape
        res = self.cm.resolution
        max_cells = max_cells or int(math.ceil(cfg.max_step / res)) + 1
        r, c = self.cells(p)
        idx = np.arange(n)
        moves = np.array([(0, 1), (1, 0), (1, 1), (1, -1), (0, -1), (-1, 0), (-1, -1), (-1, 1)])
        path = np.zeros((n, max_cells, 2))
        for k in range(max_cells):
            rr = r[:, None] + moves[None, :, 0]
            cc = c[:, None] + moves[None, :, 1]
            inb = (rr >= 0) & (rr < h) & (cc >= 0) & (cc < w)
            vals = np.where(inb, fields[idx[:, None], np.clip(rr, 0, h - 1), np.clip(cc, 0, w - 1)], np.inf)
            best = vals.argmin(axis=1)
            better = vals[idx, best] < fields[idx, r, c]
            r = np.where(better, rr[idx, best], r)
            c = np.where(better, cc[idx, best], c)
            x, y = self.cm.grid.cell_to_world(r, c)
            path[:, k] = np.stack([x, y], axis=1)
        # candidate actions exactly as step() will apply them (float32, clipped), then the furthest
        # one whose segment is collision-free; none -> stay (a zero step never collides)
        acts = np.clip((path - p[:, None]) / cfg.max_step, -1.0, 1.0).astype(np.float32)
        q = p[:, None] + self.displacement(acts)
        ok = np.linalg.norm(path - p[:, None], axis=2) <= cfg.max_step + 1e-9
        ok[ok] = self.cm.line_of_sight_many(np.repeat(p[:, None], max_cells, 1)[ok], q[ok])
        k_best = max_cells - 1 - np.argmax(ok[:, ::-1], axis=1)
        out = acts[idx, k_best]
        out[~ok.any(axis=1)] = 0.0
        return out


class VecPlanEnv:
    """N planning episodes on one map, reset automatically when they end."""

    def __init__(self, pmap: PlanningMap, n_envs: int, start: tuple[float, float], seed: int = 0) -> None:
        self.pmap = pmap
        self.cfg = pmap.cfg
        self.n = int(n_envs)
        self.rng = np.random.default_rng(seed)
        cm = pmap.cm
        self.start = np.asarray(start, np.float64)
        reach = cm.reachable(self.start)
        if not reach.any():
            raise ValueError(f"start {tuple(start)} is not in free space")
        rows, cols = np.nonzero(reach)
        x, y = cm.grid.cell_to_world(rows, cols)
        self.free_cells = np.stack([rows, cols], axis=1)
        self.free_xy = np.stack([x, y], axis=1)
        h, w = cm.blocked.shape
        self.fields = np.zeros((self.n, h, w), np.float32)
        self.p = np.zeros((self.n, 2))
        self.g = np.zeros((self.n, 2))
        self.prev_len = np.zeros(self.n)
        self.n_points = np.zeros(self.n, np.int64)
        self.ret = np.zeros(self.n)

    def _reset_one(self, i: int) -> None:
        cm = self.pmap.cm
        while True:
            gi = self.rng.integers(len(self.free_xy))
            g = self.free_xy[gi] + self.rng.uniform(-0.5, 0.5, 2) * cm.resolution
            if self.rng.random() < self.cfg.origin_start_prob:
                s = self.start
            else:
                s = self.free_xy[self.rng.integers(len(self.free_xy))]
            if np.linalg.norm(g - s) > self.cfg.max_step and cm.is_free(g[0], g[1]):
                break
        self.fields[i] = cm.distance_field(goal_cell=tuple(self.free_cells[gi]))
        self.p[i], self.g[i] = s, g
        self.prev_len[i] = 0.0
        self.n_points[i] = 0
        self.ret[i] = 0.0

    def reset(self) -> np.ndarray:
        for i in range(self.n):
            self._reset_one(i)
        return self.observe()

    def observe(self) -> np.ndarray:
        return self.pmap.observe(self.p, self.g, self.fields)

    def guide(self) -> np.ndarray:
        return self.pmap.guide(self.p, self.fields)

    def step(self, a: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict]:
        """(next_obs, reward, terminated, truncated, obs_after_reset, info) for actions [N, 2]."""
        pm, idx = self.pmap, np.arange(self.n)
        q = self.p + pm.displacement(a)
        d_p = pm.field_at(self.fields, idx, self.p)
        d_q = pm.field_at(self.fields, idx, q)
        rew, collided, reached = pm.reward(self.p, q, self.g, d_p, d_q, self.prev_len)
        self.prev_len = np.linalg.norm(q - self.p, axis=1)
        self.p = np.where(collided[:, None], self.p, q)
        self.n_points += 1
        self.ret += rew
        terminated = collided | reached
        truncated = ~terminated & (self.n_points >= self.cfg.max_points)
        next_obs = self.observe()
        done = terminated | truncated
        info = {"reached": reached.copy(), "collided": collided.copy(), "done": done.copy(),
                "returns": self.ret[done].copy(), "lengths": self.n_points[done].copy()}
        for i in np.nonzero(done)[0]:
            self._reset_one(int(i))
        obs = self.observe() if done.any() else next_obs
        return next_obs, rew, terminated, truncated, obs, info
