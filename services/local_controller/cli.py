"""`agv controller`: the local controller node."""

from __future__ import annotations

from typing import Annotated

import typer

from services.cliutil import PoseSourceOpt, ZenohArgs, fail, pose_source_option, zenoh_block
from services.local_controller.core import CONTROLLERS


def register(app: typer.Typer) -> None:
    @app.command("controller")
    @zenoh_block()
    def controller(
        algo: Annotated[str, typer.Option(help=" | ".join(CONTROLLERS))] = "oddpg",
        weights: Annotated[str | None, typer.Option(help="safetensors file (default: the shipped weights)")] = None,
        safety_min: Annotated[float, typer.Option(help="hard minimum beam (m) under which v is forced to 0")] = 0.25,
        no_safety_stop: Annotated[bool, typer.Option("--no-safety-stop", help="disable the run-time safety stop")] = False,
        d_wp: Annotated[float, typer.Option(help="switch to the next waypoint within this distance (m)")] = 0.4,
        d_goal: Annotated[float, typer.Option(help="goal reached within this distance (m)")] = 0.25,
        no_progress_s: Annotated[float, typer.Option(help="blocked after this long without progress (s)")] = 10.0,
        scan_timeout: Annotated[float, typer.Option(help="zero command after this long without a scan (s)")] = 0.5,
        lockstep: Annotated[bool, typer.Option("--lockstep", help="hold scans while there is no path (with agv sim --clock lockstep)")] = False,
        pose_source: PoseSourceOpt = "odom",
        zenoh: ZenohArgs = ZenohArgs(),
    ) -> None:
        """Run the local controller: laser_scan + odom + waypoints -> cmd_vel, nav_status, replan."""
        pose_source_option(pose_source)
        if algo not in CONTROLLERS:
            fail(f"--algo must be one of {', '.join(CONTROLLERS)}, got {algo!r}")
        if min(safety_min, d_wp, d_goal, no_progress_s, scan_timeout) <= 0:
            fail("--safety-min, --d-wp, --d-goal, --no-progress-s and --scan-timeout must be positive")
        opts = zenoh.options()
        keys = zenoh.keys()
        from services.local_controller.core import make_controller
        from services.local_controller.follower import FollowerConfig
        from services.local_controller.node import ControllerNode, ControllerNodeConfig

        zenoh.setup_logging()
        from services.cliutil import weights_mismatch

        if msg := weights_mismatch(weights, "controller", algo):
            fail(msg)
        try:
            ctrl = make_controller(algo, weights)
        except ValueError as e:
            fail(str(e))
        fcfg = FollowerConfig(d_wp=d_wp, d_goal=d_goal, safety_stop=not no_safety_stop, safety_min=safety_min,
                              no_progress_s=no_progress_s)
        node = ControllerNode(ctrl, opts, keys, ControllerNodeConfig(scan_timeout=scan_timeout, follower=fcfg,
                                                                       lockstep=lockstep, pose_source=pose_source))
        import gc

        # torch, the weights and zenoh leave ~300k long-lived objects: frozen, the collector's older
        # generations no longer walk them between scans (a full pass over them took ~0.1-0.4 s)
        gc.collect()
        gc.freeze()
        try:
            node.spin()
        finally:
            node.close()
