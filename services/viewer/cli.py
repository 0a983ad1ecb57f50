"""`agv view`: the stack live in Foxglove (a WebSocket server on 127.0.0.1, Foxglove's own schemas)."""

from __future__ import annotations

import sys
from typing import Annotated

import typer

from services.cliutil import ZenohArgs, fail, zenoh_block

DEFAULT_PORT = 8765  # Foxglove's default (services.viewer.node.DEFAULT_PORT)


def parse_robots(text: str | None) -> tuple[str, ...]:
    """``r0,r1`` -> ('r0', 'r1'); a bad name is one line and exit 2."""
    from common.keys import check_chunk

    if not text:
        return ()
    try:
        names = tuple(check_chunk(r.strip(), "robot") for r in text.split(","))
    except ValueError as e:
        fail(f"--robots: {e}")
    if len(set(names)) != len(names):
        fail(f"--robots names a robot twice: {text!r}")
    return names


@zenoh_block(without=("robot",))
def view(
    port: Annotated[int, typer.Option("--port", help="WebSocket port on 127.0.0.1 (0: any free port)")] = DEFAULT_PORT,
    robots: Annotated[str | None, typer.Option("--robots", help="robots to show, as 'r0,r1' (default: every "
                                                                "robot of the namespace)")] = None,
    layout_out: Annotated[str | None, typer.Option("--layout-out", metavar="FILE", help="write the Foxglove layout "
                                                   "(3D panel with every topic; for --robots, default r0) and exit")] = None,
    movers: Annotated[bool, typer.Option("--movers/--no-movers", help="track movers in the scans "
                                                                      "(/<robot>/movers)")] = True,
    zenoh: ZenohArgs = ZenohArgs(),
) -> None:
    """Serve the stack to Foxglove: map (Grid), each robot's scan, pose, tf tree (map -> odom -> base_link),
    plan, waypoint, goal, tracked movers with predicted paths (SceneUpdate) and NavStatus (JSON). In
    Foxglove: Open connection -> Foxglove WebSocket -> ws://127.0.0.1:8765; the layout is
    services/viewer/layout.json (or --layout-out FILE)."""
    names = parse_robots(robots)
    if layout_out is not None:
        from services.viewer.layout import DEFAULT_ROBOTS, layout_json

        try:
            with open(layout_out, "w") as f:
                f.write(layout_json(names or DEFAULT_ROBOTS))
        except OSError as e:
            fail(f"{layout_out}: cannot write: {e.strerror or e}")
        print(f"wrote the Foxglove layout for {', '.join(names or DEFAULT_ROBOTS)} to {layout_out} "
              "(Foxglove: Layouts -> Import from file)", file=sys.stderr)
        return
    if not 0 <= port <= 65535:
        fail(f"--port must be 0..65535, not {port}")
    zenoh.setup_logging()
    zenoh.keys()
    opts = zenoh.options()
    from services.viewer.node import ViewerNode

    try:
        node = ViewerNode(opts, zenoh.ns, port, names, track_movers=movers)
    except Exception as e:  # the port is taken, or zenoh could not open
        fail(f"cannot start the view on 127.0.0.1:{port}: {' '.join(str(e).split())}")
    print(f"agv view: Foxglove WebSocket at {node.url} (robots: {', '.join(names) or 'all'}; "
          f"layout: services/viewer/layout.json)", file=sys.stderr, flush=True)
    try:
        node.run()
    finally:
        node.close()


def register(app: typer.Typer) -> None:
    app.command(name="view")(view)
