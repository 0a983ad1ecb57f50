"""`agv mapper`: the mapping node (laser_scan + odom -> map, pose)."""

from __future__ import annotations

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
        from services.mapper.core import MapperConfig
        from services.mapper.node import MapperNode, MapperNodeConfig

        cfg = MapperNodeConfig(map_period=map_period, mapper=MapperConfig(resolution=resolution))
        try:
            node = MapperNode(opts, keys, cfg)
        except Exception as e:  # zenoh could not open (port in use, bad config)
            fail(f"cannot start the mapper: {e}")
        node.mapper.match_scans = not no_matching
        try:
            node.spin()
        finally:
            node.close()
