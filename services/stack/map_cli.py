"""`agv map`: build a site map by frontier exploration, without a human driving.

It composes the sim, the mapper, the planner and the controller in process (services/stack/
mapping.py), so it lives with the stack. It saves a map_server pair (YAML + PGM, the format
``agv plan --map`` and ``agv up --map`` read), a PNG of the map over the world's true walls, and
prints a table: the occupied-cell IoU against the world's own raster at the map's resolution, the
explored share of the reachable free area, the robot's time and the wall time.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Annotated

import typer

from services.cliutil import fail, odom_noise_option


def register(app: typer.Typer) -> None:
    @app.command("map")
    def map_(
        world: Annotated[str, typer.Option("--world", help="shipped world, world TOML or gen:FAMILY[:seed=N]")],
        out: Annotated[Path, typer.Option("--out", help="map_server YAML to write (the PGM goes beside it)")],
        max_minutes: Annotated[float, typer.Option(help="stop after this many minutes of the robot's (sim) time")] = 15.0,
        odom_noise: Annotated[str, typer.Option(help="odometry noise VELOCITY_ERROR,DRIFT_DEG_S (0,0 = off)")] = "0.02,0.5",
        no_lidar_noise: Annotated[bool, typer.Option("--no-lidar-noise", help="exact lidar ranges, no dropouts")] = False,
        no_movers: Annotated[bool, typer.Option("--no-movers", help="leave the world's movers out (map the static site)")] = False,
        seed: Annotated[int, typer.Option(help="the sim's seed (noise draws)")] = 0,
        controller: Annotated[str, typer.Option(help="the controller that drives (pid, dwa, oddpg, ...)")] = "pid",
        png: Annotated[Path | None, typer.Option(help="PNG of the map over the true walls (default: OUT with .png)")] = None,
        json_out: Annotated[Path | None, typer.Option("--json", help="also write the figures as JSON here")] = None,
    ) -> None:
        """Explore a world by frontiers and save the map it built (map_server PGM + YAML, PNG, table)."""
        if not (math.isfinite(max_minutes) and max_minutes > 0):
            fail(f"--max-minutes must be positive, got {max_minutes}")
        if out.suffix not in (".yaml", ".yml"):
            fail(f"--out must name a .yaml file, got {out}")
        ve, drift_deg = odom_noise_option(odom_noise)
        drift = math.radians(drift_deg)
        png = png or out.with_suffix(".png")
        for p in (out, png, *( [json_out] if json_out else [])):
            if not p.parent.exists() or not p.parent.is_dir():
                fail(f"{p}: folder {p.parent} does not exist")
        from services.local_controller.core import CONTROLLERS

        if controller not in CONTROLLERS:
            fail(f"--controller must be one of {', '.join(CONTROLLERS)}, got {controller!r}")
        from services.sim.world import load_world

        try:
            load_world(world)
        except Exception as e:  # WorldError, GenError, file errors: one line
            fail(str(e))
        from rich.console import Console
        from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn
        from rich.table import Table

        from common.grid import save_map_server
        from services.stack.mapping import ExploreConfig, Explorer, plot_map

        cfg = ExploreConfig(max_time=max_minutes * 60.0, seed=seed, velocity_error=ve, heading_drift=drift,
                            lidar_noise=not no_lidar_noise, controller=controller, movers=not no_movers)
        err = Console(stderr=True, emoji=False)  # a world name such as gen:office:... is not an emoji code
        explorer = Explorer(world, cfg)
        try:
            with Progress(TextColumn("mapping {task.fields[world]}", style="bold", markup=False), BarColumn(),
                          TextColumn("{task.percentage:>5.1f} % explored ({task.fields[area]:.1f} of "
                                     "{task.fields[reach]:.1f} m2), robot {task.fields[t]:.0f} s"),
                          TimeElapsedColumn(), console=err, transient=False) as bar:
                task = bar.add_task("map", total=100.0, world=world, area=0.0, reach=0.0, t=0.0)

                def progress(t: float, t_max: float, s) -> None:
                    if s is not None:
                        bar.update(task, completed=100.0 * s.explored, area=s.known_m2, reach=s.reachable_m2, t=t)

                res = explorer.run(progress)
        finally:
            explorer.close()
        try:
            save_map_server(res.grid, out)
            plot_map(res, png, title=f"{world}: IoU {res.scores.iou:.3f}, explored {100 * res.scores.explored:.1f} %, "
                                     f"{res.sim_time:.0f} s ({res.outcome})")
        except OSError as e:
            fail(f"cannot write the map: {e}")
        figures = {
            "world": world, "outcome": res.outcome, "collided_with": res.collided_with,
            "collision_speed": round(res.collision_speed, 3), "shield_overrides": res.shielded, "iou": round(res.scores.iou, 4),
            "iou_all_cells": round(res.scores.iou_all, 4), "explored": round(res.scores.explored, 4),
            "iou_before_loop_closure": round(res.scores_before_loops.iou, 4) if res.scores_before_loops else None,
            "iou_before_remap": round(res.scores_before_remap.iou, 4) if res.scores_before_remap else None,
            "iou_fixed_margin": round(res.scores_fixed_margin.iou, 4) if res.scores_fixed_margin else None,
            "surface_margin_mm": round(1000 * res.surface_margin, 2) if res.surface_margin is not None else None,
            "second_pass_kept": res.second_pass_kept,
            "consistency": [round(c, 5) for c in res.consistency] if res.consistency else None,
            "axes_residual_deg": round(math.degrees(res.axes_residual), 3) if res.axes_residual is not None else None,
            "axes_applied": res.axes_applied, "headings_remapped": res.headings_remapped,
            "normals_fitted": res.normals_fitted,
            "pose_graph_nodes": res.nodes, "loop_edges": res.loop_edges,
            "reachable_m2": round(res.scores.reachable_m2, 2), "known_m2": round(res.scores.known_m2, 2),
            "robot_s": round(res.sim_time, 1), "wall_s": round(res.wall_time, 1), "goals": len(res.goals),
            "pose_error_p95_m": round(float(_pct(res.pose_errors, 95)), 4),
            "final_pose_error_p50_m": round(float(_pct(res.final_pose_errors, 50)), 4) if res.final_pose_errors else None,
            "final_pose_error_p95_m": round(float(_pct(res.final_pose_errors, 95)), 4) if res.final_pose_errors else None,
            "heading_error_p95_deg": round(math.degrees(float(_pct(res.heading_errors, 95))), 3),
            "odom_noise": [ve, round(math.degrees(drift), 4)], "lidar_noise": not no_lidar_noise, "movers": not no_movers, "seed": seed,
            "yaml": str(out), "pgm": str(out.with_suffix(".pgm")), "png": str(png),
        }
        if json_out:
            json_out.write_text(json.dumps(figures, indent=2) + "\n")
        table = Table(title=f"agv map {world}")
        for col in ("IoU (occupied)", "explored", "robot time", "wall time", "pose err p95: live / final map",
                    "final map", "outcome"):
            table.add_column(col, justify="right")
        steps = "+".join(s for s, on in (("second pass", res.second_pass_kept), ("site's axes", res.axes_applied),
                                            ("remapped", res.headings_remapped),
                                            ("fitted normals", res.normals_fitted)) if on)
        table.add_row(f"{res.scores.iou:.3f}", f"{100 * res.scores.explored:.1f} %", f"{res.sim_time:.0f} s",
                      f"{res.wall_time:.0f} s", _live_final(figures), steps or "first pass", res.outcome)
        console = Console(emoji=False)
        console.print(table)
        console.print(f"map: {out} + {out.with_suffix('.pgm').name}; picture: {png}")
        if res.outcome == "collision":
            raise typer.Exit(1)


def _live_final(figures: dict) -> str:
    final = figures["final_pose_error_p95_m"]
    return f"{figures['pose_error_p95_m']:.3f} / " + ("-" if final is None else f"{final:.3f} m")


def _pct(values, q: float) -> float:
    import numpy as np

    return float(np.percentile(values, q)) if len(values) else 0.0
