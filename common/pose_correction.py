"""Driving on a localiser's pose: the map <- odom correction, as ROS's tf keeps ``map -> odom``.

A localiser (``agv localize``, ``agv mapper``) publishes a PoseEstimate per scan, stamped with the
scan's time, a few milliseconds after the scan went out. A node that drives (the controller) or
plans (the planner) should not wait for it: it keeps the correction ``T = pose o odom(stamp)^-1``
from the newest estimate and the odometry of the same stamp, and maps each new odometry through
it: ``T o odom(now)`` is the pose now, on the map, with the odometry's own short-term accuracy
between two estimates. Velocities stay the odometry's.

A localisation is lost (``lost`` returns why) when no estimate came for ``timeout`` seconds of
odometry time, or the newest one's position variance is over ``cov_max`` (a localiser that is
searching sends the particle cloud's covariance). Pure logic: no zenoh.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, replace

from common.geometry import compose_pose as compose
from common.geometry import inverse_pose as inverse
from common.messages import Odometry, PoseEstimate

Pose = tuple[float, float, float]
POSE_SOURCES = ("odom", "pose")  # what a planner or controller drives on: --pose-source


@dataclass(frozen=True)
class CorrectionConfig:
    cov_max: float = 0.25 ** 2   # m^2: position variance over this = lost
    timeout: float = 1.0         # s of odometry time without an estimate = lost
    history: float = 2.0         # s of odometry kept to pair with an estimate's stamp
    stamp_tol: float = 0.06      # s: an estimate pairs with the odometry nearest its stamp within this


class PoseCorrection:
    def __init__(self, cfg: CorrectionConfig = CorrectionConfig()) -> None:
        self.cfg = cfg
        self._odom: deque[Odometry] = deque()
        self._t: Pose | None = None
        self._last: PoseEstimate | None = None
        self._now = -math.inf

    def on_odom(self, odom: Odometry) -> None:
        if odom.stamp < self._now - 1e-9:  # time went back (a sim reset): start again
            self.reset()
        self._now = odom.stamp
        self._odom.append(odom)
        while self._odom and self._odom[0].stamp < odom.stamp - self.cfg.history:
            self._odom.popleft()

    def on_pose(self, pose: PoseEstimate) -> bool:
        """Take an estimate; False when no odometry of its stamp is known (it is then ignored)."""
        best = min(self._odom, key=lambda o: abs(o.stamp - pose.stamp), default=None)
        if best is None or abs(best.stamp - pose.stamp) > self.cfg.stamp_tol:
            return False
        self._t = compose((pose.x, pose.y, pose.theta), inverse((best.x, best.y, best.theta)))
        self._last = pose
        return True

    def lost(self, now: float | None = None) -> str | None:
        now = self._now if now is None else now
        if self._last is None:
            return "no pose estimate yet"
        if now - self._last.stamp > self.cfg.timeout:
            return f"no pose estimate for {now - self._last.stamp:.1f} s"
        var = max(float(self._last.cov[0, 0]), float(self._last.cov[1, 1]))
        if not var <= self.cfg.cov_max:
            return f"pose uncertain (std {math.sqrt(var) if math.isfinite(var) else var:.2f} m)"
        return None

    def apply(self, odom: Odometry) -> Odometry | None:
        """The odometry with its pose on the map, or None before the first estimate."""
        if self._t is None:
            return None
        x, y, th = compose(self._t, (odom.x, odom.y, odom.theta))
        return replace(odom, x=x, y=y, theta=th)

    def reset(self) -> None:
        self._odom.clear()
        self._t = None
        self._last = None
        self._now = -math.inf
