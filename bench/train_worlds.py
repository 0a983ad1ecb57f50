"""World-swap cost of training across generated worlds (services/trainer/worlds.py), JSON on stdout.

Per swap, CPU time (the figure to compare on a shared machine) and wall time, p50 / p95 / max in ms:

1. ``schedule``: ``WorldSchedule.world`` (the draw and ``procgen.generate``; new seeds, no cache);
2. ``set_world``: ``AgvNavEnv.set_world`` (pybullet resetSimulation, statics, movers, robot, the
   2-D caster, the env's inflated map);
3. ``first_reset``: the reset after it (a valid start, the reachable component, the first scan);
4. ``reset``: a later reset in the same world, for comparison;
5. ``step``: one env step, to set a swap against an episode (hundreds of steps).

The pybullet body count after the last swap is reported with what the world holds (statics + movers
+ the robot): equal means nothing leaked.

Usage: ``python bench/train_worlds.py [--swaps 40]``.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from collections.abc import Callable
from typing import Any

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
from bench._util import emit  # noqa: E402


def _stats(a: list[float]) -> dict[str, float]:
    x = np.asarray(a) * 1e3
    return {"p50": round(float(np.percentile(x, 50)), 2), "p95": round(float(np.percentile(x, 95)), 2),
            "max": round(float(x.max()), 2)}


class _Clock:
    def __init__(self) -> None:
        self.wall: dict[str, list[float]] = {}
        self.cpu: dict[str, list[float]] = {}

    def time(self, name: str, fn: Callable[[], Any]) -> Any:
        t0, c0 = time.perf_counter(), time.process_time()
        out = fn()
        self.wall.setdefault(name, []).append(time.perf_counter() - t0)
        self.cpu.setdefault(name, []).append(time.process_time() - c0)
        return out

    def report(self) -> dict[str, Any]:
        return {k: {"cpu_ms": _stats(self.cpu[k]), "wall_ms": _stats(self.wall[k])} for k in self.wall}


def main() -> None:
    ap = argparse.ArgumentParser(description="world-swap timing (JSON on stdout)")
    ap.add_argument("--swaps", type=int, default=40)
    args = ap.parse_args()
    if args.swaps < 2:
        sys.exit("error: --swaps must be >= 2")
    from services.sim import procgen
    from services.sim.env import AgvNavEnv
    from services.trainer import worlds as tw

    sched = tw.WorldSchedule(tw.parse_items("gen:mixed"), seed=123)
    env = AgvNavEnv("open8x8")
    env.reset(seed=0)
    clock = _Clock()
    for b in range(args.swaps):
        _, world = clock.time("schedule", lambda b=b: sched.world(b, 1.0))
        clock.time("set_world", lambda w=world: env.set_world(w))
        rng = np.random.default_rng(b)
        start = procgen.valid_starts(world, 2, rng)
        clock.time("first_reset", lambda s=start[0], b=b: env.reset(seed=b, options={"start": list(s)}))
        clock.time("reset", lambda s=start[1], b=b: env.reset(seed=b + 1, options={"start": list(s)}))
        for _ in range(20):
            clock.time("step", lambda: env.step([0.2, 0.1]))
            if env.outcome is not None:
                env.reset(seed=b + 2, options={"start": list(start[1])})
    bodies = env.core.p.getNumBodies(physicsClientId=env.core.cid)
    held = len(env.world.statics) + len(env.world.movers) + 1
    env.close()
    emit({"swaps": args.swaps, "timing": clock.report(), "pybullet_bodies_after": bodies,
          "world_holds": held, "leak_free": bodies == held,
          "machine": {"cpu_count": os.cpu_count(), "loadavg_1m": round(os.getloadavg()[0], 2)}})


if __name__ == "__main__":
    main()
