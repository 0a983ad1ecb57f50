"""`agv bench nav`: the generated navigation benchmark (services/stack/benchmarks/nav.py).

Every method runs the same episodes in-process (NavStack, lockstep), here or in ``--jobs`` spawned
worker processes (JSON text in and out, one torch / BLAS thread each, no zenoh session). Prints
one table per family (rows per difficulty: aisle width, density, corridor width; static and with
movers), writes DIR/bench_nav.json (config, suite, summaries per family row, cell and method,
every episode) and DIR/bench_nav.png (success per family, grouped by method; warehouse per aisle).
"""

from __future__ import annotations

import dataclasses
import json
import os
import sys
import time
from pathlib import Path
from typing import Annotated, Any

import typer

from services.cliutil import fail

bench = typer.Typer(no_args_is_help=True, add_completion=False, help="Benchmarks on generated worlds.")

_BLAS_ENV = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


@bench.command("nav")
def nav_cmd(
    methods: Annotated[str, typer.Option(help="PLANNER+CONTROLLER,... with any registry names (planners: the "
                                              "global planner's registry and direct; controllers: the "
                                              "local controller's)")] = "sac+oddpg,astar+oddpg,astar+pid,"
                                                                         "astar+dwa,direct+oddpg",
    families: Annotated[str, typer.Option(help="comma list of warehouse, clutter, corridor, office")] =
        "warehouse,clutter,corridor,office",
    quick: Annotated[bool, typer.Option("--quick", help="1 world per cell, 2 episodes per world (36 episodes "
                                                        "per method), unless sizes are given")] = False,
    worlds_per_cell: Annotated[int | None, typer.Option(help="K generated worlds per cell (default 5; quick 1)")] = None,
    episodes_per_world: Annotated[int | None, typer.Option(help="M (start, goal) pairs per world "
                                                                "(default 4; quick 2)")] = None,
    odom_noise: Annotated[str | None, typer.Option(help="VELOCITY_ERROR,DRIFT_DEG_S, e.g. 0.02,0.5: 2% velocity "
                                                        "error per step, 0.5 deg/s heading drift (off by "
                                                        "default)")] = None,
    localize: Annotated[bool, typer.Option("--localize", help="with --odom-noise: the stack drives on the pose "
                                           "localised on the world's map from the scans, not on the odometry")] = False,
    map_dir: Annotated[str | None, typer.Option("--map-dir", help="with --localize: built maps, one per site "
                                                "(scripts/bench_site_maps.sh writes them with agv map), planned "
                                                "and localised on in place of each world's raster")] = None,
    jobs: Annotated[int, typer.Option(help="worker processes (spawned, one thread each); 1 = this process")] = 1,
    out: Annotated[str | None, typer.Option(help="output folder (default runs/bench_nav-<time>)")] = None,
    controller_weights: Annotated[str | None, typer.Option(
        help="weights file for every method's learned controller (default: the shipped ones; pid and dwa "
             "take none)")] = None,
) -> None:
    """Run the generated benchmark: success, collision, timeout, SPL, pid / override share and plan
    stages per family, per difficulty and per method, lidar noise on (0.01 m, 1% dropouts)."""
    from services.local_controller.core import CONTROLLERS
    from services.stack.benchmarks import nav
    from services.stack.cli import planner_choices
    from services.stack.core import DIRECT

    try:
        method_list = nav.parse_methods(methods, planner_choices() + (DIRECT,), tuple(CONTROLLERS))
    except ValueError as e:
        fail(str(e))
    if controller_weights is not None:
        if not Path(controller_weights).is_file():
            fail(f"--controller-weights {controller_weights}: no such file")
        method_list = [dataclasses.replace(x, controller_weights=controller_weights) for x in method_list]
    fams = [f.strip() for f in families.split(",") if f.strip()]
    bad = [f for f in fams if f not in nav.FAMILIES]
    if bad or not fams:
        fail(f"--families: unknown family {bad[0]!r} (families: {', '.join(nav.FAMILIES)})" if bad
             else "--families: none given")
    k = worlds_per_cell if worlds_per_cell is not None else (nav.QUICK_WORLDS if quick else nav.FULL_WORLDS)
    m = episodes_per_world if episodes_per_world is not None else (nav.QUICK_EPISODES if quick else nav.FULL_EPISODES)
    if not 1 <= k <= nav.MAX_WORLDS:
        fail(f"--worlds-per-cell must be 1..{nav.MAX_WORLDS}, got {k}")
    if not 1 <= m <= nav.MAX_EPISODES:
        fail(f"--episodes-per-world must be 1..{nav.MAX_EPISODES}, got {m}")
    if not 1 <= jobs <= 64:
        fail(f"--jobs must be 1..64, got {jobs}")
    noise = None
    if localize and odom_noise is None:
        fail("--localize corrects the odometry's drift: give --odom-noise too (e.g. 0.02,0.5)")
    if map_dir is not None and not localize:
        fail("--map-dir goes with --localize (the robot localises on the built maps)")
    if odom_noise is not None:
        try:
            noise = dataclasses.replace(nav.OdomNoise.parse(odom_noise), localize=localize,
                                        map_dir=str(Path(map_dir).resolve()) if map_dir else None)
        except ValueError as e:
            fail(str(e))
    folder = Path(out) if out else Path("runs") / f"bench_nav-{time.strftime('%Y%m%d-%H%M%S')}"
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        fail(f"--out {folder}: {e.strerror or e}")
    _preflight(method_list)

    from rich.console import Console

    from common.node import setup_logging

    setup_logging("WARNING")
    err = Console(stderr=True, width=None if sys.stderr.isatty() else 140)
    t0 = time.perf_counter()
    suite = nav.build_suite(fams, k, m)
    if map_dir is not None:
        missing = sorted({nav.site_map_name(t.world) for t in suite.tasks
                          if not (Path(map_dir) / nav.site_map_name(t.world)).is_file()})
        if missing:
            fail(f"--map-dir {map_dir}: no built map for {len(missing)} site(s), e.g. {missing[0]} "
                 f"(scripts/bench_site_maps.sh {map_dir} builds them)")
    n_cells = len(suite.cells)
    err.print(f"bench nav: {n_cells} cells x {k} worlds x {m} episodes = {suite.n_episodes} episodes per method, "
              f"{len(method_list)} methods ({', '.join(x.name for x in method_list)}): "
              f"{suite.n_episodes * len(method_list)} episodes; lidar noise {nav.LIDAR_NOISE_STD} m, "
              f"{nav.LIDAR_DROPOUT:.0%} dropouts; odometry noise "
              + (f"{noise.velocity_error:g} velocity error, {noise.drift_deg_s:g} deg/s drift"
                 + (", localised on the " + ("built maps" if noise.map_dir else "world's map") if noise.localize else "")
                 if noise else "off")
              + f"; {jobs} job{'s' if jobs > 1 else ''}")
    records = _run(suite, method_list, noise, jobs, err)
    wall = time.perf_counter() - t0
    records = nav.sort_records(records, suite, method_list)
    agg = nav.aggregate(records, suite, method_list)
    doc = {"benchmark": "nav", "version": 1,
           "config": {"methods": [x.name for x in method_list], "families": list(suite.families), "quick": quick,
                      "controller_weights": controller_weights, "worlds_per_cell": k, "episodes_per_world": m, "jobs": jobs,
                      "lidar_noise": {"sigma": nav.LIDAR_NOISE_STD, "dropout": nav.LIDAR_DROPOUT},
                      "odom_noise": None if noise is None else {"velocity_error": noise.velocity_error,
                                                                "drift_deg_s": noise.drift_deg_s,
                                                                "localize": noise.localize,
                                                                "map_dir": noise.map_dir},
                      "suite_sha256": nav.fingerprint(suite), "seed_base": nav.SEED_BASE, "benchmark_seed_min": nav.procgen.BENCHMARK_SEED_MIN,
                      "min_goal_distance": nav.MIN_GOAL_DISTANCE, "ground_truth_tol": nav.GROUND_TRUTH_TOL},
           "episodes_per_method": suite.n_episodes, "wall_s": round(wall, 1),
           "method_wall_s": {x.name: round(sum(r["wall_s"] for r in records if r["method"] == x.name), 1)
                             for x in method_list},
           **agg, "suite": suite.to_json(), "episodes": records}
    path = folder / "bench_nav.json"
    path.write_text(json.dumps(nav.json_safe(doc), indent=1) + "\n")
    png = _plot(agg, suite, method_list, folder / "bench_nav.png", noise)
    out_console = Console(width=None if sys.stdout.isatty() else 140)
    for t in _tables(agg, suite, method_list):
        out_console.print(t)
    err.print(f"{suite.n_episodes * len(method_list)} episodes in {wall:.0f} s wall time; wrote {path} and {png}")


def _preflight(methods) -> None:
    """Build each method's planner and controller once, so a missing weights file is one line now,
    not a worker's traceback an hour in."""
    from services.local_controller.core import make_controller
    from services.stack.core import make_stack_planner

    for x in methods:
        try:
            make_stack_planner(x.planner)
            make_controller(x.controller, x.controller_weights)
        except ValueError as e:
            fail(f"--methods {x.name}: {e}")


def _run(suite, methods, noise, jobs: int, console) -> list[dict[str, Any]]:
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        TextColumn,
        TimeElapsedColumn,
        TimeRemainingColumn,
    )

    from services.stack.benchmarks import nav

    items = [(t, x) for t in suite.tasks for x in methods]
    total = suite.n_episodes * len(methods)
    reached = {x.name: 0 for x in methods}
    done = {x.name: 0 for x in methods}
    records: list[dict[str, Any]] = []

    def stats() -> str:
        return "  ".join(f"{n} {reached[n]}/{done[n]}" for n in reached)

    with Progress(TextColumn("[bold]bench nav"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                  TimeRemainingColumn(), TextColumn("{task.fields[stats]}"), console=console) as prog:
        bar = prog.add_task("bench nav", total=total, stats="")

        def count(recs: list[dict[str, Any]]) -> None:
            for r in recs:
                done[r["method"]] += 1
                reached[r["method"]] += r["outcome"] == "reached"
            prog.update(bar, advance=len(recs), stats=stats())

        if jobs == 1:
            nav.init_worker()
            for t, x in items:
                records += nav.run_task(t, x, noise, on_episode=lambda r: count([r]))
            return records
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor, as_completed

        saved = {k: os.environ.get(k) for k in _BLAS_ENV}
        os.environ.update({k: "1" for k in _BLAS_ENV})  # the spawned workers inherit it
        try:
            with ProcessPoolExecutor(max_workers=jobs, mp_context=multiprocessing.get_context("spawn"),
                                     initializer=nav.init_worker) as ex:
                futs = [ex.submit(nav.work, nav.payload(t, x, noise)) for t, x in items]
                for f in as_completed(futs):
                    recs = json.loads(f.result())
                    records += recs
                    count(recs)
        finally:
            for key, v in saved.items():
                if v is None:
                    os.environ.pop(key, None)
                else:
                    os.environ[key] = v
    return records


def _pct(v) -> str:
    return "-" if v is None else f"{100 * v:.0f}%"


def _stages(shares: dict[str, float]) -> str:
    return " ".join(f"{k} {100 * v:.0f}" for k, v in sorted(shares.items(), key=lambda kv: -kv[1]))


def _tables(agg, suite, methods):
    from rich.table import Table

    tables = []
    for fam in suite.families:
        cells = [c for c in suite.cells if c.family == fam]
        t = Table(title=f"{fam}" + (" (per aisle width)" if fam == "warehouse" else ""), title_justify="left")
        for col in ("row", "method", "n", "success", "collision", "timeout", "no_path", "SPL", "pid", "override",
                    "plan stages %"):
            t.add_column(col, justify="left" if col in ("row", "method", "plan stages %") else "right")

        def rows(t, label: str, per_method: dict[str, dict]) -> None:
            for i, x in enumerate(methods):
                s = per_method.get(x.name)
                if s is None:
                    continue
                t.add_row(label if i == 0 else "", x.name, str(s["episodes"]), _pct(s["success_rate"]),
                          _pct(s["collision_rate"]), _pct(s["timeout_rate"]), _pct(s["no_path_rate"]),
                          f"{s['spl']:.2f}", _pct(s["pid_share"]), _pct(s["override_share"]),
                          _stages(s["stage_shares"]))
            t.add_section()

        for c in cells:
            label = c.difficulty.label + (f" +{c.movers} movers" if c.movers else "")
            rows(t, label, agg["cells"][c.key]["methods"])
        if len({c.difficulty_index for c in cells}) > 1:
            for group in (fam, f"{fam}+movers"):
                if group in agg["families"]:
                    rows(t, "all" + (" +movers" if group.endswith("+movers") else " static"), agg["families"][group])
        tables.append(t)
    return tables


def _plot(agg, suite, methods, path: Path, noise) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    groups = list(agg["families"])
    wh = [c for c in suite.cells if c.family == "warehouse"]
    ncols = 2 if wh else 1
    fig, axes = plt.subplots(1, ncols, figsize=(7 * ncols, 4.5), squeeze=False)
    width = 0.8 / max(len(methods), 1)

    def bars(ax, labels, value) -> None:
        x = np.arange(len(labels))
        for i, mth in enumerate(methods):
            ys = [value(lbl, mth.name) for lbl in labels]
            ax.bar(x + (i - (len(methods) - 1) / 2) * width, [np.nan if y is None else 100 * y for y in ys],
                   width, label=mth.name)
        ax.set_xticks(x)
        ax.set_xticklabels(labels, rotation=30, ha="right", fontsize=8)
        ax.set_ylim(0, 105)
        ax.set_ylabel("success (%)")
        ax.grid(axis="y", alpha=0.3)

    def fam_value(g, name):
        s = agg["families"][g].get(name)
        return None if s is None else s["success_rate"]

    bars(axes[0][0], groups, fam_value)
    axes[0][0].set_title("success per family (static / +movers)")
    axes[0][0].legend(fontsize=7)
    if wh:
        keys = [c.key for c in wh]

        def cell_value(key, name):
            s = agg["cells"][key]["methods"].get(name)
            return None if s is None else s["success_rate"]

        bars(axes[0][1], keys, cell_value)
        axes[0][1].set_xticklabels([c.difficulty.label.replace("aisle ", "") + (" +mov" if c.movers else "")
                                    for c in wh], rotation=30, ha="right", fontsize=8)
        axes[0][1].set_title("warehouse: success per aisle width")
    n = suite.n_episodes
    fig.suptitle(f"agv bench nav: {n} episodes per method, lidar noise 0.01 m / 1% dropouts"
                 + (f", odometry noise {noise.velocity_error:g} / {noise.drift_deg_s:g} deg/s"
                    + (", localised" if noise.localize else "") if noise else ""),
                 fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def register(app: typer.Typer) -> None:
    app.add_typer(bench, name="bench")
