"""One table of planner x controller on a scenario set, in-process lockstep (the same cores as the
services): success, collision, SPL, and who acted: ``pid_share`` (the fraction of executed commands
the controller's PID decided) and ``override_share`` (the fraction the waypoint follower's safety
stop, braking cap, spin recovery or mover shield changed). Prints JSON (stdout) and a rich table
(stderr); writes runs/compare-<set>.json and a PNG of success / collision / SPL.

    python bench/compare.py --world arena_dynamic --episodes 100
    python bench/compare.py --scenarios arena_dynamic_seed2 --planners sac,astar --controllers oddpg,oddpg-actor

Any names of the registries work: planners from services.global_planner.core.PLANNERS plus
``direct`` (one waypoint at the goal), controllers from services.local_controller.core.CONTROLLERS.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

PLANNERS = ("sac", "astar", "direct")
CONTROLLERS = ("oddpg", "oddpg-actor", "ddpg", "pid", "dwa")


def run(scenarios: str, episodes: int, planners, controllers) -> dict:
    from rich.progress import Progress

    from services.stack.core import NavStack
    from services.stack.metrics import load_scenarios, summarize
    from services.stack.scenarios import resolve_scenarios

    scen = load_scenarios(resolve_scenarios(scenarios))
    eps = scen.episodes[:episodes]
    table: dict[str, dict] = {}
    with Progress(transient=True) as prog:
        task = prog.add_task(scenarios, total=len(planners) * len(controllers) * len(eps))
        for p in planners:
            for c in controllers:
                try:
                    stack = NavStack(scen.world, p, c)
                except ValueError as e:  # weights missing
                    table[f"{p}+{c}"] = {"error": str(e)}
                    prog.advance(task, len(eps))
                    continue
                t0 = time.perf_counter()
                res = []
                for e in eps:
                    res.append(stack.run_episode(e, scen.time_limit))
                    prog.advance(task)
                stack.close()
                s = summarize(res)
                s["wall_s"] = round(time.perf_counter() - t0, 1)
                table[f"{p}+{c}"] = s
    return {"scenarios": scenarios, "world": scen.world, "episodes": len(eps), "results": table}


def _pct(x: float | None) -> str:
    return "-" if x is None else f"{x:.0%}"


def show(doc: dict) -> None:
    from rich.console import Console
    from rich.table import Table

    cols = ("planner + controller", "success", "collision", "timeout", "no_path", "SPL", "time to goal (s)",
            "replans", "pid_share", "override_share")
    t = Table(title=f"{doc['scenarios']} ({doc['world']}): {doc['episodes']} episodes")
    for col in cols:
        t.add_column(col, justify="left" if col.startswith("planner") else "right")
    for name, s in doc["results"].items():
        if "error" in s:
            t.add_row(name, s["error"], *[""] * (len(cols) - 2))
            continue
        t.add_row(name, _pct(s["success_rate"]), _pct(s["collision_rate"]), _pct(s["timeout_rate"]),
                  _pct(s["no_path_rate"]), f"{s['spl']:.3f}",
                  "-" if s["mean_time_to_goal"] is None else f"{s['mean_time_to_goal']:.1f}", f"{s['mean_replans']:.2f}",
                  _pct(s["pid_share"]), _pct(s["override_share"]))
    Console(stderr=True, width=None if sys.stderr.isatty() else 140).print(t)


def plot(doc: dict, out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    names = [n for n, s in doc["results"].items() if "error" not in s]
    vals = {k: [doc["results"][n][k] for n in names] for k in ("success_rate", "collision_rate", "spl")}
    x = np.arange(len(names))
    fig, ax = plt.subplots(figsize=(max(6, len(names) * 0.8), 4))
    for i, (k, v) in enumerate(vals.items()):
        ax.bar(x + (i - 1) * 0.27, v, 0.27, label=k)
    ax.set_xticks(x, names, rotation=40, ha="right")
    ax.set_ylim(0, 1.05)
    ax.set_title(f"{doc['scenarios']}: planner + controller ({doc['episodes']} episodes)")
    ax.legend()
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)


def _names(text: str, known: tuple[str, ...], what: str) -> list[str]:
    names = [n.strip() for n in text.split(",") if n.strip()]
    bad = [n for n in names if n not in known]
    if not names or bad:
        _fail(f"--{what} must be a comma-separated list of {', '.join(known)}; got {text!r}")
    return names


def _fail(msg: str) -> None:
    print(f"compare.py: error: {msg}", file=sys.stderr)
    sys.exit(2)


def main(argv: list[str] | None = None) -> None:
    from services.global_planner.core import PLANNERS as PLANNER_REGISTRY
    from services.local_controller.core import CONTROLLERS as CONTROLLER_REGISTRY
    from services.stack.core import DIRECT
    from services.stack.metrics import ScenarioError, load_scenarios
    from services.stack.scenarios import resolve_scenarios

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    where = ap.add_mutually_exclusive_group()
    where.add_argument("--world", help="a world's shipped scenario set (default arena)")
    where.add_argument("--scenarios", help="a shipped scenario set name (e.g. arena_dynamic_seed2) or a JSON path")
    ap.add_argument("--episodes", type=int, default=100, help="the first N episodes of the set")
    ap.add_argument("--planners", default=",".join(PLANNERS), help="comma-separated planner names")
    ap.add_argument("--controllers", default=",".join(CONTROLLERS), help="comma-separated controller names")
    a = ap.parse_args(argv)
    planners = _names(a.planners, (*PLANNER_REGISTRY, DIRECT), "planners")
    controllers = _names(a.controllers, tuple(CONTROLLER_REGISTRY), "controllers")
    if a.episodes < 1:
        _fail(f"--episodes must be at least 1, got {a.episodes}")
    scenarios = a.scenarios or a.world or "arena"
    try:
        load_scenarios(resolve_scenarios(scenarios))  # a bad set fails here, before any world loads
    except ScenarioError as e:
        _fail(str(e))
    doc = run(scenarios, a.episodes, planners, controllers)
    show(doc)
    out = Path("runs")
    out.mkdir(exist_ok=True)
    stem = Path(scenarios).stem
    (out / f"compare-{stem}.json").write_text(json.dumps(doc, indent=1) + "\n")
    plot(doc, out / f"compare-{stem}.png")
    json.dump(doc, sys.stdout, indent=1)
    sys.stdout.write("\n")


if __name__ == "__main__":
    main()
