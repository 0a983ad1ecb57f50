"""Localisation on a known map (issue 17), printed as JSON only.

1. **Global localisation**: services/mapper/amcl.GlobalLocalizer from a uniform spread over the
   whole map (nothing known of the start), on the scripted drive of services/mapper/drive.py (ahead
   at 0.3 m/s, turning away from what is in front) with odometry noise (2 % velocity error,
   0.5 deg/s heading drift) and the sim's lidar noise. Per world and seed: the seconds of driving
   until the estimate stays within 10 cm and 3 deg of the true pose for the rest of the drive
   ("settled_s"; the drive's length when never), the searches started again after a lost track, and
   the p95 errors once settled. Target: within 30 s in arena and warehouse.
2. **Tracking over a long drive**: the same localiser given the start pose (``initial=``: the
   scan-to-map tracker from the first scan), for ``--minutes`` of driving with the noise on. Target:
   p95 <= 0.10 m and <= 3 deg. Per-scan time on one thread (BLAS held to one): p50 / p95 ms;
   target <= 10 ms at the 10 Hz scan rate. The global search's own per-scan cost is given apart (it
   runs only until the first convergence, or after a lost track).

    .venv/bin/python bench/localize.py [--worlds arena,warehouse] [--seeds 3] [--global-seconds 30] [--minutes 5]
"""

from __future__ import annotations

import os

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import argparse  # noqa: E402
import sys  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from bench._util import emit  # noqa: E402


def _ms(seconds: list[float]) -> dict[str, float]:
    a = np.asarray(seconds) * 1e3
    return {"p50_ms": round(float(np.median(a)), 2), "p95_ms": round(float(np.percentile(a, 95)), 2)}


def _known_map(core):
    from common.grid import GridMap

    g = core.grid
    return GridMap(g.data, g.resolution, (g.origin_x, g.origin_y))


def drive(world: str, seed: int, steps: int, known_start: bool) -> dict:
    from services.mapper.amcl import GlobalLocalizer
    from services.mapper.drive import errors, settled_index, wander

    locs: list[GlobalLocalizer] = []

    def make(core):
        locs.append(GlobalLocalizer(_known_map(core), seed=seed, initial=core.world.start if known_start else None))
        return locs[-1].update

    steps_ = list(wander(world, seed, steps, make))
    pos, head = errors(steps_)
    k = settled_index(pos, head)
    loc = locs[0]
    searching = [s.seconds for s in steps_ if not s.estimate.matched]
    tracking = [s.seconds for s in steps_ if s.estimate.matched]
    out = {"world": world, "seed": seed, "drive_s": round(steps * 0.1, 1), "settled_s": round(k * 0.1, 1),
           "converged_at_s": loc.converged_at, "lost_tracks": loc.losses,
           "collided": any(s.collided for s in steps_)}
    if k < len(pos):
        out["p95_m"] = round(float(np.percentile(pos[k:], 95)), 4)
        out["p95_deg"] = round(float(np.percentile(head[k:], 95)), 3)
        out["max_m"] = round(float(pos[k:].max()), 4)
    if tracking:
        out["tracking_time"] = _ms(tracking)
    if searching:
        out["search_time"] = _ms(searching)
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--worlds", default="arena,warehouse")
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--global-seconds", type=float, default=30.0)
    ap.add_argument("--minutes", type=float, default=5.0)
    a = ap.parse_args()
    worlds = a.worlds.split(",")
    glob = [drive(w, s, int(a.global_seconds * 10), False) for w in worlds for s in range(a.seeds)]
    track = [drive(w, 0, int(a.minutes * 600), True) for w in worlds] if a.minutes > 0 else []
    emit({"global": glob, "global_target_s": 30.0, "tracking": track,
          "tracking_target": {"p95_m": 0.10, "p95_deg": 3.0, "per_scan_ms": 10.0}})


if __name__ == "__main__":
    main()
