"""Generated-world timing (services/sim/procgen.py), printed as JSON (nothing else on stdout).

1. Per family, ``generate(family, seed)`` with every parameter drawn from the seed: wall and CPU
   time per world (p50 / p95 / max, ms) and the worlds' sizes. Each seed is new, so no cache helps.
2. Per family, 10 x 10 m worlds (clutter / corridor / office ``size=10``, a warehouse of four 6 m
   rows, about 10 x 10.5 m), static and with 2 movers. Target: p95 <= 50 ms per world, so drawing a
   new world every few episodes does not slow training.
3. ``valid_goals(world, 100, rng)`` after generation (the check's grid is reused).

The machine's load is reported with a fixed reference workload (a 10,000-element numpy hypot, about
40 us on an idle core), because on a shared 2-core machine wall time measures the queue, not the
code: CPU time is the figure to compare across runs.

Usage: ``python bench/procgen.py [--n 30] [--seed0 500000]``.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
from bench._util import emit  # noqa: E402

TARGET_MS = 50.0
TEN_BY_TEN = {  # about 10 x 10 m per family (a warehouse's size follows from its rows and aisles)
    "warehouse": {"rows": 4, "length": 6.0, "cross": 0, "depth": 0.8, "aisle": 1.2},
    "clutter": {"size": 10.0},
    "corridor": {"size": 10.0},
    "office": {"size": 10.0},
}


def _stats(a: list[float]) -> dict[str, float]:
    x = np.asarray(a) * 1e3
    return {"p50": round(float(np.percentile(x, 50)), 2), "p95": round(float(np.percentile(x, 95)), 2),
            "max": round(float(x.max()), 2)}


def _time(family: str, seeds: range, **params) -> dict:
    from services.sim import procgen

    wall, cpu, dims, attempts = [], [], [], []
    for s in seeds:
        t0, c0 = time.perf_counter(), time.process_time()
        g = procgen.generate_info(family, s, **params)
        wall.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
        x0, y0, x1, y1 = g.world.bounds
        dims.append((x1 - x0, y1 - y0))
        attempts.append(g.attempts)
    d = np.asarray(dims)
    return {"worlds": len(seeds), "wall_ms": _stats(wall), "cpu_ms": _stats(cpu),
            "size_m": {"median": [round(float(v), 2) for v in np.median(d, axis=0)],
                       "max": [round(float(v), 2) for v in d.max(axis=0)]},
            "mean_attempts": round(float(np.mean(attempts)), 2)}


def _reference_us() -> float:
    a, b = np.random.default_rng(0).random((2, 10_000))
    t = time.process_time()
    for _ in range(500):
        np.hypot(a, b)
    return (time.process_time() - t) / 500 * 1e6


def main() -> None:
    ap = argparse.ArgumentParser(description="generated-world timing (JSON on stdout)")
    ap.add_argument("--n", type=int, default=30, help="worlds per family and case")
    ap.add_argument("--seed0", type=int, default=500_000, help="first seed (below the benchmark's range)")
    args = ap.parse_args()
    if args.n < 2:
        sys.exit("error: --n must be >= 2")
    from services.sim import procgen

    procgen.generate("clutter", 0)  # imports and first-call costs out of the figures
    ref0 = _reference_us()
    base = args.seed0
    drawn, ten, ten_movers = {}, {}, {}
    for k, fam in enumerate(procgen.FAMILIES):
        drawn[fam] = _time(fam, range(base + 1000 * k, base + 1000 * k + args.n))
    for k, (fam, params) in enumerate(TEN_BY_TEN.items()):
        seeds = range(base + 10_000 + 1000 * k, base + 10_000 + 1000 * k + args.n)
        ten[fam] = _time(fam, seeds, **params)
        ten_movers[fam] = _time(fam, seeds, movers=2, **params)
    rng = np.random.default_rng(0)
    goal_t = []
    for s in range(base, base + args.n):
        w = procgen.generate(procgen.BASE_FAMILIES[s % 4], s)
        t0 = time.process_time()
        procgen.valid_goals(w, 100, rng)
        goal_t.append(time.process_time() - t0)
    worst = max(max(ten[f]["wall_ms"]["p95"], ten_movers[f]["wall_ms"]["p95"]) for f in ten)
    worst_cpu = max(max(ten[f]["cpu_ms"]["p95"], ten_movers[f]["cpu_ms"]["p95"]) for f in ten)
    emit({"drawn_params": drawn, "world_10x10": ten, "world_10x10_movers2": ten_movers,
          "valid_goals_100_cpu_ms": _stats(goal_t),
          "target_p95_ms": TARGET_MS, "worst_10x10_p95_wall_ms": worst, "worst_10x10_p95_cpu_ms": worst_cpu,
          "meets_target_wall": worst <= TARGET_MS, "meets_target_cpu": worst_cpu <= TARGET_MS,
          "machine": {"cpu_count": os.cpu_count(), "loadavg_1m": round(os.getloadavg()[0], 2),
                      "reference_hypot_10k_us": round((ref0 + _reference_us()) / 2, 1),
                      "reference_idle_us": 40}})


if __name__ == "__main__":
    main()
