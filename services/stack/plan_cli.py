"""`agv plan`: one plan as JSON (DESIGN.md section 5).

It composes two services, a world rasterised by the sim (``services.sim.worldgrid``) and a planner
from the registry, so it lives with the stack: the planner's own CLI imports no sim.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Annotated

import typer

from services.cliutil import fail
from services.global_planner.cli import (
    AlgoOpt,
    NoFallbackOpt,
    TriesOpt,
    WeightsOpt,
    make_or_fail,
    planner_config,
)


def register(app: typer.Typer) -> None:
    @app.command("plan")
    def plan(
        start: Annotated[tuple[float, float], typer.Option("--start", help="X Y in metres")],
        goal: Annotated[tuple[float, float], typer.Option("--goal", help="X Y in metres")],
        world: Annotated[str | None, typer.Option("--world", help="shipped world name or world TOML")] = None,
        map_yaml: Annotated[Path | None, typer.Option("--map", help="ROS map_server YAML instead of a world")] = None,
        algo: AlgoOpt = "sac",
        weights: WeightsOpt = None,
        tries: TriesOpt = 5,
        no_fallback: NoFallbackOpt = False,
    ) -> None:
        """Plan once and print {"status", "planner", "stage", "points", "length", "plan_ms", "detail"} as JSON (only)."""
        if (world is None) == (map_yaml is None):
            fail("give exactly one of --world or --map")
        if not all(math.isfinite(v) for v in (*start, *goal)):
            fail("--start and --goal must be finite numbers")
        cfg = planner_config(tries, no_fallback)
        planner_ = make_or_fail(algo, weights, cfg)
        from common.grid import load_map_server
        from services.global_planner.core import PlanningContext
        from services.sim.worldgrid import world_grid

        try:
            grid = load_map_server(map_yaml) if map_yaml is not None else world_grid(world)[0]
        except ValueError as e:
            fail(str(e))
        res = planner_.plan(PlanningContext.from_grid(grid, cfg), start, goal)
        print(json.dumps(res.to_json()))
        if res.status == "no_path":
            raise typer.Exit(1)
