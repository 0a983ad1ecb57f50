"""A scripted drive for localisation checks: ahead at 0.3 m/s, turning on the spot for 1-3 s
whenever something is within 0.8 m in the front +-45 degrees. In lockstep with a SimCore, with
odometry noise; each step hands the latest odometry and scan to a localiser and yields its estimate
next to the sim's true pose (which no localiser sees)."""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass

import numpy as np

from services.mapper.core import Estimate

Localise = Callable[[float, tuple[float, float, float], np.ndarray, np.ndarray, float], Estimate]


@dataclass
class DriveStep:
    estimate: Estimate
    truth: tuple[float, float, float]
    seconds: float          # wall time the localiser took on this scan
    collided: bool


def wander(world: str, seed: int, steps: int, make_localiser: Callable[[object], Localise],
           velocity_error: float = 0.02, heading_drift_deg_s: float = 0.5) -> Iterator[DriveStep]:
    """``make_localiser(core)`` gets the SimCore (for its map) and returns ``update(stamp, odom,
    ranges, angles, range_min) -> Estimate``."""
    from services.sim.core import OdomNoiseConfig, SimCore, SimRunner

    core = SimCore(world, odom_noise=OdomNoiseConfig(velocity_error, math.radians(heading_drift_deg_s)))
    try:
        update = make_localiser(core)
        run = SimRunner(core)
        out = run.reset(seed=seed)
        rng, turn = np.random.default_rng(seed), 0
        for _ in range(steps):
            odom = [m for _, m in out if m.__class__.__name__ == "Odometry"][-1]
            scan = [m for _, m in out if m.__class__.__name__ == "LaserScan"][-1]
            ranges = np.asarray(scan.ranges, np.float64)
            angles = scan.angle_min + scan.angle_increment * np.arange(len(ranges))
            t0 = time.perf_counter()
            est = update(odom.stamp, (odom.x, odom.y, odom.theta), ranges, angles, scan.range_min)
            dt = time.perf_counter() - t0
            gt = core.ground_truth()
            yield DriveStep(est, (gt.x, gt.y, gt.theta), dt, bool(core.state().collided))
            front = np.nan_to_num(ranges, nan=10.0, posinf=10.0)[len(ranges) // 4: 3 * len(ranges) // 4]
            if turn == 0 and front.min() < 0.8:
                turn = int(rng.integers(10, 30))
            v, w = (0.0, 0.6) if turn else (0.3, 0.0)
            turn = max(0, turn - 1)
            out = run.lockstep({"r0": (v, w)})
    finally:
        core.close()


def errors(steps: list[DriveStep]) -> tuple[np.ndarray, np.ndarray]:
    """Position (m) and heading (deg) errors of each step's estimate."""
    e = np.array([math.hypot(s.estimate.x - s.truth[0], s.estimate.y - s.truth[1]) for s in steps])
    h = np.array([math.degrees(abs(math.remainder(s.estimate.theta - s.truth[2], 2 * math.pi))) for s in steps])
    return e, h


def settled_index(pos_err: np.ndarray, head_err: np.ndarray, max_pos: float = 0.10, max_head: float = 3.0) -> int:
    """The first step from which every estimate stays within the bounds (len when never)."""
    bad = np.nonzero(~((pos_err < max_pos) & (head_err < max_head)))[0]
    return 0 if len(bad) == 0 else int(bad[-1]) + 1
