"""The generated navigation benchmark of ``agv bench nav`` (issue 12, deliverable 4).

The suite is data: families x difficulty (``SUITE``), each cell static and with movers (``MOVERS``),
``K`` generated worlds per cell and ``M`` random reachable (start, goal) pairs per world. Everything
is fixed by the seeds: world ``k`` of every cell is seed ``BENCHMARK_SEED_MIN + k`` (procgen's
reserved range, which every training command refuses), and its pairs come from a generator seeded
with fixed numbers (never ``hash()``), so two builds, in any process, give the same episodes.

- difficulty is paired: the aisle widths of one warehouse seed share its layout (rows, length,
  depth are drawn from the seed, the aisle is given), and a cell's movers variant has the static
  layout and the (start, goal) pairs of its static variant (procgen draws movers from their own
  stream); the pairs are drawn once per (family, difficulty, world) with starts kept
  ``MOVER_KEEP`` clear of every mover's route, so a robot is never placed in a mover's way;
- starts: ``procgen.valid_starts`` (reachable from the world's start, >= 0.4 m from any wall, random
  heading); goals: cell centres of ``procgen.reachable_points`` (the robot radius + 0.1 m fits
  everywhere on the way) >= ``MIN_GOAL_DISTANCE`` (2 m, as in the shipped sets) from their start;
- sensing: lidar noise on for every run (sigma 0.01 m, 1% dropouts, ``LIDAR_NOISE_STD`` /
  ``LIDAR_DROPOUT``; no range bias); odometry noise optional (``OdomNoise`` -> the sim's
  ``OdomNoiseConfig``: a per-step velocity error and a heading drift). With it on, the planner and
  controller see the dead-reckoned odometry; scans, collisions and each episode's
  ``true_goal_distance`` are the sim's true pose (``true_success_rate`` counts a reached goal only
  if the true pose is within ``GROUND_TRUTH_TOL``).
- the time limit per world: ``max(60, 3 * (width + height))`` sim seconds.

``build_suite`` refuses (SuiteError) any world whose seed is outside the reserved range.
``run_task`` runs one method on one world's episodes with the in-process lockstep ``NavStack``;
``agv bench nav`` (services/stack/bench_cli.py) runs it in this process or in spawned workers,
which exchange JSON text only and open nothing zenoh-related.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from services.sim import procgen
from services.stack.metrics import Episode, EpisodeResult, summarize

FAMILIES = ("warehouse", "clutter", "corridor", "office")


@dataclass(frozen=True)
class Difficulty:
    label: str                                   # what the table prints: "aisle 0.9 m"
    params: tuple[tuple[str, float], ...] = ()   # procgen parameters fixed for the cell


# the suite: per family, its difficulties (procgen draws every parameter not given from the seed)
SUITE: dict[str, tuple[Difficulty, ...]] = {
    "warehouse": tuple(Difficulty(f"aisle {a:.1f} m", (("aisle", a),)) for a in (0.9, 1.0, 1.2, 1.4)),
    "clutter": (Difficulty("low density", (("density", 0.08),)),     # ~6 obstacles in a 6-10 m room
                Difficulty("high density", (("density", 0.25),))),   # 20 (procgen's maximum)
    "corridor": (Difficulty("narrow 0.9 m", (("width", 0.9),)),
                 Difficulty("wide 1.4 m", (("width", 1.4),))),
    "office": (Difficulty("doors 0.8-1.0 m"),),
}
MOVERS = {"warehouse": 2, "clutter": 3, "corridor": 2, "office": 3}  # movers in the dynamic rows

FULL_WORLDS, FULL_EPISODES = 5, 4     # the default: 18 cells x 5 worlds x 4 episodes = 360 per method
QUICK_WORLDS, QUICK_EPISODES = 1, 2   # --quick: 36 episodes per method
MAX_WORLDS, MAX_EPISODES = 100, 100

LIDAR_NOISE_STD = 0.01  # m, Gaussian on every return
LIDAR_DROPOUT = 0.01    # probability that a beam returns nothing
MIN_GOAL_DISTANCE = 2.0  # m, straight line (so the path is at least as long)
MOVER_KEEP = 0.6         # m between a start's robot disc and a mover's disc anywhere on its route
GROUND_TRUTH_TOL = 0.5   # m: "true_success_rate" counts a reached goal whose true pose is this close
PAIR_STREAM = 7_301      # first key word of the pairs' generator

SEED_BASE = procgen.BENCHMARK_SEED_MIN  # world k of a cell is seed SEED_BASE + k


class SuiteError(ValueError):
    """A suite that may not be run: bad sizes, an unknown family, a world outside the reserved seeds."""


# ---------------------------------------------------------------------------- the suite


@dataclass(frozen=True)
class Cell:
    family: str
    difficulty: Difficulty
    difficulty_index: int
    movers: int = 0

    @property
    def dynamic(self) -> bool:
        return self.movers > 0

    @property
    def key(self) -> str:
        """The cell's row name: ``warehouse aisle 0.9 m`` or ``warehouse aisle 0.9 m +2 movers``."""
        return f"{self.family} {self.difficulty.label}" + (f" +{self.movers} movers" if self.movers else "")

    @property
    def group(self) -> str:
        """The family row the issue's figures are given for: ``warehouse`` or ``warehouse+movers``."""
        return self.family + ("+movers" if self.movers else "")

    def world(self, seed: int) -> str:
        params = dict(self.difficulty.params)
        if self.movers:
            params["movers"] = self.movers
        return procgen.gen_name(self.family, seed, **params)


@dataclass(frozen=True)
class Task:
    """One world of a cell and its episodes: the unit a worker runs for one method."""

    cell: Cell
    index: int  # k: the world's place in its cell
    world: str
    time_limit: float
    episodes: tuple[Episode, ...]

    def to_json(self) -> dict[str, Any]:
        c = self.cell
        return {"family": c.family, "difficulty": c.difficulty.label, "difficulty_index": c.difficulty_index,
                "params": dict(c.difficulty.params), "movers": c.movers, "cell": c.key, "group": c.group,
                "index": self.index, "world": self.world, "time_limit": self.time_limit,
                "episodes": [{"start": list(e.start), "goal": list(e.goal), "seed": e.seed} for e in self.episodes]}

    @staticmethod
    def from_json(d: Mapping[str, Any]) -> Task:
        cell = Cell(str(d["family"]), Difficulty(str(d["difficulty"]),
                                                 tuple((str(k), float(v)) for k, v in d["params"].items())),
                    int(d["difficulty_index"]), int(d["movers"]))
        eps = tuple(Episode(tuple(float(x) for x in e["start"]), tuple(float(x) for x in e["goal"]),  # type: ignore[arg-type]
                            int(e["seed"])) for e in d["episodes"])
        return Task(cell, int(d["index"]), str(d["world"]), float(d["time_limit"]), eps)


@dataclass(frozen=True)
class Suite:
    tasks: tuple[Task, ...]
    families: tuple[str, ...]
    worlds_per_cell: int
    episodes_per_world: int

    @property
    def cells(self) -> list[Cell]:
        return list(dict.fromkeys(t.cell for t in self.tasks))

    @property
    def n_episodes(self) -> int:
        return sum(len(t.episodes) for t in self.tasks)

    def to_json(self) -> list[dict[str, Any]]:
        return [t.to_json() for t in self.tasks]


def cells(families: Sequence[str] = FAMILIES) -> list[Cell]:
    """The suite's cells in table order: per family, per difficulty, static then with movers."""
    out = []
    for fam in families:
        if fam not in SUITE:
            raise SuiteError(f"unknown family {fam!r} (families: {', '.join(FAMILIES)})")
        for i, d in enumerate(SUITE[fam]):
            out += [Cell(fam, d, i), Cell(fam, d, i, MOVERS[fam])]
    return out


def check_benchmark_world(name: str) -> None:
    """Every world the benchmark runs is a generated one with a reserved seed (SuiteError if not)."""
    try:
        spec = procgen.parse_gen_name(name)
    except procgen.GenError as e:
        raise SuiteError(f"benchmark world {name!r}: {e}") from None
    if not procgen.is_benchmark_seed(spec.seed):
        raise SuiteError(f"benchmark world {name} has seed {spec.seed}, outside the reserved benchmark range "
                         f"(>= {procgen.BENCHMARK_SEED_MIN:,}) that training refuses")


def time_limit(world) -> float:
    xmin, ymin, xmax, ymax = world.bounds
    return float(max(60.0, round(3.0 * ((xmax - xmin) + (ymax - ymin)))))


def _route_distance(mover, x: float, y: float) -> float:
    """Distance from (x, y) to a mover's route (its waypoints, closed for a loop)."""
    p = np.asarray(mover.waypoints, np.float64)
    if mover.mode == "loop" and len(p) > 1:
        p = np.vstack([p, p[:1]])
    if len(p) == 1:
        return float(math.hypot(p[0, 0] - x, p[0, 1] - y))
    a, b = p[:-1], p[1:]
    ab = b - a
    t = np.clip(((x - a[:, 0]) * ab[:, 0] + (y - a[:, 1]) * ab[:, 1]) / np.maximum((ab ** 2).sum(1), 1e-12), 0, 1)
    return float(np.hypot(a[:, 0] + t * ab[:, 0] - x, a[:, 1] + t * ab[:, 1] - y).min())


def _mover_extent(shape) -> float:
    return float(getattr(shape, "radius", 0.0) or math.hypot(getattr(shape, "hx", 0.0), getattr(shape, "hy", 0.0)))


def draw_pairs(world, movers_world, n: int, rng: np.random.Generator) -> list[tuple[tuple[float, float, float],
                                                                                     tuple[float, float]]]:
    """``n`` (start, goal) pairs in ``world``: starts from procgen.valid_starts clear of the routes of
    ``movers_world``'s movers, goals reachable from the world's start (and so from the start, which
    lies in the same reachable space) at least MIN_GOAL_DISTANCE away."""
    keep = [(m, _mover_extent(m.shape) + procgen.ROBOT_RADIUS + MOVER_KEEP) for m in movers_world.movers]
    cand = procgen.valid_starts(world, 16 * n, rng)
    starts = [s for s in cand if all(_route_distance(m, s[0], s[1]) >= d for m, d in keep)][:n]
    while len(starts) < n:  # procgen keeps every mover route clear of the world's own start
        starts.append(np.asarray(world.start, np.float64))
    pts = procgen.reachable_points(world)
    pairs = []
    for s in starts:
        d = np.hypot(pts[:, 0] - s[0], pts[:, 1] - s[1])
        far = pts[d >= MIN_GOAL_DISTANCE]
        if len(far) == 0:
            far = pts[d >= d.max() - 1e-9]
        g = far[int(rng.integers(len(far)))]
        pairs.append(((round(float(s[0]), 3), round(float(s[1]), 3), round(float(s[2]), 4)),
                      (round(float(g[0]), 3), round(float(g[1]), 3))))
    return pairs


def episode_seed(world_seed: int, difficulty_index: int, m: int) -> int:
    """The sim seed (lidar noise) of episode m of a world: shared by a cell's static and movers variant."""
    return (int(world_seed) * 16 + int(difficulty_index)) * 128 + int(m)


def build_suite(families: Sequence[str] = FAMILIES, worlds_per_cell: int = FULL_WORLDS,
                episodes_per_world: int = FULL_EPISODES) -> Suite:
    """The fixed suite: deterministic, every world a reserved benchmark seed (SuiteError otherwise)."""
    if not 1 <= worlds_per_cell <= MAX_WORLDS:
        raise SuiteError(f"worlds per cell must be 1..{MAX_WORLDS}, got {worlds_per_cell}")
    if not 1 <= episodes_per_world <= MAX_EPISODES:
        raise SuiteError(f"episodes per world must be 1..{MAX_EPISODES}, got {episodes_per_world}")
    families = tuple(dict.fromkeys(families))
    if not families:
        raise SuiteError("no families")
    cell_list = cells(families)
    pairs: dict[tuple[str, int, int], list] = {}
    tasks = []
    for cell in cell_list:
        for k in range(worlds_per_cell):
            seed = SEED_BASE + k
            name = cell.world(seed)
            check_benchmark_world(name)
            world = procgen.load_gen(name)
            pk = (cell.family, cell.difficulty_index, k)
            if pk not in pairs:  # drawn once for the static and the movers variant, against the movers' routes
                dyn = procgen.load_gen(dataclasses.replace(cell, movers=MOVERS[cell.family]).world(seed))
                rng = np.random.default_rng([PAIR_STREAM, FAMILIES.index(cell.family), cell.difficulty_index, seed])
                pairs[pk] = draw_pairs(world, dyn, episodes_per_world, rng)
            eps = tuple(Episode(s, g, episode_seed(seed, cell.difficulty_index, m))
                        for m, (s, g) in enumerate(pairs[pk]))
            tasks.append(Task(cell, k, name, time_limit(world), eps))
    suite = Suite(tuple(tasks), families, worlds_per_cell, episodes_per_world)
    for t in suite.tasks:  # the guarantee, checked on what is returned, whatever built it
        check_benchmark_world(t.world)
    return suite


def fingerprint(suite: Suite) -> str:
    """sha256 of the episodes and of every world's TOML: two runs compare only where it is equal (a
    change to the generator changes the worlds of the same names)."""
    import hashlib

    h = hashlib.sha256(json.dumps(suite.to_json(), sort_keys=True).encode())
    for t in suite.tasks:
        spec = procgen.parse_gen_name(t.world)
        h.update(procgen.world_to_toml(procgen.generate_info(spec.family, spec.seed, **dict(spec.params))).encode())
    return h.hexdigest()


# ---------------------------------------------------------------------------- methods


@dataclass(frozen=True)
class Method:
    planner: str
    controller: str
    controller_weights: str | None = None  # a learned controller's file (None: the shipped one); pid / dwa take none

    @property
    def name(self) -> str:
        return f"{self.planner}+{self.controller}"


DEFAULT_METHODS = "sac+oddpg,astar+oddpg,astar+pid,astar+dwa,direct+oddpg"


def parse_methods(text: str, planners: Iterable[str], controllers: Iterable[str]) -> list[Method]:
    """``planner+controller[,...]`` with registry names; ValueError (one line) on anything else."""
    planners, controllers = tuple(planners), tuple(controllers)
    out: list[Method] = []
    for raw in text.split(","):
        item = raw.strip()
        p, plus, c = item.partition("+")
        if not plus or not p or not c:
            raise ValueError(f"--methods: {item!r} is not PLANNER+CONTROLLER (e.g. sac+oddpg)")
        if p not in planners:
            raise ValueError(f"--methods: unknown planner {p!r} in {item!r} (planners: {', '.join(planners)})")
        if c not in controllers:
            raise ValueError(f"--methods: unknown controller {c!r} in {item!r} "
                             f"(controllers: {', '.join(controllers)})")
        m = Method(p, c)
        if m in out:
            raise ValueError(f"--methods: {item!r} given twice")
        out.append(m)
    return out


def parse_method(name: str) -> Method:
    p, _, c = name.partition("+")
    return Method(p, c)


# ---------------------------------------------------------------------------- noise


@dataclass(frozen=True)
class OdomNoise:
    """``--odom-noise``: the sim's odometry noise (services/sim/core.py OdomNoiseConfig): each step's
    v and w are off by a relative error with std velocity_error, and the heading drifts at
    drift_deg_s (sign drawn per episode); the sim dead-reckons the odometry the stack sees."""

    velocity_error: float = 0.02
    drift_deg_s: float = 0.5
    # the stack localises on the world's raster (services/mapper/amcl.py, from each episode's start)
    # and drives on that estimate instead of the drifting odometry (NavStack's localize)
    localize: bool = False
    # with localize: a folder of built maps (agv map), one per site (site_map_name): the planner plans
    # on it and the robot localises on it, in place of the world's raster
    map_dir: str | None = None

    def sim_config(self, cls):
        return cls(velocity_error=self.velocity_error, heading_drift=math.radians(self.drift_deg_s))

    @staticmethod
    def parse(text: str) -> OdomNoise:
        from services.cliutil import parse_odom_noise

        return OdomNoise(*parse_odom_noise(text))


def site_world(world: str) -> str:
    """The static site of a generated world: its name without the movers (a cell's movers variant
    has its static variant's layout, so one built map serves both)."""
    return ":".join(p for p in world.split(":") if not p.startswith("movers="))


def site_map_name(world: str) -> str:
    """The file name (YAML) of a site's built map in a --map-dir folder."""
    return site_world(world).replace(":", "_").replace("=", "-") + ".yaml"


def site_map(world: str, odom_noise: OdomNoise | None) -> str | None:
    if odom_noise is None or not odom_noise.map_dir:
        return None
    return str(Path(odom_noise.map_dir) / site_map_name(world))


def make_stack(world: str, method: Method, odom_noise: OdomNoise | None = None):
    """A NavStack with the benchmark's sensing: lidar noise on, the sim's odometry noise if asked for."""
    from services.sim.core import OdomNoiseConfig
    from services.stack.core import NavStack

    stack = NavStack(world, method.planner, method.controller, controller_weights=method.controller_weights,
                     localize=bool(odom_noise and odom_noise.localize), map_file=site_map(world, odom_noise))
    core = stack.core
    # both are read by SimCore on every reset / scan / step (NavStack resets the sim per episode,
    # which seeds the lidar's and the odometry's streams from the episode's seed)
    core.lidar_cfg = dataclasses.replace(core.lidar_cfg, noise_std=LIDAR_NOISE_STD, dropout=LIDAR_DROPOUT)
    if odom_noise is not None:
        core.odom_noise = odom_noise.sim_config(OdomNoiseConfig)
    return stack


# ---------------------------------------------------------------------------- running


def run_task(task: Task, method: Method, odom_noise: OdomNoise | None = None,
             on_episode: Callable[[dict[str, Any]], None] | None = None) -> list[dict[str, Any]]:
    """One method on one world's episodes (a fresh stack, so a task's outcome does not depend on
    which worker ran it, or after what). Returns one JSON-ready record per episode."""
    stack = make_stack(task.world, method, odom_noise)
    out = []
    try:
        for m, ep in enumerate(task.episodes):
            t0 = time.perf_counter()
            res = stack.run_episode(ep, task.time_limit)
            st = stack.core.state(stack.robot)
            rec = {"method": method.name, "family": task.cell.family, "group": task.cell.group,
                   "cell": task.cell.key, "difficulty": task.cell.difficulty.label, "movers": task.cell.movers,
                   "world": task.world, "world_index": task.index, "episode_index": m,
                   "time_limit": task.time_limit, **res.to_json(),
                   "true_goal_distance": round(math.hypot(ep.goal[0] - st.x, ep.goal[1] - st.y), 4),
                   "wall_s": round(time.perf_counter() - t0, 3)}
            out.append(rec)
            if on_episode is not None:
                on_episode(rec)
    finally:
        stack.close()
    return out


def init_worker() -> None:
    """A spawned worker: one thread for torch (and BLAS, set in the environment before the spawn)."""
    try:
        import torch

        torch.set_num_threads(1)
    except ImportError:  # pragma: no cover - torch is a dependency
        pass


def work(payload: str) -> str:
    """A worker's entry point: JSON text in ({"task", "method", "odom_noise"}), JSON text out."""
    d = json.loads(payload)
    noise = OdomNoise(*d["odom_noise"]) if d.get("odom_noise") else None
    method = dataclasses.replace(parse_method(d["method"]), controller_weights=d.get("controller_weights"))
    recs = run_task(Task.from_json(d["task"]), method, noise)
    return json.dumps(recs)


def payload(task: Task, method: Method, odom_noise: OdomNoise | None) -> str:
    return json.dumps({"task": task.to_json(), "method": method.name, "controller_weights": method.controller_weights,
                       "odom_noise": None if odom_noise is None else [odom_noise.velocity_error,
                                                                      odom_noise.drift_deg_s, odom_noise.localize,
                                                                      odom_noise.map_dir]})


# ---------------------------------------------------------------------------- results

_INF_FIELDS = ("shortest_length", "min_clearance", "plan_ms")


def result_of(rec: Mapping[str, Any]) -> EpisodeResult:
    """An episode record back as the EpisodeResult summarize() takes (None = inf, as to_json wrote)."""
    kw = {}
    for f in dataclasses.fields(EpisodeResult):
        v = rec.get(f.name)
        if f.name in _INF_FIELDS and v is None:
            v = math.inf
        elif f.name in ("start", "goal", "plan_stages") and v is not None:
            v = tuple(v)
        if v is not None or f.name in ("pid_share", "override_share"):
            kw[f.name] = v
    return EpisodeResult(**kw)


def summary_of(recs: list[Mapping[str, Any]]) -> dict[str, Any]:
    s = summarize([result_of(r) for r in recs])
    s["true_success_rate"] = sum(r["outcome"] == "reached" and r["true_goal_distance"] <= GROUND_TRUTH_TOL
                                 for r in recs) / len(recs)
    return s


def aggregate(records: list[Mapping[str, Any]], suite: Suite, methods: Sequence[Method]) -> dict[str, Any]:
    """Summaries per family row (static / +movers), per cell and per method, each per method."""
    def by(key: str) -> dict[str, dict[str, Any]]:
        out: dict[str, dict[str, Any]] = {}
        names = list(dict.fromkeys(getattr(c, key) for c in suite.cells))
        for name in names:
            out[name] = {}
            for m in methods:
                rs = [r for r in records if r[key] == name and r["method"] == m.name]
                if rs:
                    out[name][m.name] = summary_of(rs)
        return out

    cell_info = {c.key: {"family": c.family, "group": c.group, "difficulty": c.difficulty.label,
                         "params": dict(c.difficulty.params), "movers": c.movers} for c in suite.cells}
    per_cell: dict[str, dict[str, Any]] = {}
    for c in suite.cells:
        per_cell[c.key] = {**cell_info[c.key], "methods": {}}
        for m in methods:
            rs = [r for r in records if r["cell"] == c.key and r["method"] == m.name]
            if rs:
                per_cell[c.key]["methods"][m.name] = summary_of(rs)
    per_method = {}
    for m in methods:
        rs = [r for r in records if r["method"] == m.name]
        if rs:
            per_method[m.name] = summary_of(rs)
    return {"families": by("group"), "cells": per_cell, "methods": per_method}


def json_safe(x: Any) -> Any:
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if isinstance(x, dict):
        return {k: json_safe(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [json_safe(v) for v in x]
    return x


def sort_records(records: list[dict[str, Any]], suite: Suite, methods: Sequence[Method]) -> list[dict[str, Any]]:
    """The canonical order (task, method, episode), whichever worker finished first."""
    t_order = {(t.cell.key, t.index): i for i, t in enumerate(suite.tasks)}
    m_order = {m.name: i for i, m in enumerate(methods)}
    return sorted(records, key=lambda r: (t_order[(r["cell"], r["world_index"])], m_order[r["method"]],
                                          r["episode_index"]))
