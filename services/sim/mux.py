"""Which velocity command drives a robot: teleop takes over, then hands back (as ROS's twist_mux).

Pure: no zenoh, the time is an argument. The sim is the one place where every command for a robot
meets, so it arbitrates there, with no race between publishers and nothing asked of the controller:

- a Twist whose ``source`` is ``"teleop"`` (`agv teleop`) takes the robot for ``hold`` seconds of
  wall time from its arrival; the controller's Twists that come meanwhile are dropped (counted);
- `agv teleop` repeats its command every 0.1 s while keys come, and on its dead-man timeout sends one
  zero Twist and goes quiet, so the robot stops, and ``hold`` later the controller's commands drive
  again (the hand-back);
- in lockstep the sim still steps on the controller's answer to each scan (the controller keeps
  running and its follower keeps its goal), but applies the teleop command in its place.
"""

from __future__ import annotations

from dataclasses import dataclass, field

TELEOP = "teleop"  # common.messages.TWIST_SOURCES (Twist v3)
TELEOP_HOLD = 0.5  # s: longer than agv teleop's repeat period (0.1 s)


@dataclass
class CommandMux:
    hold: float = TELEOP_HOLD
    _teleop: dict[str, tuple[float, float, float]] = field(default_factory=dict)  # robot -> (v, w, wall t)
    overridden: int = 0  # commands of other sources dropped while teleop held the robot

    def __post_init__(self) -> None:
        if not self.hold > 0:
            raise ValueError(f"teleop hold must be > 0 s, got {self.hold}")

    def offer(self, robot: str, source: str, v: float, w: float, now: float) -> bool:
        """A command arrived at wall time ``now``: True when it is to be applied. A teleop one always
        is (and holds the robot); another while teleop holds the robot is not (counted)."""
        if source == TELEOP:
            self._teleop[robot] = (float(v), float(w), float(now))
            return True
        if self.active(robot, now):
            self.overridden += 1
            return False
        return True

    def active(self, robot: str, now: float) -> bool:
        """True while the robot's last teleop command is at most ``hold`` old."""
        t = self._teleop.get(robot)
        if t is None:
            return False
        if now - t[2] <= self.hold:
            return True
        del self._teleop[robot]  # handed back
        return False

    def select(self, robot: str, cmd: tuple[float, float], now: float) -> tuple[float, float]:
        """Lockstep: the command to step with, the teleop one while it holds the robot, else ``cmd``
        (the controller's answer to the scan)."""
        if self.active(robot, now):
            self.overridden += 1
            t = self._teleop[robot]
            return t[0], t[1]
        return cmd

    def reset(self, robot: str | None = None) -> None:
        """A sim reset: teleop lets go (of one robot, or all)."""
        if robot is None:
            self._teleop.clear()
        else:
            self._teleop.pop(robot, None)
