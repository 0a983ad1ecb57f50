"""Hand-made lidar ranges for the controller's tests: the 180-degree, 360-beam scan of the sim's
lidar (first beam at -pi/2 + half a beam) against simple shapes, computed exactly."""

from __future__ import annotations

import math

import numpy as np

AMIN, AINC = -math.pi / 2 + math.pi / 720, math.pi / 360


def disc_ranges(pose, cx: float, cy: float, r: float, n: int = 360) -> np.ndarray:
    """Each beam's distance to a disc of radius r at (cx, cy) from pose (x, y, theta); inf = missed."""
    x, y, th = pose
    ang = th + AMIN + AINC * np.arange(n)
    d = np.stack([np.cos(ang), np.sin(ang)], axis=1)
    oc = np.array([x - cx, y - cy])
    b = d @ oc
    disc = b * b - (oc @ oc - r * r)
    t = -b - np.sqrt(np.maximum(disc, 0.0))
    return np.where((disc >= 0) & (t > 0), t, np.inf)
