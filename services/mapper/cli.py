"""`agv mapper`: the mapping node (laser_scan + odom -> map, pose)."""

from __future__ import annotations

import math
from typing import Annotated

import typer

from services.cliutil import ZenohArgs, fail, zenoh_block


def register(app: typer.Typer) -> None:
    @app.command("mapper")
    @zenoh_block()
    def mapper(
        map_period: Annotated[float, typer.Option(help="seconds between map publications")] = 1.0,
        resolution: Annotated[float, typer.Option(help="map cell size (m)")] = 0.05,
        no_matching: Annotated[bool, typer.Option("--no-matching", help="map at the odometry pose (no scan matching)")] = False,
        zenoh: ZenohArgs = ZenohArgs(),
    ) -> None:
        """Build an occupancy grid from laser_scan + odom, correcting the odometry's drift by scan
        matching: publishes the map on {ns}/map (latched) and the corrected pose on {ns}/{robot}/pose."""
        if not map_period > 0:
            fail(f"--map-period must be positive, got {map_period}")
        if not 0.01 <= resolution <= 1.0:
            fail(f"--resolution must be within 0.01..1 m, got {resolution}")
        opts = zenoh.options()
        keys = zenoh.keys()
        zenoh.setup_logging()
        from dataclasses import replace

        from services.mapper.node import NODE_MAPPER, MapperNode, MapperNodeConfig

        cfg = MapperNodeConfig(map_period=map_period, mapper=replace(NODE_MAPPER, resolution=resolution))
        try:
            node = MapperNode(opts, keys, cfg)
        except Exception as e:  # zenoh could not open (port in use, bad config)
            fail(f"cannot start the mapper: {e}")
        node.mapper.match_scans = not no_matching
        try:
            node.spin()
        finally:
            node.close()

    @app.command("localize")
    @zenoh_block()
    def localize(
        map_yaml: Annotated[str, typer.Option("--map", help="the map to localise on: a map_server YAML (agv map's)")],
        initial_pose: Annotated[tuple[float, float, float] | None, typer.Option(
            "--initial-pose", metavar="X Y THETA", help="where the robot starts, in the map (m, m, rad); "
            "without it, global localisation from a uniform spread over the map")] = None,
        serve_map: Annotated[bool, typer.Option("--serve-map/--no-serve-map", help="also serve the map on {ns}/map "
                                                "(latched), as map_server does")] = True,
        seed: Annotated[int, typer.Option(help="seed of the particle filter")] = 0,
        zenoh: ZenohArgs = ZenohArgs(),
    ) -> None:
        """Localise on a known map from laser_scan + odom: publishes the pose on {ns}/{robot}/pose
        (a PoseEstimate, map frame, with its covariance) and serves the map on {ns}/map."""
        from common.grid import load_map_server

        try:
            grid = load_map_server(map_yaml)
        except (ValueError, OSError) as e:
            fail(f"--map: {e}")
        if initial_pose is not None:
            x, y, th = initial_pose
            if not all(math.isfinite(v) for v in initial_pose):
                fail(f"--initial-pose must be finite numbers, got {initial_pose}")
            r, c = grid.world_to_cell(x, y)
            if not grid.in_bounds(r, c):
                fail(f"--initial-pose ({x}, {y}) is outside the map")
        opts = zenoh.options()
        keys = zenoh.keys()
        zenoh.setup_logging()
        from services.mapper.node import LocalizerNode

        try:
            node = LocalizerNode(grid, opts, keys, initial=initial_pose, publish_map=serve_map, seed=seed)
        except Exception as e:  # zenoh could not open (port in use, bad config)
            fail(f"cannot start the localizer: {e}")
        try:
            node.spin()
        finally:
            node.close()
