"""The teleop node: keys from a terminal (raw mode) or a pipe -> Twists (source "teleop") on cmd_vel.

One thread does everything: it waits on the key file descriptor with ``select`` for at most the time
until the core's next repeat or dead-man timeout, feeds the bytes to the core and publishes what the
core says. The only zenoh callback (odometry) stores the newest stamp, so the Twists carry sim time.
At the end (Ctrl-C, end of input, a signal) a robot still being driven gets one zero Twist; at the
end of piped input the node first waits for the dead man's stop, so a script's last key is held for
``timeout`` like a typed one.
"""

from __future__ import annotations

import logging
import os
import select
import sys
import time
from collections.abc import Callable

from common.keys import Keys
from common.messages import Odometry, Twist
from common.node import Node
from common.transport import QoS, ZenohOptions
from services.teleop.core import QUIT, Command, KeyDecoder, TeleopConfig, TeleopCore

log = logging.getLogger("agv.teleop")
SOURCE = "teleop"  # common.messages.TWIST_SOURCES (Twist v3)


class TeleopNode:
    def __init__(self, opts: ZenohOptions = ZenohOptions(), keys: Keys = Keys(), cfg: TeleopConfig = TeleopConfig(),
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.core = TeleopCore(cfg)
        self.decoder = KeyDecoder()
        self.clock = clock
        self.node = Node("teleop", opts, keys)
        self.node.serve_robot(keys.robot)
        self.cmd = self.node.publisher(keys.cmd_vel, Twist, QoS.COMMAND)
        self._stamp = 0.0  # the newest odometry stamp (sim time); 0 until one comes
        self.node.subscribe(keys.odom, Odometry, self._on_odom, QoS.SENSOR)
        self.sent = 0
        self.on_command: Callable[[Command], None] | None = None  # the CLI's status line

    def _on_odom(self, msg: Odometry, _key: str) -> None:
        self._stamp = msg.stamp  # a float store: nothing else happens here

    def _send(self, c: Command) -> None:
        self.cmd.put(Twist(stamp=self._stamp, v=c.v, w=c.w, seq=-1, source=SOURCE))
        self.sent += 1
        if self.on_command is not None:
            self.on_command(c)

    def run(self, fd: int) -> None:
        """Read keys from ``fd`` until Ctrl-C, end of input or a stop signal."""
        self.node.install_signal_handlers()
        self.cmd.wait_matched(2.0)  # the sim's subscription, so the first key is not lost
        eof = False
        while not self.node.stop_event.is_set():
            now = self.clock()
            if eof and not self.core.active:
                break
            wait = self.core.next_due(now)
            ready = [] if eof else select.select([fd], [], [], min(wait, 0.2))[0]
            if eof:
                self.node.stop_event.wait(min(wait, 0.2))
            now = self.clock()
            if ready:
                data = os.read(fd, 1024)
                if not data:
                    eof = True
                for k in self.decoder.feed(data):
                    if k == QUIT:
                        self.node.stop_event.set()
                        break
                    c = self.core.key(k, now)
                    if c is not None:
                        self._send(c)
            c = self.core.tick(self.clock())
            if c is not None:
                self._send(c)
        if self.core.active:  # quitting while driving: stop the robot
            self.core.active = False
            self._send(Command(0.0, 0.0, "quit"))

    def close(self) -> None:
        self.node.close()


def run_keys(node: TeleopNode, stdin=None) -> None:
    """Run on the terminal in raw mode (restored after), or on piped input as it is."""
    stdin = stdin or sys.stdin
    fd = stdin.fileno()
    if not os.isatty(fd):
        node.run(fd)
        return
    import termios
    import tty

    saved = termios.tcgetattr(fd)
    try:
        tty.setraw(fd, termios.TCSANOW)  # Ctrl-C arrives as a byte (the core's QUIT), not as SIGINT;
        # TCSANOW, not setraw's TCSAFLUSH: keys typed while the node started are kept
        node.run(fd)
    finally:
        termios.tcsetattr(fd, termios.TCSADRAIN, saved)
