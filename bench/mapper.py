"""Mapper benchmark (prints JSON only): the map update and the scan match, per scan, on one core.

The scans are a real exploration's: ``agv map``'s loop runs for --seconds of sim time on --world
(odometry noise 2 % / 0.5 deg/s, lidar noise on) and every (odometry, scan) the mapper was given is
kept; a fresh mapper then replays them, timed with the process's CPU clock (one thread: BLAS and
OpenMP are held to one before numpy loads). "match" is everything before the scan goes into the map
(the likelihood field's catch-up with the map, at most every MapperConfig.field_every scans, the
branch and bound, the ICP refinement, the covariance); "update" is the log-odds update of the grid; "graph" the back end's share (services/mapper/graph.py:
a key scan's node and edges, every other node a loop search, and now and then an optimisation with
the map drawn again from every scan, the slow scans; ``finalize_ms``: agv map's last step).

    .venv/bin/python bench/mapper.py [--world arena] [--seconds 120] [--seed 0]

Measured (2-core machine shared with other jobs; median of 3 runs, each next to a run of the mapper
before the surface_margin change, which leaves the timed code as it was): arena map update
1.0 ms mean / 1.5 ms p95, scan match 2.4 ms mean / 4.3 ms p95 (before: 1.2 / 1.8, 2.9 / 5.3); maze
0.8 / 1.0 ms and 2.7 / 4.9 ms (before: 0.8 / 1.2, 2.8 / 4.7). Both within the 10 ms of a 10 Hz scan
rate; the 13.1 ms scan-match p95 quoted earlier is not reproduced (the slow scans are the ones where
the likelihood field catches up with the map: 98 % of the slowest 7 % on an arena replay).
"""

from __future__ import annotations

import os

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import argparse  # noqa: E402
import json  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def stats(ms: list[float]) -> dict[str, float]:
    a = np.asarray(ms)
    return {"mean_ms": round(float(a.mean()), 3), "p50_ms": round(float(np.median(a)), 3),
            "p95_ms": round(float(np.percentile(a, 95)), 3), "max_ms": round(float(a.max()), 3)}


def record(world: str, seconds: float, seed: int) -> tuple[list, dict]:
    from services.stack.mapping import ExploreConfig, Explorer

    ex = Explorer(world, ExploreConfig(max_time=seconds, seed=seed))
    inputs: list = []
    update = ex.mapper.update

    def keep(stamp, odom, ranges, angles, range_min=0.0):
        inputs.append((stamp, odom, np.array(ranges), angles, range_min))
        return update(stamp, odom, ranges, angles, range_min)

    ex.mapper.update = keep  # type: ignore[method-assign]
    try:
        res = ex.run()
    finally:
        ex.close()
    return inputs, {"outcome": res.outcome, "sim_s": round(res.sim_time, 1), "iou": round(res.scores.iou, 4),
                    "explored": round(res.scores.explored, 4)}


def replay(inputs: list) -> dict:
    from services.mapper.core import Mapper

    mp = Mapper()
    match, integ, graph, total = [], [], [], []
    clock = time.process_time
    for stamp, odom, ranges, angles, range_min in inputs:
        t0 = clock()
        mp.update(stamp, odom, ranges, angles, range_min)
        t1 = clock()
        total.append((t1 - t0) * 1e3)
    # the split, from the mapper's own timings on this thread's CPU clock, on a second replay
    mp = Mapper(clock=time.thread_time)
    for stamp, odom, ranges, angles, range_min in inputs:
        mp.update(stamp, odom, ranges, angles, range_min)
        match.append(mp.timing.match * 1e3)
        integ.append(mp.timing.integrate * 1e3)
        graph.append(mp.timing.graph * 1e3)
    t0 = time.thread_time()
    mp.finalize()  # agv map's last step: the loop-closing optimisation and the redraw, where the loops disagree
    finalize_ms = (time.thread_time() - t0) * 1e3
    h, w = mp.grid.shape if mp.grid is not None else (0, 0)
    return {"scans": len(inputs), "grid_cells": int(h * w), "matched_share": round(mp.n_matched / max(mp.n_scans, 1), 4),
            "per_scan_cpu": stats(total), "map_update": stats(integ), "scan_match": stats(match),
            "graph": stats(graph) | {"nodes": len(mp.graph), "loop_edges": mp.graph.n_loops,
                                     "optimisations": mp.n_optimized, "redraws": mp.n_rebuilt,
                                     "finalize_ms": round(finalize_ms, 1)}}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--world", default="arena")
    ap.add_argument("--seconds", type=float, default=120.0, help="sim seconds of exploration to record")
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args()
    t0 = time.perf_counter()
    inputs, run = record(a.world, a.seconds, a.seed)
    out = {"bench": "mapper", "world": a.world, "seconds": a.seconds, "seed": a.seed, "exploration": run,
           "threads": 1, "cpu_count": os.cpu_count(), "target_ms": 10.0}
    out.update(replay(inputs))
    out["wall_s"] = round(time.perf_counter() - t0, 1)
    json.dump(out, sys.stdout, indent=2)
    sys.stdout.write("\n")


if __name__ == "__main__":
    main()
