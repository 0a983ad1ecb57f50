"""Training throughput of `agv train local --envs N` (AgvNavVectorEnv), JSON on stdout.

Each run is a real `agv train local` (a subprocess: the CLI, the learner and the actor in one
process, ODDPG's recipe, open8x8), with no periodic evaluation and a 1-target final one. Its rates
come from its own log.jsonl: env steps/s and updates/s over the training time of every interval
record after the first (the first holds the warmup, where no update runs, and the owed updates done
at once when the replay is ready), i.e. (steps, updates) at the last record minus at the first, over
the intervals' ``train_s``.

The update schedule is the default: ``--updates-per-step`` = ``--utd`` (1) per vector step, so the
update-to-data ratio is 1 / N (Stable-Baselines3's gradient_steps with n_envs); ``--utd-fixed``
keeps the ratio at 1 (N updates per vector step) instead, for comparison.

The runs of one repeat go N = 1, 4, 16 in turn, so load from other processes on a shared machine
falls on all of them; each repeat's ratios are against its own N = 1, and the summary gives the
median over repeats. Usage: ``python bench/train_envs.py [--steps 20000] [--repeats 2] [--envs 1,4,16]``.
"""

from __future__ import annotations

import argparse
import json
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
    t = sum(r["train_s"] for r in iv[1:])
    cfg = next(r for r in recs if r["type"] == "config")["train"]
    return {"env_steps_per_s": round((last["step"] - first["step"]) / t, 1),
            "updates_per_s": round((last["updates"] - first["updates"]) / t, 1),
            "steps": last["step"] - first["step"], "updates": last["updates"] - first["updates"],
            "train_s": round(t, 1), "total_steps": last["step"],
            "episodes": sum(r["type"] == "episode" for r in recs),
            "updates_per_env_step": round((last["updates"] - first["updates"]) / (last["step"] - first["step"]), 4),
            "envs": cfg["envs"], "updates_per_step": cfg["updates_per_step"]}


def run(n: int, steps: int, out: Path, utd_fixed: bool, max_minutes: float) -> dict[str, Any]:
    cmd = [sys.executable, "-m", "services.cli", "train", "local", "--algo", "oddpg", "--world", "open8x8",
           "--seed", "0", "--envs", str(n), "--steps", str(steps), "--max-minutes", str(max_minutes),
           "--eval-every", str(10**9), "--eval-episodes", "1", "--final-eval", "1", "--quiet", "--out", str(out)]
    if utd_fixed:
        cmd += ["--utd", "1.0"]  # --utd alone keeps the ratio: N updates per vector step
    t0 = time.monotonic()
    subprocess.run(cmd, cwd=ROOT, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    return {**rates(out / "log.jsonl"), "wall_s": round(time.monotonic() - t0, 1)}


def main() -> None:
    ap = argparse.ArgumentParser(description="agv train local --envs N throughput (JSON on stdout)")
    ap.add_argument("--steps", type=int, default=20_000, help="env steps per run")
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--envs", default="1,4,16")
    ap.add_argument("--max-minutes", type=float, default=15.0, help="per run (its --max-minutes)")
    ap.add_argument("--utd-fixed", action="store_true", help="N updates per vector step (ratio 1) instead of 1")
    args = ap.parse_args()
    ns = [int(x) for x in args.envs.split(",")]
    if args.steps < 6000 or args.repeats < 1 or not ns or min(ns) < 1 or ns[0] != 1:
        sys.exit("--steps >= 6000 (3 interval records of 2000), --repeats >= 1, --envs starting at 1")
    reps = []
    with tempfile.TemporaryDirectory() as tmp:
        for k in range(args.repeats):
            rows = {n: run(n, args.steps, Path(tmp) / f"r{k}_n{n}", args.utd_fixed, args.max_minutes) for n in ns}
            base = rows[1]["env_steps_per_s"]
            for r in rows.values():
                r["env_sps_vs_1"] = round(r["env_steps_per_s"] / base, 2)
            reps.append(rows)
            print(f"repeat {k}: " + ", ".join(f"N={n} {r['env_steps_per_s']} steps/s {r['updates_per_s']} updates/s"
                                               for n, r in rows.items()), file=sys.stderr)
    med = {str(n): {key: statistics.median(rep[n][key] for rep in reps)
                    for key in ("env_steps_per_s", "updates_per_s", "env_sps_vs_1")} for n in ns}
    emit({"bench": "train_envs", "algo": "oddpg", "world": "open8x8", "steps": args.steps,
          "schedule": "N updates per vector step (ratio 1)" if args.utd_fixed else "1 update per vector step (ratio 1/N)",
          "repeats": [{str(n): r for n, r in rep.items()} for rep in reps], "median": med,
          "ratio_16_vs_1": med["16"]["env_sps_vs_1"] if "16" in med else None, "target_16_vs_1": 4.0})


if __name__ == "__main__":
    main()
