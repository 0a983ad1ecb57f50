"""The paper's local-controller state (PAPER.md section 2.1), built in one place.

The env (training) and the controller node (run time) both use :class:`ObservationBuilder`, so what
the policy sees never differs between the two:

- 360 laser beams; a missing beam (inf, NaN, or beyond d_max) becomes d_max = 10;
- every 9 beams averaged -> 40 bins, divided by d_max;
- the last 3 such scans stacked, oldest first -> 120 values;
- the current (v, w) from odometry;
- the target in the vehicle frame by eq. (1)-(2), divided by ``target_scale`` (1.0 = metres, as
  the paper inputs them).
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np

from common.geometry import to_vehicle_frame


@dataclass(frozen=True)
class ObservationConfig:
    n_beams: int = 360
    beams_per_bin: int = 9
    d_max: float = 10.0
    n_stack: int = 3
    target_scale: float = 1.0

    @property
    def n_bins(self) -> int:
        return self.n_beams // self.beams_per_bin

    @property
    def size(self) -> int:
        return self.n_bins * self.n_stack + 4


def bin_scan(ranges: np.ndarray, cfg: ObservationConfig = ObservationConfig()) -> np.ndarray:
    """360 ranges -> 40 normalised bins (missing beams count as d_max)."""
    r = np.asarray(ranges, dtype=np.float32)
    if r.shape != (cfg.n_beams,):
        raise ValueError(f"expected {cfg.n_beams} beams, got shape {r.shape}")
    # fmin maps NaN, +inf and anything beyond d_max to d_max in one call; only a -inf range (which is
    # missing too) stays, and shows as a -inf bin: then the two-step mask does it as it always did
    bins = _bin_sums(np.fmin(r, cfg.d_max), cfg)
    if not np.minimum.reduce(bins) > -np.inf:
        bins = _bin_sums(np.where(np.isfinite(r) & (r <= cfg.d_max), r, cfg.d_max), cfg)
    bins /= cfg.d_max
    return bins


def _bin_sums(r: np.ndarray, cfg: ObservationConfig) -> np.ndarray:
    # sum / n is np.mean's own arithmetic (a float32 sum, one division): the same bits, without
    # mean's Python-level wrapper (a tenth of an env step's non-lidar time); np.add.reduce is what
    # .sum() calls, without its wrapper either, and the division of float32s is float32 already
    return np.add.reduce(r.reshape(cfg.n_bins, cfg.beams_per_bin), axis=1) / cfg.beams_per_bin


class ObservationBuilder:
    """Keeps the last ``n_stack`` binned scans and assembles the 124-value state."""

    def __init__(self, cfg: ObservationConfig = ObservationConfig()) -> None:
        self.cfg = cfg
        self._scans: deque[np.ndarray] = deque(maxlen=cfg.n_stack)

    def reset(self, ranges: np.ndarray) -> None:
        """Start a new episode: the first scan fills the whole stack."""
        b = bin_scan(ranges, self.cfg)
        self._scans.clear()
        for _ in range(self.cfg.n_stack):
            self._scans.append(b)

    def push_scan(self, ranges: np.ndarray) -> None:
        if not self._scans:
            self.reset(ranges)
        else:
            self._scans.append(bin_scan(ranges, self.cfg))

    def build(self, x: float, y: float, theta: float, v: float, w: float,
              target: tuple[float, float]) -> np.ndarray:
        if not self._scans:
            raise RuntimeError("no scan yet: call reset() with the first scan")
        xt, yt = to_vehicle_frame(x, y, theta, target[0], target[1])
        s = self.cfg.target_scale
        tail = np.array([v, w, xt / s, yt / s], dtype=np.float32)
        return np.concatenate([*self._scans, tail])

    @property
    def laser(self) -> np.ndarray:
        """The 120 stacked laser values, oldest scan first."""
        return np.concatenate(list(self._scans))
