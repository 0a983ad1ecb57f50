"""Shipped scenario sets (``services/stack/scenarios/<world>.json``) and how they are made.

Each set has 100 episodes whose goals are reachable on the inflated grid from the world's start,
at least ``min_distance`` away, seeded; ``python -m services.stack.scenarios`` writes them again.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from services.stack.metrics import Episode, Scenarios, save_scenarios

SCENARIO_DIR = Path(__file__).parent / "scenarios"


def resolve_scenarios(name_or_path: str) -> Path:
    p = Path(name_or_path)
    if p.suffix == ".json" or p.exists():
        return p
    return SCENARIO_DIR / f"{name_or_path}.json"


def make_scenarios(world: str, n: int = 100, seed: int = 0, min_distance: float = 2.0,
                   time_limit: float = 60.0, line_of_sight: bool = False) -> Scenarios:
    """``n`` reachable goals at least ``min_distance`` from the world's start (path length);
    ``line_of_sight``: only goals with a clear straight line from the start (the controller
    alone, ``--planner direct``, is judged on these; movers may still cross the line)."""
    from common.grid import CostMap, GridMap
    from services.sim.core import SimCore

    core = SimCore(world)
    try:
        cost = CostMap(GridMap.from_message(core.occupancy_grid()), margin=0.15)
        start = core.world.start_for(0)
        parked = [m for m in core.world.movers if m.speed == 0.0]
    finally:
        core.close()
    field = cost.distance_field((start[0], start[1]))
    ok = np.isfinite(field) & (field >= min_distance)
    gx, gy = cost.grid.cell_to_world(*np.indices(ok.shape))
    for m in parked:  # a parked mover is not on the map, but a goal inside it is unreachable
        (x, y), reach = m.waypoints[0], _extent(m.shape) + 0.35
        ok &= np.hypot(gx - x, gy - y) > reach
    rows, cols = np.nonzero(ok)
    if line_of_sight:  # test a seeded subset: every cell at once would be 10^7 samples
        sub = np.random.default_rng(seed + 1).permutation(len(rows))[:4000]
        rows, cols = rows[sub], cols[sub]
        xs, ys = cost.grid.cell_to_world(rows, cols)
        clear = cost.line_of_sight_many(np.array([start[0], start[1]]), np.stack([xs, ys], axis=1))
        rows, cols = rows[clear], cols[clear]
    rng = np.random.default_rng(seed)
    pick = rng.choice(len(rows), size=n, replace=len(rows) < n)
    xs, ys = cost.grid.cell_to_world(rows[pick], cols[pick])
    eps = tuple(Episode((float(start[0]), float(start[1]), float(start[2])),
                        (round(float(x), 3), round(float(y), 3)), int(seed * 1000 + i))
                for i, (x, y) in enumerate(zip(xs, ys, strict=True)))
    return Scenarios(world, time_limit, eps)


def _extent(shape) -> float:
    return float(getattr(shape, "radius", 0.0) or np.hypot(getattr(shape, "hx", 0.0), getattr(shape, "hy", 0.0)))


def _write(s: Scenarios, name: str, description: str) -> None:
    save_scenarios(s, SCENARIO_DIR / f"{name}.json", description=description)
    print(f"wrote {SCENARIO_DIR / (name + '.json')}", file=sys.stderr)


def main(worlds: list[str]) -> None:
    SCENARIO_DIR.mkdir(exist_ok=True)
    for w in worlds:
        _write(make_scenarios(w), w, f"100 reachable goals in {w} from its start, >= 2 m away (seed 0)")
    # for figures beyond the 100 that were tuned on
    _write(make_scenarios("arena_dynamic", n=200, seed=1), "arena_dynamic_seed1",
           "200 reachable goals in arena_dynamic from its start, >= 2 m away (seed 1): a held-out set")
    _write(make_scenarios("arena_dynamic", n=300, seed=2), "arena_dynamic_seed2",
           "300 reachable goals in arena_dynamic from its start, >= 2 m away (seed 2): held out from "
           "the tuning of the shield's two commitments and lane memory")
    for w in ("open8x8", "arena_dynamic"):  # the controller alone, straight to the goal
        _write(make_scenarios(w, n=200, min_distance=1.0, line_of_sight=True), f"{w}_los",
               f"200 goals in {w} with a clear straight line from the start, >= 1 m away (seed 0); "
               "for --planner direct")


if __name__ == "__main__":
    main(sys.argv[1:] or ["arena", "arena_dynamic", "open8x8", "map8x4", "warehouse", "maze", "detour", "empty"])
