"""`agv sim`: run the simulator node (pybullet is imported inside the command, so `agv --help` is fast)."""

from __future__ import annotations

from typing import Annotated

import typer

from services.cliutil import ZenohArgs, fail, zenoh_block


@zenoh_block()
def sim(
    world: Annotated[str, typer.Option("--world", "-w", help="shipped world name, a TOML path, gen:FAMILY[:seed=N][:key=value...], or a map_server YAML")] = "arena",
    robots: Annotated[str | None, typer.Option("--robots", help="several robots in one world: r0,r1,...")] = None,
    clock: Annotated[str, typer.Option("--clock", help="realtime or lockstep")] = "realtime",
    rtf: Annotated[float, typer.Option("--rtf", help="real-time factor (realtime clock)")] = 1.0,
    seed: Annotated[int, typer.Option("--seed", help="seed of the lidar noise")] = 0,
    duration: Annotated[float, typer.Option("--duration", help="stop after this many s of sim time (0 = never)")] = 0.0,
    noise: Annotated[float, typer.Option("--lidar-noise", help="std of the range noise (m)")] = 0.01,
    dropout: Annotated[float, typer.Option("--lidar-dropout", help="probability of a dropped beam")] = 0.005,
    bias: Annotated[float, typer.Option(
        "--lidar-bias", help="range bias bound (m): each reset adds one bias drawn in [-b, b] to every return")] = 0.0,
    lidar: Annotated[str, typer.Option("--lidar", help="lidar caster: fast (the exact 2-D cast) or pybullet (rayTestBatch)")] = "fast",
    odom_vel_error: Annotated[float, typer.Option(
        "--odom-vel-error", help="odometry noise: std of the per-step relative error on v and w (0.02 = 2%; 0 = off)")] = 0.0,
    odom_drift: Annotated[float, typer.Option(
        "--odom-drift", help="odometry noise: heading drift in rad/s, sign drawn per reset (0.0087 = 0.5 deg/s; 0 = off); "
                             "with odometry noise the true pose goes out on {ns}/{robot}/ground_truth")] = 0.0,
    serve_map: Annotated[bool, typer.Option("--map/--no-map", help="serve the world's raster on {ns}/map (leave "
                                            "it to agv localize --map when the stack drives on a built map)")] = True,
    list_worlds: Annotated[bool, typer.Option("--list-worlds", help="print the shipped worlds and exit")] = False,
    snapshot: Annotated[str | None, typer.Option("--snapshot", help="write a top view of the world to this PNG and exit")] = None,
    zenoh: ZenohArgs = ZenohArgs(),
) -> None:
    """Simulate a world in pybullet: odom, laser_scan, map, cmd_vel and sim/reset over zenoh."""
    from services.sim import world as worlds

    if list_worlds:
        for name in worlds.list_worlds():
            print(name)
        return
    names = [r.strip() for r in robots.split(",")] if robots else [zenoh.robot]
    for r in names:
        zenoh.keys(r)
    if len(set(names)) != len(names):
        fail(f"--robots has a name twice: {robots}")
    if not 0.0 <= dropout <= 1.0 or noise < 0 or not 0.0 <= bias <= 1.0:
        fail("--lidar-noise must be >= 0, --lidar-dropout in [0, 1] and --lidar-bias in [0, 1]")
    if lidar not in ("fast", "pybullet"):  # core.LIDAR_CASTERS, without importing the sim for a usage error
        fail(f"--lidar must be fast or pybullet, got {lidar!r}")
    opts = zenoh.options()  # a bad --zenoh-config is one line, before pybullet prints its build time
    try:
        w = worlds.load_world(world)
    except worlds.WorldError as e:
        fail(str(e))
    if snapshot:
        from services.sim.render import world_png

        try:
            world_png(w, snapshot, len(names))
        except OSError as e:
            fail(f"{snapshot}: cannot write: {e.strerror}")
        print(snapshot)
        return
    from services.sim.core import LidarConfig, OdomNoiseConfig
    from services.sim.node import SimNode, SimNodeConfig

    try:
        cfg = SimNodeConfig(clock=clock, rtf=rtf, seed=seed, duration=duration, serve_map=serve_map)
        odom_noise = OdomNoiseConfig(velocity_error=odom_vel_error, heading_drift=odom_drift)
    except ValueError as e:
        fail(str(e))
    zenoh.setup_logging()
    try:
        node = SimNode(w, names, cfg, opts, zenoh.ns, lidar=LidarConfig(noise_std=noise, dropout=dropout, caster=lidar,
                                                                  range_bias=bias),
                       odom_noise=odom_noise)
    except ValueError as e:
        fail(str(e))
    except Exception as e:  # zenoh could not open (port in use, bad config)
        fail(f"cannot start the sim: {e}")
    try:
        node.run()
    finally:
        node.close()


def register(app: typer.Typer) -> None:
    app.command("sim")(sim)
