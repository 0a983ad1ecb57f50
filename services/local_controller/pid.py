"""A PID waypoint tracker: heading error -> w, distance -> v (usable alone as a controller).

- w = Kp e + Ki integral(e) + Kd de/dt, with e the heading error to the target (atan2(y', x') of the
  target in the vehicle frame, eq. (1)-(2)), clipped to [-w_max, w_max];
- anti-windup by conditional integration: the integral only grows while the output is not
  saturated in the error's direction, and it is clamped to +-i_max besides;
- v = min(v_max, Kv * distance), scaled down by the heading error (full speed when aligned, zero
  beyond ``turn_in_place`` rad) so the vehicle turns before it drives.

:func:`pid_from_obs` is the same law without memory (the P terms only), vectorised over observation
rows; ODDPG uses it to rate the PID action for any replayed state (the Q-filtered BC term).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class PIDConfig:
    kp_w: float = 1.5
    ki_w: float = 0.05
    kd_w: float = 0.1
    kp_v: float = 0.8
    v_max: float = 0.5          # DESIGN.md robot limits
    w_max: float = 1.0
    i_max: float = 2.0          # integral clamp (rad s)
    turn_in_place: float = 1.2  # rad: no forward speed beyond this heading error


class PIDTracker:
    def __init__(self, cfg: PIDConfig = PIDConfig()) -> None:
        self.cfg = cfg
        self.reset()

    def reset(self) -> None:
        self.integral = 0.0
        self.prev_err: float | None = None

    def step(self, heading_err: float, distance: float, dt: float) -> tuple[float, float]:
        """One control step; returns (v, w) within the limits."""
        c = self.cfg
        deriv = 0.0 if self.prev_err is None or dt <= 0 else (heading_err - self.prev_err) / dt
        self.prev_err = heading_err
        unsat = c.kp_w * heading_err + c.ki_w * self.integral + c.kd_w * deriv
        saturated = abs(unsat) >= c.w_max and math.copysign(1.0, unsat) == math.copysign(1.0, heading_err)
        if not saturated and dt > 0:  # conditional integration (anti-windup)
            self.integral = _clip(self.integral + heading_err * dt, -c.i_max, c.i_max)
        w = c.kp_w * heading_err + c.ki_w * self.integral + c.kd_w * deriv
        w = _clip(w, -c.w_max, c.w_max)
        v = _clip(c.kp_v * distance, 0.0, c.v_max) * _align(heading_err, c.turn_in_place)
        return v, w

    def track(self, xt: float, yt: float, dt: float) -> tuple[float, float]:
        """(v, w) toward a target given in the vehicle frame (x' ahead, y' to the left)."""
        return self.step(math.atan2(yt, xt), math.hypot(xt, yt), dt)


def _clip(x: float, lo: float, hi: float) -> float:
    """float(np.clip(x, lo, hi)) for a scalar (NaN stays NaN), at a fraction of numpy's call cost."""
    return float(min(max(x, lo), hi))


def _align(err: float, limit: float) -> float:
    return max(0.0, 1.0 - abs(err) / limit)


def pid_from_obs(obs: np.ndarray, cfg: PIDConfig = PIDConfig(), target_scale: float = 1.0) -> np.ndarray:
    """The memoryless (P-only) PID action for observation rows [..., 124] -> [..., 2] (v, w)."""
    o = np.asarray(obs, np.float32)
    xt, yt = o[..., -2] * target_scale, o[..., -1] * target_scale
    err = np.arctan2(yt, xt)
    w = np.clip(cfg.kp_w * err, -cfg.w_max, cfg.w_max)
    v = np.clip(cfg.kp_v * np.hypot(xt, yt), 0.0, cfg.v_max) * np.clip(1.0 - np.abs(err) / cfg.turn_in_place, 0.0, 1.0)
    return np.stack([v, w], axis=-1).astype(np.float32)


class PIDController:
    """The PID tracker as a stand-alone local controller (no obstacle avoidance of its own)."""

    name = "pid"
    last_source = "pid"

    def __init__(self, cfg: PIDConfig = PIDConfig()) -> None:
        self.tracker = PIDTracker(cfg)

    def reset(self) -> None:
        self.tracker.reset()

    def act(self, inp) -> tuple[float, float]:
        return self.tracker.track(inp.target[0], inp.target[1], inp.dt)
