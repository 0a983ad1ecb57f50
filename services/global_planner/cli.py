"""`agv planner` (the service), DESIGN.md section 5.

`agv plan` (one plan as JSON) needs a world rasterised by the sim, so it lives where services are
composed (services/stack/plan_cli.py), and `agv plan-figures` with training (services/trainer/cli.py):
the planner's CLI imports neither the sim nor the trainer. The option types and helpers below are
shared with `agv plan`.
"""

from __future__ import annotations

from typing import Annotated

import typer

from services.cliutil import PoseSourceOpt, ZenohArgs, fail, pose_source_option, zenoh_block

AlgoOpt = Annotated[str, typer.Option("--algo", help="planner name from the registry (services/global_planner/core.py "
                                                    "REGISTRY: sac, sac-policy, descent, sac-paper, astar, ...; "
                                                    "an unknown name lists them)")]
WeightsOpt = Annotated[str | None, typer.Option("--weights", help="safetensors weights (default: the shipped ones)")]
TriesOpt = Annotated[int, typer.Option("--tries", help="policy rollouts before the A* fallback")]
NoFallbackOpt = Annotated[bool, typer.Option("--no-fallback", help="report no_path instead of falling back to A*")]


def planner_config(tries: int, no_fallback: bool, **kw):
    from services.global_planner.core import PlannerConfig

    if tries < 1:
        fail("--tries must be at least 1")
    for k, v in kw.items():
        if v < 0:
            fail(f"--{k.replace('_', '-')} must not be negative")
    return PlannerConfig(tries=tries, fallback=not no_fallback, **kw)


def make_or_fail(algo: str, weights: str | None, cfg):
    from services.global_planner.core import make_planner

    try:
        return make_planner(algo, weights, cfg)
    except ValueError as e:
        fail(str(e))


def register(app: typer.Typer) -> None:
    @app.command("planner")
    @zenoh_block()
    def planner(
        algo: AlgoOpt = "sac",
        weights: WeightsOpt = None,
        tries: TriesOpt = 5,
        no_fallback: NoFallbackOpt = False,
        obstacle_ttl: Annotated[float, typer.Option(help="seconds a reported obstacle stays in the cost map")] = 10.0,
        obstacle_radius: Annotated[float, typer.Option(help="metres blocked around each reported point")] = 0.15,
        robot_radius: Annotated[float, typer.Option()] = 0.2,
        margin: Annotated[float, typer.Option(help="inflation beyond the robot radius")] = 0.15,
        pose_source: PoseSourceOpt = "odom",
        zenoh: ZenohArgs = ZenohArgs(),
    ) -> None:
        """Global planner service: map + goal + odom + replan in, waypoints + nav_status out."""
        pose_source_option(pose_source)
        from services.global_planner.core import GlobalPlannerCore
        from services.global_planner.node import PlannerNode

        zenoh.setup_logging()
        cfg = planner_config(tries, no_fallback, obstacle_ttl=obstacle_ttl, obstacle_radius=obstacle_radius,
                              robot_radius=robot_radius, margin=margin)
        core = GlobalPlannerCore(make_or_fail(algo, weights, cfg), cfg)
        opts, keys = zenoh.options(), zenoh.keys()
        try:
            node = PlannerNode(core, opts, keys, pose_source=pose_source)
        except Exception as e:  # zenoh could not open (port in use, bad config)
            fail(f"cannot start the planner: {e}")
        try:
            node.spin()
        finally:
            node.close()
