"""Training throughput of `agv train local --envs N` (AgvNavVectorEnv), JSON on stdout.

Each run is a real `agv train local` (a subprocess: the CLI, the learner and the actor in one
process, ODDPG's recipe, open8x8), with no periodic evaluation and a 1-target final one. Its rates
come from its own log.jsonl: env steps/s and updates/s over the training time of every interval
record after the first (the first holds the warmup, where no update runs, and the owed updates done
at once when the replay is ready), i.e. (steps, updates) at the last record minus at the first, over
the intervals' ``train_s``; and the same per CPU second of the training process (``cpu_s``), which on a
shared machine compares where the wall-clock rates follow the other processes' load.

The update schedule is the default: ``--updates-per-step`` = ``--utd`` (1) per vector step, so the
update-to-data ratio is 1 / N (Stable-Baselines3's gradient_steps with n_envs); ``--utd-fixed``
keeps the ratio at 1 (N updates per vector step) instead, for comparison.

The runs of one repeat go N = 1, 4, 16 in turn, so load from other processes on a shared machine
falls on all of them; each repeat's ratios are against its own N = 1, and the summary gives the
median over repeats. Usage: ``python bench/train_envs.py [--steps 20000] [--repeats 2] [--envs 1,4,16]``;
``--checkout DIR --envs 1`` measures another checkout's `agv train local` (one from before ``--envs``).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
from bench._util import emit  # noqa: E402


def rates(log: Path) -> dict[str, Any]:
    """Env steps/s and updates/s of a run from its interval records, the first one left out."""
    recs = [json.loads(line) for line in log.read_text().splitlines()]
    iv = [r for r in recs if r["type"] == "interval"]
    if len(iv) < 2:
        raise RuntimeError(f"{log}: fewer than 2 interval records (raise --steps)")
    first, last = iv[0], iv[-1]
    # a log from before --envs (--checkout of an older commit) has no train_s: no evaluation runs here,
    # so its wall clock between records is training time
    t = sum(r["train_s"] for r in iv[1:]) if "train_s" in last else last["wall"] - first["wall"]
    cfg = next(r for r in recs if r["type"] == "config")["train"]
    cpu = sum(r["cpu_s"] for r in iv[1:]) if "cpu_s" in last else math.nan
    return {"env_steps_per_s": round((last["step"] - first["step"]) / t, 1),
            "updates_per_s": round((last["updates"] - first["updates"]) / t, 1),
            "env_steps_per_cpu_s": round((last["step"] - first["step"]) / cpu, 1),
            "updates_per_cpu_s": round((last["updates"] - first["updates"]) / cpu, 1), "cpu_s": round(cpu, 1),
            "steps": last["step"] - first["step"], "updates": last["updates"] - first["updates"],
            "train_s": round(t, 1), "total_steps": last["step"],
            "episodes": sum(r["type"] == "episode" for r in recs),
            "updates_per_env_step": round((last["updates"] - first["updates"]) / (last["step"] - first["step"]), 4),
            "envs": cfg.get("envs", 1), "updates_per_step": cfg.get("updates_per_step")}


def run(n: int, steps: int, out: Path, utd_fixed: bool, max_minutes: float, checkout: str) -> dict[str, Any]:
    cmd = [sys.executable, "-m", "services.cli", "train", "local", "--algo", "oddpg", "--world", "open8x8",
           "--seed", "0", "--steps", str(steps), "--max-minutes", str(max_minutes),
           "--eval-every", str(10**9), "--eval-episodes", "1", "--final-eval", "1", "--quiet", "--out", str(out)]
    if n > 1:  # N = 1 without the flag: the same command runs on a checkout from before --envs
        cmd += ["--envs", str(n)]
    if utd_fixed:
        cmd += ["--utd", "1.0"]  # --utd alone keeps the ratio: N updates per vector step
    t0 = time.monotonic()
    subprocess.run(cmd, cwd=checkout, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    return {**rates(out / "log.jsonl"), "wall_s": round(time.monotonic() - t0, 1)}


def main() -> None:
    ap = argparse.ArgumentParser(description="agv train local --envs N throughput (JSON on stdout)")
    ap.add_argument("--steps", type=int, default=20_000, help="env steps per run")
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--envs", default="1,4,16")
    ap.add_argument("--max-minutes", type=float, default=15.0, help="per run (its --max-minutes)")
    ap.add_argument("--utd-fixed", action="store_true", help="N updates per vector step (ratio 1) instead of 1")
    ap.add_argument("--checkout", default=ROOT, help="the repository whose `agv train local` runs (a baseline)")
    args = ap.parse_args()
    ns = [int(x) for x in args.envs.split(",")]
    if args.steps < 6000 or args.repeats < 1 or not ns or min(ns) < 1 or ns[0] != 1:
        sys.exit("--steps >= 6000 (3 interval records of 2000), --repeats >= 1, --envs starting at 1")
    reps = []
    with tempfile.TemporaryDirectory() as tmp:
        for k in range(args.repeats):
            rows = {n: run(n, args.steps, Path(tmp) / f"r{k}_n{n}", args.utd_fixed, args.max_minutes, args.checkout)
                    for n in ns}
            for r in rows.values():
                r["env_sps_vs_1"] = round(r["env_steps_per_s"] / rows[1]["env_steps_per_s"], 2)
                r["env_sps_per_cpu_vs_1"] = round(r["env_steps_per_cpu_s"] / rows[1]["env_steps_per_cpu_s"], 2)
            reps.append(rows)
            print(f"repeat {k}: " + ", ".join(f"N={n} {r['env_steps_per_s']} steps/s {r['updates_per_s']} updates/s "
                                               f"({r['env_steps_per_cpu_s']} steps per CPU s)"
                                               for n, r in rows.items()), file=sys.stderr, flush=True)
    med = {str(n): {key: statistics.median(rep[n][key] for rep in reps)
                    for key in ("env_steps_per_s", "updates_per_s", "env_sps_vs_1", "env_steps_per_cpu_s",
                                "updates_per_cpu_s", "env_sps_per_cpu_vs_1")} for n in ns}
    emit({"bench": "train_envs", "algo": "oddpg", "world": "open8x8", "steps": args.steps, "checkout": args.checkout,
          "schedule": "N updates per vector step (ratio 1)" if args.utd_fixed else "1 update per vector step (ratio 1/N)",
          "repeats": [{str(n): r for n, r in rep.items()} for rep in reps], "median": med,
          "ratio_16_vs_1": med["16"]["env_sps_vs_1"] if "16" in med else None,
          "ratio_16_vs_1_per_cpu_s": med["16"]["env_sps_per_cpu_vs_1"] if "16" in med else None,
          "target_16_vs_1": 4.0})


if __name__ == "__main__":
    main()
