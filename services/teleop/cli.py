"""`agv teleop`: drive a robot from the keyboard, with limits and a dead-man timeout."""

from __future__ import annotations

import sys
from typing import Annotated

import typer

from services.cliutil import ZenohArgs, fail, zenoh_block


@zenoh_block()
def teleop(
    timeout: Annotated[float, typer.Option("--timeout", help="dead man: no key for this many s -> one zero Twist, "
                                                             "then none (the controller drives again)")] = 0.5,
    v_max: Annotated[float, typer.Option("--v-max", help="m/s: the robot's forward limit")] = 0.5,
    v_min: Annotated[float, typer.Option("--v-min", help="m/s: the robot's backward limit (0: forward only)")] = 0.0,
    w_max: Annotated[float, typer.Option("--w-max", help="rad/s: the robot's turn limit")] = 1.0,
    zenoh: ZenohArgs = ZenohArgs(),
) -> None:
    """Keyboard drive as teleop_twist_keyboard (i j k l u o m , . and the arrows; q/z speed).
    Reads a terminal in raw mode, or piped keys. Its Twists take the robot over from the controller
    while they come; the sim hands it back --timeout after the last key (see README, Teleop)."""
    from services.teleop.core import HELP, TeleopConfig, TeleopLimits

    keys = zenoh.keys()
    try:
        cfg = TeleopConfig(TeleopLimits(v_min=v_min, v_max=v_max, w_max=w_max), timeout=timeout,
                           period=min(0.1, timeout))
    except ValueError as e:
        fail(str(e))
    opts = zenoh.options()
    zenoh.setup_logging()
    from services.teleop.node import TeleopNode, run_keys

    try:
        node = TeleopNode(opts, keys, cfg)
    except Exception as e:  # zenoh could not open (port in use, bad config)
        fail(f"cannot start teleop: {e}")
    tty = sys.stdin.isatty()
    lim = cfg.limits
    print(HELP.format(robot=keys.robot, v_min=lim.v_min, v_max=lim.v_max, w_max=lim.w_max, timeout=timeout)
          .replace("\n", "\r\n" if tty else "\n"), file=sys.stderr)
    if tty:
        def show(c) -> None:
            state = "stopped (dead man)" if c.reason in ("timeout", "quit") else node.core.status()
            print(f"\r\x1b[K{state}", end="", file=sys.stderr, flush=True)
        node.on_command = show
    try:
        run_keys(node)
    finally:
        node.close()
        if tty:
            print("\r", file=sys.stderr)
    print(f"agv teleop: {node.sent} Twists sent to {keys.cmd_vel}", file=sys.stderr)


def register(app: typer.Typer) -> None:
    app.command("teleop")(teleop)
