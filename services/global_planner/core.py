"""Global planning core: pure logic, no zenoh (DESIGN.md section 1).

- :class:`PlanningContext` is a map ready for planning: the inflated cost map, the rays the learned
  policies see, and a cache of distance fields.
- Planners share one interface, ``plan(ctx, start, goal) -> PlanResult``, and are chosen by name
  from :data:`REGISTRY` (as Nav2 picks planner plugins); :data:`PLANNERS` is its list of names.
  Each entry says what runs at run time (``PlannerSpec.runs``; the model card repeats it):
  ``sac`` (the SAC policy with the post-processing below), ``sac-policy`` (the same weights, the
  policy's own points), ``descent`` (no network: greedy on the distance field, the same
  post-processing as ``sac``), ``sac-paper`` (SAC with the paper's state, no distance field; the
  same post-processing), ``astar``, and the ``ddpg`` / ``dqn`` baselines (as ``sac``).
- The post-processing of a policy planner (each step a :class:`PlannerConfig` switch): a goal in
  line of sight of the start is joined straight (``skip``); otherwise the policy is rolled out from
  the start, one exploration point per step, a colliding step retried shorter (``shorten``), a
  rollout ended once the goal is in line of sight (``connect_visible``) or given up when it stalls;
  first one deterministic rollout, then ``tries - 1`` sampled ones; the points go through a
  shortcut pass (``shortcut``) and a check that every segment is collision-free on the inflated
  map. If no valid path comes, it falls back to A* (``fallback``: status "fallback"). An
  unreachable goal gives "no_path" at once.
- Every result says which stage produced the path (:data:`STAGES`, ``PlanResult.stage``).
- :class:`GlobalPlannerCore` is what a node (or the stack, in process) holds: the latest map, the
  obstacles reported by replan requests (each kept ``obstacle_ttl`` seconds), and the planner.
"""

from __future__ import annotations

import math
import sys
import time
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Protocol

import numpy as np

from common.geometry import polyline_length
from common.grid import CostMap, GridMap
from common.messages import PLAN_STAGES, OccupancyGrid
from services.global_planner.astar import astar_path, shortcut
from services.global_planner.env import PlanEnvConfig, PlanningMap


@dataclass(frozen=True)
class PlannerConfig:
    robot_radius: float = 0.2      # DESIGN.md section 4
    # inflation = robot radius + margin. 0.15 keeps plans 0.35 m from walls (centre to surface),
    # clear of the controller's safety stop (0.25 m) and collision-risk count (0.3 m): with 0.05 a
    # path along a wall made the follower report "blocked" over and over
    margin: float = 0.15
    tries: int = 5                 # K rollouts of a learned policy before the A* fallback
    stall_steps: int = 10          # a rollout that has not come closer (shortest-path distance) in
                                   # this many points is given up early: it would only time out
    connect_visible: bool = True   # end a rollout as soon as the goal is in line of sight (the
                                   # post-pass would drop the points in between anyway)
    shorten: tuple[float, ...] = (0.5, 0.25)  # a step that would collide is retried at these
                                   # fractions of its length (same direction) before the rollout fails
    fallback: bool = True          # False: report "no_path" when the policy fails (evaluation)
    start_tolerance: float = 0.8   # a start inside the inflation (a replan next to an obstacle) is
                                   # moved to the nearest free cell
    goal_tolerance: float = 0.25   # so is a goal, by at most this much (Nav2's tolerance)
    obstacle_radius: float = 0.15  # replan: each reported point blocks a disc this big ...
    obstacle_ttl: float = 10.0     # ... for this many seconds
    unknown_is_obstacle: bool = True
    skip: bool = True              # a goal in line of sight of the start is joined straight, no policy
    shortcut: bool = True          # the post-pass: drop rollout points already in line of sight


def policy_alone(cfg: PlannerConfig) -> PlannerConfig:
    """The policy's own points (``sac-policy``, the "policy alone" rows): no line-of-sight skip, one
    deterministic rollout that ends when the env's episode would (the target within one step and
    in line of sight), no shorter retries, no stall cut-off, no shortcut pass, no fallback. What is
    left is the segment check (an invalid plan is a failure) and the endpoints' move into free space."""
    return replace(cfg, skip=False, tries=1, shorten=(), connect_visible=False, stall_steps=0, shortcut=False,
                   fallback=False)


# which stage produced a path (common.messages.PLAN_STAGES; "" = none ran, e.g. a start outside the map):
# "policy"   a rollout of the policy (or of descent), the first, deterministic one, at full steps;
# "skip"     the start sees the goal: the straight segment, the policy not asked;
# "retry"    a sampled rollout after the deterministic one failed, or any rollout that needed a
#            shortened step;
# "fallback" the A* path after the rollouts failed;
# "astar"    the astar planner's own path.
# A "no_path" result carries the last stage that ran (e.g. "policy" for sac-policy's one rollout).
STAGES = tuple(s for s in PLAN_STAGES if s)


@dataclass(frozen=True, eq=False)
class PlanResult:
    status: str                    # "ok", "fallback", "no_path"
    planner: str
    points: np.ndarray             # [n, 2] world points from the start to the goal (empty if no_path)
    length: float                  # metres along the points (inf if no_path)
    plan_ms: float
    detail: str = ""
    stage: str = ""                # STAGES: which stage produced the points (see above)

    def to_json(self) -> dict:
        return {"status": self.status, "planner": self.planner, "stage": self.stage,
                "points": [[round(float(x), 4), round(float(y), 4)] for x, y in self.points],
                "length": round(self.length, 4) if math.isfinite(self.length) else None,
                "plan_ms": round(self.plan_ms, 3), "detail": self.detail}


class PlanningContext:
    """A cost map with the per-map data the planners need, computed lazily and kept."""

    def __init__(self, cm: CostMap, env_cfg: PlanEnvConfig = PlanEnvConfig(), n_fields: int = 8) -> None:
        self.cm = cm
        self.env_cfg = env_cfg
        self._pmaps: dict[PlanEnvConfig, PlanningMap] = {}
        self._fields: OrderedDict[tuple[int, int], np.ndarray] = OrderedDict()
        self._n_fields = n_fields

    @classmethod
    def from_grid(cls, grid: GridMap | OccupancyGrid, cfg: PlannerConfig = PlannerConfig()) -> PlanningContext:
        g = GridMap.from_message(grid) if isinstance(grid, OccupancyGrid) else grid
        return cls(CostMap(g, cfg.robot_radius, cfg.margin, cfg.unknown_is_obstacle))

    def pmap(self, env_cfg: PlanEnvConfig) -> PlanningMap:
        if env_cfg not in self._pmaps:
            self._pmaps[env_cfg] = PlanningMap(self.cm, env_cfg)
        return self._pmaps[env_cfg]

    def field(self, goal_cell: tuple[int, int]) -> np.ndarray:
        """Shortest-path distance to a goal cell (an LRU of the last few goals)."""
        f = self._fields.get(goal_cell)
        if f is None:
            f = self.cm.distance_field(goal_cell=goal_cell)
            self._fields[goal_cell] = f
            while len(self._fields) > self._n_fields:
                self._fields.popitem(last=False)
        else:
            self._fields.move_to_end(goal_cell)
        return f

    def cell(self, xy) -> tuple[int, int]:
        r, c = self.cm.grid.world_to_cell(xy[0], xy[1])
        return int(r), int(c)

    def nearest_free(self, xy, tolerance: float) -> np.ndarray | None:
        """xy itself when free, else the nearest free cell centre within tolerance, else None."""
        xy = np.asarray(xy, np.float64)
        if self.cm.is_free(xy[0], xy[1]):
            return xy
        g = self.cm.grid
        k = int(math.ceil(tolerance / g.resolution))
        r0, c0 = self.cell(xy)
        rr, cc = np.mgrid[r0 - k:r0 + k + 1, c0 - k:c0 + k + 1]
        ok = g.in_bounds(rr, cc)
        rr, cc = rr[ok], cc[ok]
        free = ~self.cm.blocked[rr, cc]
        if not free.any():
            return None
        x, y = g.cell_to_world(rr[free], cc[free])
        d = np.hypot(x - xy[0], y - xy[1])
        i = int(np.argmin(d))
        return np.array([x[i], y[i]]) if d[i] <= tolerance else None


class Planner(Protocol):
    name: str

    def plan(self, ctx: PlanningContext, start, goal) -> PlanResult: ...


def _endpoints(ctx: PlanningContext, start, goal, cfg: PlannerConfig) -> tuple[np.ndarray, np.ndarray, str] | str:
    """(start, goal) moved into free space, or the reason there is no path."""
    s = ctx.nearest_free(start, cfg.start_tolerance)
    if s is None:
        return "start is not in free space"
    g = ctx.nearest_free(goal, cfg.goal_tolerance)
    if g is None:
        return "goal is not in free space"
    f = ctx.field(ctx.cell(g))
    if not np.isfinite(f[ctx.cell(s)]):
        return "goal is not reachable from the start"
    detail = []
    if not np.allclose(s, start):
        detail.append(f"start moved {np.hypot(*(s - np.asarray(start))):.2f} m into free space")
    if not np.allclose(g, goal):
        detail.append(f"goal moved {np.hypot(*(g - np.asarray(goal))):.2f} m into free space")
    return s, g, "; ".join(detail)


def _no_path(name: str, t0: float, detail: str, stage: str = "") -> PlanResult:
    return PlanResult("no_path", name, np.zeros((0, 2), np.float32), math.inf, (time.perf_counter() - t0) * 1e3,
                      detail, stage)


def _finish(name: str, status: str, pts: np.ndarray, start, t0: float, detail: str, stage: str) -> PlanResult:
    pts = np.asarray(pts, np.float64)
    if not np.allclose(pts[0], start):  # the robot's own position first, even when it was moved
        pts = np.vstack([np.asarray(start, np.float64)[None], pts])
    return PlanResult(status, name, pts.astype(np.float32), polyline_length(pts), (time.perf_counter() - t0) * 1e3,
                      detail, stage)


def segments_valid(ctx: PlanningContext, pts: np.ndarray) -> bool:
    """Every segment collision-free on the inflated map."""
    return bool(len(pts) >= 2 and ctx.cm.line_of_sight_many(pts[:-1], pts[1:]).all())


@dataclass
class AStarPlanner:
    cfg: PlannerConfig = field(default_factory=PlannerConfig)
    name: str = "astar"

    def plan(self, ctx: PlanningContext, start, goal) -> PlanResult:
        t0 = time.perf_counter()
        ends = _endpoints(ctx, start, goal, self.cfg)
        if isinstance(ends, str):
            return _no_path(self.name, t0, ends)
        s, g, detail = ends
        pts = astar_points(ctx, s, g)
        if pts is None:
            return _no_path(self.name, t0, "goal is not reachable from the start", "astar")
        return _finish(self.name, "ok", pts, start, t0, detail, "astar")


def astar_points(ctx: PlanningContext, s: np.ndarray, g: np.ndarray) -> np.ndarray | None:
    pts, _ = astar_path(ctx.cm, s, g)
    return pts


@dataclass(frozen=True, eq=False)
class Rollout:
    points: np.ndarray             # start ... last point (then the goal, when reached)
    reached: bool
    shortened: bool                # some step was retried at a shorter length
    end: str                       # "reached", "collision", "stalled", "max_points"


def rollouts(ctx: PlanningContext, policy, s: np.ndarray, g: np.ndarray, n: int, deterministic: bool,
             stall_steps: int = 0, connect_visible: bool = False, shorten: tuple[float, ...] = ()) -> list[Rollout]:
    """n rollouts of a policy at once (a batch), each with how it ended."""
    cfg = policy.env_cfg
    pm = ctx.pmap(cfg)
    field_ = ctx.field(ctx.cell(g))
    fields = np.broadcast_to(field_, (n, *field_.shape))  # one field, no copies
    p = np.repeat(s[None], n, 0)
    gg = np.repeat(g[None], n, 0)
    alive = np.ones(n, bool)
    done = np.zeros(n, bool)
    short = np.zeros(n, bool)
    end = np.full(n, "max_points", dtype=object)
    best_d = np.full(n, np.inf)
    since = np.zeros(n, np.int64)
    hist = [p.copy()]
    for _ in range(cfg.max_points):
        idx = np.nonzero(alive)[0]
        obs = pm.observe(p[idx], gg[idx], fields[idx])
        a = policy.act(obs, deterministic=deterministic)
        disp = pm.displacement(a)
        q = p[idx] + disp
        ok = pm.cm.line_of_sight_many(p[idx], q)
        for frac in shorten:  # the same direction, a shorter step
            if ok.all():
                break
            bad = ~ok
            q2 = p[idx][bad] + frac * disp[bad]
            ok2 = pm.cm.line_of_sight_many(p[idx][bad], q2)
            fixed = np.nonzero(bad)[0][ok2]
            q[fixed] = q2[ok2]
            ok[fixed] = True
            short[idx[fixed]] = True
        reached = np.zeros(len(idx), bool)
        if connect_visible:
            reached[ok] = pm.cm.line_of_sight_many(q[ok], gg[idx][ok])
        else:
            reached[ok] = pm.reaches(q[ok], gg[idx][ok])
        p[idx] = np.where(ok[:, None], q, p[idx])
        hist.append(p.copy())
        alive[idx[~ok]] = False
        end[idx[~ok]] = "collision"
        done[idx[reached]] = True
        end[idx[reached]] = "reached"
        alive[idx[reached]] = False
        if stall_steps > 0:  # give up rollouts that stopped coming closer
            r, c = pm.cells(p[idx])
            d = field_[r, c]
            better = d < best_d[idx] - 0.25 * cfg.max_step
            best_d[idx] = np.where(better, d, best_d[idx])
            since[idx] = np.where(better, 0, since[idx] + 1)
            stalled = idx[(since[idx] > stall_steps) & alive[idx]]
            alive[stalled] = False
            end[stalled] = "stalled"
        if not alive.any():
            break
    out = []
    for i in range(n):
        pts = [h[i] for h in hist]
        # drop the repeats left after the rollout ended
        keep = [pts[0]] + [b for a_, b in zip(pts, pts[1:], strict=False) if not np.array_equal(a_, b)]
        arr = np.array(keep)
        out.append(Rollout(np.vstack([arr, g[None]]) if done[i] else arr, bool(done[i]), bool(short[i]), str(end[i])))
    return out


def rollout(ctx: PlanningContext, policy, s: np.ndarray, g: np.ndarray, n: int,
            deterministic: bool, stall_steps: int = 0, connect_visible: bool = False,
            shorten: tuple[float, ...] = ()) -> list[np.ndarray]:
    """n rollouts of a policy at once (a batch); the raw point lists (start ... goal) of those that
    reached the goal (:func:`rollouts` says how each one ended)."""
    return [r.points for r in rollouts(ctx, policy, s, g, n, deterministic, stall_steps, connect_visible, shorten)
            if r.reached]


@dataclass
class PolicyPlanner:
    """A policy's exploration points (SAC / DDPG / DQN, or descent) with the post-processing that
    ``cfg`` switches on (the module docstring) and the A* fallback."""

    policy: object
    cfg: PlannerConfig = field(default_factory=PlannerConfig)
    name: str = "sac"

    def plan(self, ctx: PlanningContext, start, goal) -> PlanResult:
        t0 = time.perf_counter()
        ends = _endpoints(ctx, start, goal, self.cfg)
        if isinstance(ends, str):
            return _no_path(self.name, t0, ends)
        s, g, detail = ends
        if np.linalg.norm(g - s) <= 1e-9 or (self.cfg.skip and ctx.cm.line_of_sight(s, g)):
            return _finish(self.name, "ok", np.vstack([s, g]), start, t0, detail, "skip")
        if "torch" in sys.modules:  # a learned policy (descent needs no torch, so it imports none)
            from common.rl.networks import pin_one_thread

            pin_one_thread()
        best, stage, why = self.best_rollout(ctx, s, g)
        if best is not None:
            return _finish(self.name, "ok", best, start, t0, detail, stage)
        if not self.cfg.fallback:
            return _no_path(self.name, t0, "; ".join(x for x in (detail, why) if x), stage)
        pts = astar_points(ctx, s, g)
        if pts is None:
            return _no_path(self.name, t0, "goal is not reachable from the start", "fallback")
        return _finish(self.name, "fallback", pts, start, t0, "; ".join(x for x in (detail, f"{why}; A* path") if x),
                       "fallback")

    def best_rollout(self, ctx: PlanningContext, s: np.ndarray, g: np.ndarray) -> tuple[np.ndarray | None, str, str]:
        """(points, stage, why not): first one deterministic rollout; if it fails, tries-1 sampled
        rollouts at once (the shortest valid one). ``why`` says how the rollouts ended."""
        stage, ends = "", []
        for n, det in ((1, True), (self.cfg.tries - 1, False)):
            if n <= 0:
                continue
            runs = rollouts(ctx, self.policy, s, g, n, det, self.cfg.stall_steps, self.cfg.connect_visible,
                            self.cfg.shorten)
            stage = "policy" if det else "retry"
            cands = []
            for r in runs:
                pts = post_pass(ctx, r.points) if (r.reached and self.cfg.shortcut) else r.points
                if r.reached and segments_valid(ctx, pts):
                    cands.append((polyline_length(pts), pts, r.shortened))
                else:
                    ends.append("invalid segment" if r.reached else r.end)
            if cands:
                _, pts, shortened = min(cands, key=lambda c: c[0])
                return pts, ("retry" if (shortened or not det) else "policy"), ""
        counts = {e: ends.count(e) for e in dict.fromkeys(ends)}
        how = ", ".join(f"{e} {k}" if len(ends) > 1 else e for e, k in counts.items())
        return None, stage, f"{self.name}: no valid path in {len(ends)} rollout{'s' * (len(ends) != 1)} ({how})"


def post_pass(ctx: PlanningContext, pts: np.ndarray) -> np.ndarray:
    """Drop exploration points already in line of sight (shortcutting on the inflated map)."""
    return shortcut(ctx.cm, pts)


# ---------------------------------------------------------------------------- the registry
@dataclass(frozen=True)
class PlannerSpec:
    build: Callable[[str | None, PlannerConfig], Planner]   # (weights file or None, cfg) -> planner
    runs: str                                               # what runs at run time, in one line
    weights: str | None = None                              # the learned policy it loads, if any


def _warn_costmap(algo: str, policy, cfg: PlannerConfig) -> None:
    trained = getattr(policy, "costmap", None)
    if trained and (trained.get("robot_radius"), trained.get("margin")) != (cfg.robot_radius, cfg.margin):
        import logging

        logging.getLogger("agv.global_planner").warning(
            "%s weights were trained on a cost map inflated by robot radius %s + margin %s, planning uses %s + %s",
            algo, trained.get("robot_radius"), trained.get("margin"), cfg.robot_radius, cfg.margin)


def _learned(algo: str, name: str, alone: bool = False) -> Callable[[str | None, PlannerConfig], Planner]:
    def build(weights: str | None, cfg: PlannerConfig) -> Planner:
        from services.global_planner.policies import load_policy

        policy = load_policy(algo, weights)
        _warn_costmap(algo, policy, cfg)
        return PolicyPlanner(policy, policy_alone(cfg) if alone else cfg, name)

    return build


def _descent(weights: str | None, cfg: PlannerConfig) -> Planner:
    if weights:
        raise ValueError(f"descent has no weights (got --weights {weights})")
    from services.global_planner.policies import DescentPolicy

    return PolicyPlanner(DescentPolicy(), cfg, "descent")


def _astar(weights: str | None, cfg: PlannerConfig) -> Planner:
    if weights:
        raise ValueError(f"astar has no weights (got --weights {weights})")
    return AStarPlanner(cfg)


_POST = "line-of-sight skip, up to `tries` rollouts (1 deterministic, then sampled), shortened-step retries, stall give-up, early connection to a visible goal, shortcut pass, segment check, A* fallback"
REGISTRY: dict[str, PlannerSpec] = {
    "sac": PlannerSpec(_learned("sac", "sac"), f"SAC policy (sac.safetensors, distance-field state) + {_POST}", "sac"),
    "sac-policy": PlannerSpec(_learned("sac", "sac-policy", alone=True),
                              "SAC policy (sac.safetensors) alone: one deterministic rollout to the target, segment "
                              "check; no skip, retries, shortcut or fallback (a failed rollout is no_path)", "sac"),
    "descent": PlannerSpec(_descent, f"no network: greedy max_step steps down the distance field (best of the 16 "
                                     f"progress features) + {_POST}"),
    "sac-paper": PlannerSpec(_learned("sac-paper", "sac-paper"),
                             f"SAC policy with the paper's state (sac_paper.safetensors: point, target, occupancy "
                             f"patch; no distance field) + {_POST}", "sac-paper"),
    "astar": PlannerSpec(_astar, "A* on the inflated grid, line-of-sight thinned"),
    "ddpg": PlannerSpec(_learned("ddpg", "ddpg"), f"DDPG policy (ddpg.safetensors) + {_POST}", "ddpg"),
    "dqn": PlannerSpec(_learned("dqn", "dqn"), f"DQN policy over 8 compass steps (dqn.safetensors) + {_POST}", "dqn"),
}
PLANNERS: tuple[str, ...] = tuple(REGISTRY)


def make_planner(algo: str, weights: str | None = None, cfg: PlannerConfig = PlannerConfig()) -> Planner:
    """A planner by name (raises ValueError naming the problem: unknown name, bad weights file)."""
    spec = REGISTRY.get(algo)
    if spec is None:
        raise ValueError(f"unknown planner {algo!r} (choose from {', '.join(PLANNERS)})")
    return spec.build(weights, cfg)


class GlobalPlannerCore:
    """The planner service's state: latest map, reported obstacles (with expiry), the planner."""

    def __init__(self, planner: Planner, cfg: PlannerConfig = PlannerConfig()) -> None:
        self.planner = planner
        self.cfg = cfg
        self.grid: GridMap | None = None
        self._obstacles: list[tuple[float, np.ndarray]] = []  # (expiry time, points [k, 2])
        self._ctx: PlanningContext | None = None
        self._static: CostMap | None = None

    def set_map(self, grid: GridMap | OccupancyGrid) -> None:
        self.grid = GridMap.from_message(grid) if isinstance(grid, OccupancyGrid) else grid
        self._ctx = None
        self._static = None

    def add_obstacles(self, points: np.ndarray, now: float) -> None:
        pts = np.asarray(points, np.float64).reshape(-1, 2)
        if len(pts) and self.grid is not None:
            # laser hits on the walls of the map say nothing new; marking them would only narrow
            # the passages the replan needs: keep the hits more than two cells from static geometry
            if self._static is None:
                self._static = CostMap(self.grid, self.cfg.robot_radius, 0.0, self.cfg.unknown_is_obstacle)
            pts = pts[self._static.clearance_at(pts[:, 0], pts[:, 1]) > 2.0 * self.grid.resolution]
        if len(pts):
            self._obstacles.append((now + self.cfg.obstacle_ttl, pts))
            self._ctx = None

    def clear_obstacles(self) -> None:
        """Forget reported obstacles (the sim was reset: its clock went back)."""
        if self._obstacles:
            self._obstacles = []
            self._ctx = None

    def obstacles(self, now: float) -> np.ndarray:
        """The reported obstacle points still in force at ``now``."""
        live = [o for o in self._obstacles if o[0] > now]
        if len(live) != len(self._obstacles):
            self._obstacles = live
            self._ctx = None
        return np.vstack([p for _, p in live]) if live else np.zeros((0, 2))

    def context(self, now: float) -> PlanningContext:
        if self.grid is None:
            raise RuntimeError("no map yet")
        obs = self.obstacles(now)
        if self._ctx is None:
            grid = self.grid.with_obstacles(obs, self.cfg.obstacle_radius) if len(obs) else self.grid
            self._ctx = PlanningContext.from_grid(grid, self.cfg)
        return self._ctx

    def plan(self, start, goal, now: float = 0.0) -> PlanResult:
        if self.grid is None:
            return PlanResult("no_path", self.planner.name, np.zeros((0, 2), np.float32), math.inf, 0.0, "no map yet")
        return self.planner.plan(self.context(now), start, goal)
