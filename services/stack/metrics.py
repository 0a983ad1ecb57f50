"""Evaluation metrics (DESIGN.md section 5) and scenario files; pure logic, no zenoh.

SPL follows Anderson et al. 2018: SPL = mean_i S_i * l_i / max(p_i, l_i), with l_i the shortest
collision-free path length on the inflated grid and p_i the length actually driven.

Who acted: ``pid_share`` is the fraction of executed commands that came from the controller's PID
(ODDPG's Q-filter choosing it, or the ``pid`` controller), ``override_share`` the fraction the
waypoint follower changed (safety stop, braking cap, spin recovery, mover shield; those are not the
PID's even where the PID proposed them). Over a set both are pooled over all executed commands, so a
long episode weighs by its length, not as one episode.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

OUTCOMES = ("reached", "collision", "timeout", "no_path", "lost")  # lost: the localiser lost its track


class ScenarioError(ValueError):
    pass


@dataclass(frozen=True)
class Episode:
    start: tuple[float, float, float]
    goal: tuple[float, float]
    seed: int = 0


@dataclass(frozen=True)
class Scenarios:
    world: str
    time_limit: float
    episodes: tuple[Episode, ...]


def _num_list(v: Any, n: tuple[int, ...], where: str) -> tuple[float, ...]:
    if not isinstance(v, list) or len(v) not in n or not all(
            isinstance(x, int | float) and not isinstance(x, bool) and math.isfinite(x) for x in v):
        raise ScenarioError(f"{where} must be a list of {' or '.join(map(str, n))} finite numbers")
    return tuple(float(x) for x in v)


MAX_EPISODES = 100_000
MAX_SEED = 2**63 - 1  # numpy's seeds are non-negative; msgpack carries 64-bit integers


def load_scenarios(path: str | Path) -> Scenarios:
    """Parse and check a scenario file; every problem is a one-line ScenarioError naming the file.

    Starts must lie inside the world's bounds and clear of its static obstacles, goals inside the
    bounds: the sim refuses such a start anyway, and a goal at 1e18 broke the planner."""
    p = Path(path)
    try:
        raw = json.loads(p.read_text())
    except FileNotFoundError:
        raise ScenarioError(f"{p}: no such file") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ScenarioError(f"{p}: not valid JSON ({e})") from None
    if not isinstance(raw, dict):
        raise ScenarioError(f"{p}: the top level must be an object")
    unknown = set(raw) - {"world", "time_limit", "episodes", "description"}
    if unknown:
        raise ScenarioError(f"{p}: unknown key {sorted(unknown)[0]!r}")
    world = raw.get("world")
    if not isinstance(world, str) or not world:
        raise ScenarioError(f"{p}: 'world' must be a world name or path")
    tl = raw.get("time_limit", 60.0)
    if not isinstance(tl, int | float) or isinstance(tl, bool) or not (0 < tl < 1e6):
        raise ScenarioError(f"{p}: 'time_limit' must be a positive number of seconds")
    eps = raw.get("episodes")
    if not isinstance(eps, list) or not eps:
        raise ScenarioError(f"{p}: 'episodes' must be a non-empty list")
    if len(eps) > MAX_EPISODES:
        raise ScenarioError(f"{p}: {len(eps)} episodes, over the bound {MAX_EPISODES}")
    out = []
    for i, e in enumerate(eps):
        where = f"{p}: episodes[{i}]"
        if not isinstance(e, dict) or set(e) - {"start", "goal", "seed"} or "goal" not in e:
            raise ScenarioError(f"{where} must be an object with start, goal and seed")
        start = _num_list(e.get("start", [0.0, 0.0, 0.0]), (2, 3), f"{where}.start")
        if len(start) == 2:
            start = (*start, 0.0)
        seed = e.get("seed", i)
        if not isinstance(seed, int) or isinstance(seed, bool) or not 0 <= seed <= MAX_SEED:
            raise ScenarioError(f"{where}.seed must be an integer in [0, 2^63)")
        out.append(Episode(start, _num_list(e["goal"], (2,), f"{where}.goal"), seed))  # type: ignore[arg-type]
    _check_in_world(p, world, out)
    return Scenarios(world, float(tl), tuple(out))


def _check_in_world(p: Path, world_name: str, episodes: list[Episode]) -> None:
    from services.sim.world import ROBOT_RADIUS, WorldError, clearance, load_world

    try:
        world = load_world(world_name)
    except WorldError as e:
        raise ScenarioError(f"{p}: world: {e}") from None
    xmin, ymin, xmax, ymax = world.bounds
    for i, e in enumerate(episodes):
        where = f"{p}: episodes[{i}]"
        (sx, sy, _), (gx, gy) = e.start, e.goal
        if not (xmin < sx < xmax and ymin < sy < ymax):
            raise ScenarioError(f"{where}.start {[sx, sy]} lies outside the bounds {list(world.bounds)} of {world.name}")
        if clearance(world, sx, sy) < ROBOT_RADIUS:
            raise ScenarioError(f"{where}.start {[sx, sy]} puts the robot inside an obstacle of {world.name}")
        if not (xmin <= gx <= xmax and ymin <= gy <= ymax):
            raise ScenarioError(f"{where}.goal {[gx, gy]} lies outside the bounds {list(world.bounds)} of {world.name}")


def save_scenarios(s: Scenarios, path: str | Path, description: str = "") -> None:
    d: dict[str, Any] = {"world": s.world, "time_limit": s.time_limit}
    if description:
        d["description"] = description
    d["episodes"] = [{"start": list(e.start), "goal": list(e.goal), "seed": e.seed} for e in s.episodes]
    Path(path).write_text(json.dumps(d, indent=1) + "\n")


@dataclass
class EpisodeResult:
    outcome: str
    time: float
    path_length: float
    shortest_length: float
    replans: int
    min_clearance: float
    plan_ms: float = 0.0
    seed: int = 0
    start: tuple[float, float, float] = (0.0, 0.0, 0.0)
    goal: tuple[float, float] = (0.0, 0.0)
    commands: int = 0                      # commands executed in the episode
    pid_share: float | None = None         # of those, the fraction from the PID (None: no command)
    override_share: float | None = None    # ... and the fraction the follower changed
    plan_stages: tuple[str, ...] = ()      # per plan (the first and each replan): plan_stage()

    def to_json(self) -> dict[str, Any]:
        d = asdict(self)
        for k, v in d.items():
            if isinstance(v, float) and not math.isfinite(v):
                d[k] = None
        return d


def spl_term(r: EpisodeResult) -> float:
    if r.outcome != "reached" or not math.isfinite(r.shortest_length) or r.shortest_length <= 0:
        return 0.0
    return r.shortest_length / max(r.path_length, r.shortest_length)


def _mean(xs: list[float]) -> float | None:
    xs = [x for x in xs if math.isfinite(x)]
    return sum(xs) / len(xs) if xs else None


def pooled_share(results: list[EpisodeResult], attr: str) -> float | None:
    """A per-episode share pooled over all executed commands (weighted by each episode's commands)."""
    known = [(getattr(r, attr), r.commands) for r in results if getattr(r, attr) is not None and r.commands > 0]
    total = sum(c for _, c in known)
    return sum(s * c for s, c in known) / total if total else None


def plan_stage(status: str, stage: str) -> str:
    """What an episode records of a plan: the planner stage that produced it (Path.stage: policy,
    skip, retry, fallback, astar), "no_path" when none did, "none" when the planner does not say
    (``direct``, a v1 Path)."""
    return "no_path" if status == "no_path" else (stage or "none")


def stage_shares(results: list[EpisodeResult]) -> dict[str, float]:
    """The fraction of all plans (first plans and replans, pooled) per stage; {} if none recorded."""
    stages = [s for r in results for s in r.plan_stages]
    return {k: stages.count(k) / len(stages) for k in sorted(set(stages))} if stages else {}


def summarize(results: list[EpisodeResult]) -> dict[str, Any]:
    n = len(results)
    if n == 0:
        raise ValueError("no episodes to summarise")
    rate = {o: sum(r.outcome == o for r in results) / n for o in OUTCOMES}
    reached = [r for r in results if r.outcome == "reached"]
    return {
        "episodes": n,
        "success_rate": rate["reached"],
        "collision_rate": rate["collision"],
        "timeout_rate": rate["timeout"],
        "no_path_rate": rate["no_path"],
        "lost_rate": rate["lost"],
        "spl": sum(spl_term(r) for r in results) / n,
        "mean_time_to_goal": _mean([r.time for r in reached]),
        "mean_path_length": _mean([r.path_length for r in reached]),
        "mean_replans": sum(r.replans for r in results) / n,
        "mean_plan_ms": _mean([r.plan_ms for r in results]),
        "pid_share": pooled_share(results, "pid_share"),
        "override_share": pooled_share(results, "override_share"),
        "stage_shares": stage_shares(results),
    }
