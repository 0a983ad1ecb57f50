"""A world as the planner's occupancy grid: the sim's rasteriser (``world.rasterize``) into
``common.grid.GridMap``, or a map_server map.

It lives with the worlds so that a composer (the trainer, the stack's ``agv plan``) can hand a
planner a grid without the planner importing the sim (DESIGN.md section 1).
"""

from __future__ import annotations

from pathlib import Path

from common.grid import GridMap, load_map_server


def world_grid(world: str | Path, resolution: float = 0.05) -> tuple[GridMap, tuple[float, float]]:
    """(occupancy grid, start point) of a shipped world / world TOML, or of a map_server YAML
    (start (0, 0)). Raises ValueError naming the world if it cannot be read."""
    p = Path(str(world))
    if p.suffix in (".yaml", ".yml"):
        return load_map_server(p), (0.0, 0.0)
    from services.sim.world import load_world, rasterize

    try:
        w = load_world(world)
    except Exception as e:  # WorldError and file errors: one line
        raise ValueError(str(e)) from None
    g = rasterize(w, resolution)
    start = (float(w.start[0]), float(w.start[1])) if getattr(w, "start", None) is not None else (0.0, 0.0)
    return GridMap(g.data, g.resolution, (g.origin_x, g.origin_y)), start
