"""Issue 17's mapping figures over several seeds: `agv map` per world and seed, then a table (mean
and range per world) on screen, summary.json and summary.png in the output folder.

    python scripts/mapping_seeds.py                       # the figure worlds, seeds 0 1 2, 2 at a time
    python scripts/mapping_seeds.py --seeds 0 1 2 3 4 --worlds maze arena
    python scripts/mapping_seeds.py --summary-only        # the table and plot of what is there

Each run is `agv map --world W --seed S --odom-noise 0.02,0.5` (lidar noise on), its map, PNG and
JSON in OUT/NAME_sS.*; a run whose JSON is already there is not run again. The seed draws the
sim's noise (lidar, odometry, movers), and through it the whole exploration: one seed is one
sample of what a user gets, so the figures are the mean and range over the seeds.
"""

from __future__ import annotations

import argparse
import json
import re
import statistics
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
# (name, world, extra agv map flags): the rows of scripts/mapping_figures.sh
WORLDS = {
    "arena": ("arena", []),
    "warehouse": ("warehouse", []),
    "warehouse_static": ("warehouse", ["--no-movers"]),
    "arena_dynamic": ("arena_dynamic", []),
    "maze": ("maze", []),
    "gen_clutter3": ("gen:clutter:seed=3:movers=0", []),
    "gen_office5": ("gen:office:seed=5:movers=0", []),
    "gen_warehouse3_movers": ("gen:warehouse:seed=3:movers=2", []),
    "gen_warehouse3_static": ("gen:warehouse:seed=3:movers=0", []),
}
# seeds 1 and 2 of each generated family (static): worlds nothing was tuned on; --worlds picks them
EXTRA = {f"gen_{fam}{n}": (f"gen:{fam}:seed={n}:movers=0", []) for fam in ("warehouse", "office", "clutter", "corridor")
         for n in (1, 2)}
# held out (first run in session 14, after the remap was chosen on the worlds above): for checking a
# change on worlds it was not chosen on
HELDOUT = {f"gen_{fam}{n}": (f"gen:{fam}:seed={n}:movers=0", [])
           for fam, seeds in (("corridor", (3, 4, 5, 6)), ("warehouse", (4, 5)), ("office", (3, 4)), ("clutter", (4, 5)))
           for n in seeds}
EXTRA.update(HELDOUT)
DEFAULT = list(WORLDS)
WORLDS.update(EXTRA)
TARGET = 0.90


def run_one(out: Path, name: str, seed: int) -> Path:
    js = out / f"{name}_s{seed}.json"
    if js.exists():
        return js
    world, extra = WORLDS[name]
    cmd = [str(ROOT / ".venv" / "bin" / "agv"), "map", "--world", world, "--seed", str(seed), "--odom-noise", "0.02,0.5",
           "--out", str(out / f"{name}_s{seed}.yaml"), "--json", str(js), *extra]
    with open(out / f"{name}_s{seed}.log", "w") as log:
        subprocess.run(["nice", "-n", "5", *cmd], stdout=log, stderr=subprocess.STDOUT, cwd=ROOT, check=False)
    return js


def summarise(out: Path, names: list[str]) -> list[dict]:
    rows = []
    for name in names:
        runs = []
        for js in sorted(out.glob(f"{name}_s*.json")):
            if not re.fullmatch(rf"{re.escape(name)}_s\d+\.json", js.name):
                continue  # warehouse_s* also matches warehouse_static_s0.json
            d = json.loads(js.read_text())
            # without the remap at the corrected headings (Mapper._remap_at_headings): the map it replaced
            before = d.get("iou_before_remap")
            runs.append({"seed": d["seed"], "iou": d["iou"], "explored": d["explored"], "outcome": d["outcome"],
                         "robot_s": d["robot_s"], "wall_s": d["wall_s"],
                         "remapped": before is not None, "iou_without_remap": d["iou"] if before is None else before})
        if not runs:
            continue
        runs.sort(key=lambda r: r["seed"])
        iou = [r["iou"] for r in runs]
        rows.append({"name": name, "world": WORLDS[name][0], "flags": WORLDS[name][1], "runs": runs,
                     "iou_mean": statistics.fmean(iou), "iou_min": min(iou), "iou_max": max(iou),
                     "remapped": sum(r["remapped"] for r in runs),
                     "iou_without_remap_mean": statistics.fmean(r["iou_without_remap"] for r in runs),
                     "at_target": sum(v >= TARGET for v in iou), "explored_min": min(r["explored"] for r in runs),
                     "not_done": [r["seed"] for r in runs if r["outcome"] != "done"]})
    return rows


def show(rows: list[dict], out: Path) -> None:
    from rich.console import Console
    from rich.table import Table

    t = Table(title=f"agv map over seeds (odometry 2 % / 0.5 deg/s, lidar noise on): {out}")
    for col in ("world", "seeds", "IoU mean", "range", f">= {TARGET}", "remapped: runs, mean without",
                "explored (least)", "not done (seed: outcome)"):
        t.add_column(col, justify="left" if col == "world" else "right")
    for r in rows:
        nd = ", ".join(f"{x['seed']}: {x['outcome']}" for x in r["runs"] if x["outcome"] != "done") or "-"
        t.add_row(" ".join([r["world"], *r["flags"]]), str(len(r["runs"])), f"{r['iou_mean']:.3f}",
                  f"{r['iou_min']:.3f}-{r['iou_max']:.3f}", f"{r['at_target']} of {len(r['runs'])}",
                  f"{r['remapped']}, {r['iou_without_remap_mean']:.3f}" if r["remapped"] else "-",
                  f"{100 * r['explored_min']:.1f} %", nd)
    Console(width=None if sys.stdout.isatty() else 160, emoji=False).print(t)


def plot(rows: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(max(6.0, 1.0 * len(rows) + 2), 4.5))
    for i, r in enumerate(rows):
        ys = [x["iou"] for x in r["runs"]]
        ax.scatter([i] * len(ys), ys, color="tab:blue", s=18, zorder=3)
        ax.plot([i - 0.3, i + 0.3], [r["iou_mean"]] * 2, color="black", lw=2)
    ax.axhline(TARGET, color="tab:red", ls="--", lw=1, label=f"issue 17's target ({TARGET})")
    ax.set_xticks(range(len(rows)), [r["name"] for r in rows], rotation=30, ha="right")
    ax.set_ylabel("occupied-cell IoU (observable region)")
    ax.set_title("agv map: one dot per seed, the bar is the mean")
    ax.legend(loc="lower left")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--worlds", nargs="+", default=DEFAULT, choices=list(WORLDS), metavar="NAME",
                    help=f"from: {', '.join(WORLDS)}")
    ap.add_argument("--out", type=Path, default=ROOT / "runs" / "mapping" / "seeds")
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--summary-only", action="store_true")
    a = ap.parse_args()
    if a.jobs < 1:
        print("--jobs must be at least 1", file=sys.stderr)
        return 2
    a.out.mkdir(parents=True, exist_ok=True)
    if not a.summary_only:
        from rich.progress import Progress

        jobs = [(n, s) for n in a.worlds for s in a.seeds]
        with Progress() as bar, ThreadPoolExecutor(a.jobs) as pool:
            task = bar.add_task("agv map runs", total=len(jobs))
            for _ in pool.map(lambda j: run_one(a.out, *j), jobs):
                bar.advance(task)
    rows = summarise(a.out, a.worlds)
    if not rows:
        print(f"no runs in {a.out}", file=sys.stderr)
        return 2
    show(rows, a.out)
    (a.out / "summary.json").write_text(json.dumps(rows, indent=1))
    plot(rows, a.out / "summary.png")
    print(f"summary: {a.out / 'summary.json'}, {a.out / 'summary.png'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
