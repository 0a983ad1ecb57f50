"""The dynamic window approach (Fox, Burgard, Thrun 1997): the classical baseline the paper argues against.

Each step: the window of (v, w) reachable within one control period under the acceleration limits,
intersected with the robot limits, is sampled on a grid; each pair is rolled out at constant (v, w)
for ``horizon`` seconds; pairs whose arc passes within ``robot_radius`` of a laser hit are dropped
(or whose stopping distance exceeds the clearance), the rest are scored by

    alpha * heading(end point toward the target) + beta * clearance + gamma * v

(each term normalised over the window) and the best is executed. All geometry is in the vehicle
frame, from the current scan, so the planner needs no map.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from services.local_controller.core import V_LIMITS, W_LIMITS, ControlInput, clip_command


@dataclass(frozen=True)
class DWAConfig:
    a_v: float = 1.0            # m/s^2
    a_w: float = 3.0            # rad/s^2
    n_v: int = 6
    n_w: int = 11
    horizon: float = 2.0        # s
    sim_dt: float = 0.2
    robot_radius: float = 0.2
    margin: float = 0.15        # extra clearance kept (the env counts d <= 0.3 m from the centre as risk)
    alpha: float = 0.8          # heading
    beta: float = 0.2           # clearance
    gamma: float = 0.2          # speed
    clearance_cap: float = 1.5  # clearance counts up to this distance
    consider_range: float = 3.0  # laser hits farther than this are ignored
    beam_stride: int = 2        # every 2nd beam (1 degree: 5 cm gaps at 3 m, well under the robot)
    goal_slowdown: float = 0.6  # m: cap v near the target


class DWAController:
    name = "dwa"
    last_source = "planner"  # a classical local planner: neither a learned policy nor the PID

    def __init__(self, cfg: DWAConfig = DWAConfig()) -> None:
        self.cfg = cfg

    def reset(self) -> None:
        pass

    def window(self, v: float, w: float, dt: float) -> tuple[np.ndarray, np.ndarray]:
        c = self.cfg
        vs = np.linspace(max(V_LIMITS[0], v - c.a_v * dt), min(V_LIMITS[1], v + c.a_v * dt), c.n_v)
        ws = np.linspace(max(W_LIMITS[0], w - c.a_w * dt), min(W_LIMITS[1], w + c.a_w * dt), c.n_w)
        vv, ww = np.meshgrid(vs, ws, indexing="ij")
        return vv.ravel(), ww.ravel()

    def rollout(self, v: np.ndarray, w: np.ndarray) -> np.ndarray:
        """Poses [n, k, 3] along constant-(v, w) arcs from the origin (vehicle frame)."""
        c = self.cfg
        t = np.arange(1, int(round(c.horizon / c.sim_dt)) + 1) * c.sim_dt
        th = w[:, None] * t[None, :]
        small = np.abs(w) < 1e-6
        ws = np.where(small, 1.0, w)[:, None]
        x = np.where(small[:, None], v[:, None] * t, v[:, None] / ws * np.sin(th))
        y = np.where(small[:, None], 0.0, v[:, None] / ws * (1.0 - np.cos(th)))
        return np.stack([x, y, th], axis=-1)

    def act(self, inp: ControlInput) -> tuple[float, float]:
        c = self.cfg
        v, w = self.window(inp.v, inp.w, inp.dt)
        poses = self.rollout(v, w)
        pts = inp.scan_points()[::c.beam_stride]
        pts = pts[np.hypot(pts[:, 0], pts[:, 1]) < c.consider_range]
        if len(pts):  # min squared distance arc-point, via |p|^2 - 2 p.q + |q|^2 (one matrix product)
            xy = poses[:, :, :2].reshape(-1, 2)
            d2 = (xy * xy).sum(1)[:, None] - 2.0 * xy @ pts.T + (pts * pts).sum(1)[None, :]
            d = np.sqrt(np.maximum(d2.min(axis=1), 0.0)).reshape(len(v), -1).min(axis=1)
        else:
            d = np.full(len(v), np.inf)
        clear = d - c.robot_radius - c.margin
        stop_dist = v * v / (2 * c.a_v)
        ok = (clear > 0) & (stop_dist < np.maximum(clear, 0) + 1e-9)
        if not ok.any():  # nothing safe: turn in place toward open space
            return clip_command(0.0, math.copysign(W_LIMITS[1], inp.target[1] or 1.0))
        tx, ty = inp.target
        end = poses[:, -1]
        bearing = np.arctan2(ty - end[:, 1], tx - end[:, 0]) - end[:, 2]
        heading = 1.0 - np.abs(np.arctan2(np.sin(bearing), np.cos(bearing))) / math.pi
        clearance = np.minimum(clear, c.clearance_cap) / c.clearance_cap
        dist = math.hypot(tx, ty)
        speed = v / V_LIMITS[1]
        if dist < c.goal_slowdown:  # don't overshoot the target
            speed = 1.0 - np.abs(v - V_LIMITS[1] * dist / c.goal_slowdown) / V_LIMITS[1]
        score = c.alpha * heading + c.beta * clearance + c.gamma * speed
        score[~ok] = -np.inf
        i = int(np.argmax(score))
        return clip_command(float(v[i]), float(w[i]))
