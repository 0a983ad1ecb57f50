"""Keyboard teleop, pure: keys in, velocity commands out; no zenoh, no terminal, time is an argument.

The bindings are teleop_twist_keyboard's, for a differential drive (linear x, angular z):

```
   u    i    o          arrow keys: up = i, down = ",", left = j, right = l
   j    k    l          k or space: stop
   m    ,    .          q / z: speed and turn x1.1 / x0.9; w / x: speed only; e / c: turn only
```

A motion key sets a direction (dx, dth) in {-1, 0, 1}; the command is (dx * speed, dth * turn),
clipped to the robot's limits (DESIGN.md section 4: v in [0, 0.5] m/s, the vehicle drives forward
only, so the backward keys give v = 0 there; w in [-1, 1] rad/s). ``speed`` and ``turn`` start at
half the limits and stay within them.

Dead man: while keys come the command is repeated every ``period``; ``timeout`` after the last key
one zero command goes out and nothing more, until the next key (the sim then hands the robot back to
the controller, services/sim/mux.py).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

# key -> (dx, dth), as teleop_twist_keyboard's moveBindings (x, th)
MOVES: dict[str, tuple[int, int]] = {
    "i": (1, 0), "o": (1, -1), "j": (0, 1), "l": (0, -1), "u": (1, 1),
    ",": (-1, 0), ".": (-1, 1), "m": (-1, -1),
    "up": (1, 0), "down": (-1, 0), "left": (0, 1), "right": (0, -1),
}
STOPS = frozenset({"k", " "})
# key -> (speed factor, turn factor), as its speedBindings
SPEEDS: dict[str, tuple[float, float]] = {
    "q": (1.1, 1.1), "z": (0.9, 0.9), "w": (1.1, 1.0), "x": (0.9, 1.0), "e": (1.0, 1.1), "c": (1.0, 0.9),
}
QUIT = "quit"  # Ctrl-C or Ctrl-D in raw mode

_ARROWS = {b"A": "up", b"B": "down", b"C": "right", b"D": "left"}

HELP = """agv teleop: drive {robot} from the keyboard
   u    i    o        arrows work too
   j    k    l        k or space: stop
   m    ,    .        q/z: speed and turn x1.1/x0.9, w/x: speed only, e/c: turn only
limits v [{v_min:g}, {v_max:g}] m/s, w [-{w_max:g}, {w_max:g}] rad/s; no key for {timeout:g} s: stop and hand back;
Ctrl-C quits"""


@dataclass(frozen=True)
class TeleopLimits:
    """The robot's velocity limits (DESIGN.md section 4; services/sim/core.py RobotConfig)."""

    v_min: float = 0.0
    v_max: float = 0.5
    w_max: float = 1.0

    def __post_init__(self) -> None:
        for name in ("v_min", "v_max", "w_max"):
            if not math.isfinite(getattr(self, name)):
                raise ValueError(f"--{name.replace('_', '-')} must be a finite number")
        if not (self.v_min <= 0.0 < self.v_max) or not self.w_max > 0:
            raise ValueError(f"need v-min <= 0 < v-max and w-max > 0, got v [{self.v_min:g}, {self.v_max:g}], "
                             f"w-max {self.w_max:g}")


@dataclass(frozen=True)
class TeleopConfig:
    limits: TeleopLimits = TeleopLimits()
    timeout: float = 0.5  # s without a key -> one zero command, then silence (dead man)
    period: float = 0.1  # s between repeats of the command while keys come

    def __post_init__(self) -> None:
        if not (math.isfinite(self.timeout) and self.timeout > 0):
            raise ValueError(f"--timeout must be > 0 s, got {self.timeout}")
        if not (math.isfinite(self.period) and 0 < self.period <= self.timeout):
            raise ValueError(f"--period must be > 0 and at most --timeout, got {self.period}")


class KeyDecoder:
    """Bytes from a terminal (or a pipe) -> key names: one character, or up/down/left/right for the
    arrow keys' escape sequences (ESC [ A .. D, or ESC O A .. D), or ``quit`` for Ctrl-C / Ctrl-D.
    A sequence split across reads is kept until its end comes."""

    def __init__(self) -> None:
        self._buf = b""

    def feed(self, data: bytes) -> list[str]:
        buf, out = self._buf + data, []
        i = 0
        while i < len(buf):
            b = buf[i:i + 1]
            if b == b"\x1b":
                if len(buf) - i < 3:
                    if len(buf) - i == 2 and buf[i + 1:i + 2] not in (b"[", b"O"):
                        i += 1  # a lone ESC: ignored
                        continue
                    break  # wait for the rest
                if buf[i + 1:i + 2] in (b"[", b"O"):
                    key = _ARROWS.get(buf[i + 2:i + 3])
                    if key:
                        out.append(key)
                    i += 3
                else:
                    i += 1
                continue
            if b in (b"\x03", b"\x04"):
                out.append(QUIT)
            else:
                try:
                    out.append(b.decode("ascii").lower())
                except UnicodeDecodeError:
                    pass
            i += 1
        self._buf = buf[i:]
        return out


@dataclass(frozen=True)
class Command:
    v: float
    w: float
    reason: str  # "key", "repeat", "timeout" (the dead man's zero)


class TeleopCore:
    def __init__(self, cfg: TeleopConfig = TeleopConfig()) -> None:
        self.cfg = cfg
        lim = cfg.limits
        self.speed = lim.v_max / 2
        self.turn = lim.w_max / 2
        self.dx = 0
        self.dth = 0
        self.active = False  # keys came within the timeout: commands go out
        self._last_key = -math.inf
        self._last_sent = -math.inf

    def command(self) -> tuple[float, float]:
        lim = self.cfg.limits
        v = min(max(self.dx * self.speed, lim.v_min), lim.v_max)
        w = min(max(self.dth * self.turn, -lim.w_max), lim.w_max)
        return v + 0.0, w + 0.0  # no -0.0

    def key(self, key: str, now: float) -> Command | None:
        """A key at time ``now``: the command to send at once, or None for a key that is not bound."""
        if key in MOVES:
            self.dx, self.dth = MOVES[key]
        elif key in STOPS:
            self.dx = self.dth = 0
        elif key in SPEEDS:
            fs, ft = SPEEDS[key]
            lim = self.cfg.limits
            self.speed = min(self.speed * fs, lim.v_max)
            self.turn = min(self.turn * ft, lim.w_max)
        else:
            return None
        self.active = True
        self._last_key = self._last_sent = now
        return Command(*self.command(), "key")

    def tick(self, now: float) -> Command | None:
        """What to send at time ``now`` without a key: the command again every period while keys
        come, the zero command once when the dead man's timeout passes, else nothing."""
        if not self.active:
            return None
        if now - self._last_key >= self.cfg.timeout:
            self.active = False
            self.dx = self.dth = 0
            return Command(0.0, 0.0, "timeout")
        if now - self._last_sent >= self.cfg.period - 1e-9:
            self._last_sent = now
            return Command(*self.command(), "repeat")
        return None

    def next_due(self, now: float) -> float:
        """Seconds until tick has something to do (a long wait when idle)."""
        if not self.active:
            return 1.0
        return max(0.0, min(self._last_sent + self.cfg.period, self._last_key + self.cfg.timeout) - now)

    def status(self) -> str:
        v, w = self.command()
        return f"v {v:.2f} m/s  w {w:+.2f} rad/s  (speed {self.speed:.2f}, turn {self.turn:.2f})"
