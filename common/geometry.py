"""Frames and small geometric helpers (PAPER.md eq. (1)-(2))."""

from __future__ import annotations

import math

import numpy as np


def wrap_angle(a: float) -> float:
    """Angle in [-pi, pi)."""
    return (a + math.pi) % (2.0 * math.pi) - math.pi



Pose2 = tuple[float, float, float]


def compose_pose(a: Pose2, b: Pose2) -> Pose2:
    """a * b: the pose b (given in frame a) in a's parent frame."""
    ax, ay, at = a
    c, s = math.cos(at), math.sin(at)
    return ax + c * b[0] - s * b[1], ay + s * b[0] + c * b[1], wrap_angle(at + b[2])


def inverse_pose(a: Pose2) -> Pose2:
    """a^-1, so that compose_pose(a, inverse_pose(a)) is the identity."""
    ax, ay, at = a
    c, s = math.cos(at), math.sin(at)
    return -c * ax - s * ay, s * ax - c * ay, wrap_angle(-at)


def to_vehicle_frame(x: float, y: float, theta: float, xt: float, yt: float) -> tuple[float, float]:
    """The target (xt, yt) in the frame of a vehicle at (x, y, theta): eq. (1) and (2)."""
    dx, dy = xt - x, yt - y
    c, s = math.cos(theta), math.sin(theta)
    return dx * c + dy * s, -dx * s + dy * c  # eq. (1), eq. (2)


def to_world_frame(x: float, y: float, theta: float, px: float, py: float) -> tuple[float, float]:
    """Inverse of eq. (1)-(2): a point given in the vehicle frame, in world coordinates."""
    c, s = math.cos(theta), math.sin(theta)
    return x + px * c - py * s, y + px * s + py * c


def scan_points(x: float, y: float, theta: float, ranges: np.ndarray, angle_min: float,
                angle_increment: float, max_range: float | None = None) -> np.ndarray:
    """World coordinates [k, 2] of the finite laser returns (under max_range when given)."""
    r = np.asarray(ranges, dtype=np.float64)
    ang = theta + angle_min + angle_increment * np.arange(r.shape[0])
    ok = np.isfinite(r)
    if max_range is not None:
        ok &= r < max_range
    return np.stack([x + r[ok] * np.cos(ang[ok]), y + r[ok] * np.sin(ang[ok])], axis=1)


def polyline_length(points: np.ndarray) -> float:
    p = np.asarray(points, dtype=np.float64)
    if len(p) < 2:
        return 0.0
    return float(np.linalg.norm(np.diff(p, axis=0), axis=1).sum())
