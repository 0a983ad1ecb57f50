"""`agv ros2`: bridge one robot of the stack to ROS 2 (rmw_zenoh's keys, CDR) both ways."""

from __future__ import annotations

import os
import sys
from typing import Annotated

import typer

from services.cliutil import ZenohArgs, fail, zenoh_block


def _default_domain() -> int:
    raw = os.environ.get("ROS_DOMAIN_ID", "").strip()
    return int(raw) if raw.isdigit() else 0


@zenoh_block()
def ros2(
    domain_id: Annotated[int | None, typer.Option("--domain-id", help="ROS_DOMAIN_ID of the ROS 2 side "
                                                                      "(default $ROS_DOMAIN_ID, else 0)")] = None,
    ros_namespace: Annotated[str, typer.Option("--ros-namespace", help="ROS namespace of the topics and the node "
                                                                       "('/' or like '/robot1')")] = "/",
    node_name: Annotated[str, typer.Option("--node-name", help="the bridge's ROS 2 node name")] = "agv_bridge",
    zenoh: ZenohArgs = ZenohArgs(),
) -> None:
    """ROS 2 over zenoh, as rmw_zenoh (Jazzy 0.2.4+) speaks it: /scan /odom /map /plan /tf /clock out,
    /cmd_vel and /goal_pose in, with the liveliness tokens `ros2 topic list` reads. Point a ROS 2
    machine (RMW_IMPLEMENTATION=rmw_zenoh_cpp) at the same zenoh router."""
    from common import rmw_zenoh as rz

    domain = _default_domain() if domain_id is None else domain_id
    if not 0 <= domain <= 232:
        fail(f"--domain-id must be 0..232 (ROS 2's domain ids), not {domain}")
    try:
        rz.check_namespace(ros_namespace)
        rz.check_node_name(node_name)
    except ValueError as e:
        fail(str(e))
    zenoh.setup_logging()
    keys = zenoh.keys()
    opts = zenoh.options()
    from services.ros2.node import Ros2Bridge

    try:
        bridge = Ros2Bridge(opts, keys, domain, ros_namespace, node_name)
    except Exception as e:  # zenoh could not open (a bad --connect or --zenoh-config)
        fail(f"cannot start the ROS 2 bridge: {e}")
    names = ", ".join(f"{rz.fully_qualified(t, ros_namespace)}" for t in bridge.ros_keys)
    print(f"ros2 bridge of {keys.ns}/{keys.robot} on ROS_DOMAIN_ID {domain}: {names}", file=sys.stderr, flush=True)
    try:
        bridge.run()
    finally:
        bridge.close()


def register(app: typer.Typer) -> None:
    app.command(name="ros2")(ros2)
