"""gen: worlds through the real commands, as processes: `agv world gen` (TOML and PNG, the same world
in another process), `agv sim --snapshot`, `agv plan`, `agv eval` with a generated scenario world,
`agv train local|global` refusing benchmark seeds and bad names (one line, exit 2), and the demo's
goals for a generated world. Each command takes its cheapest path (no training, one short episode)."""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys

import numpy as np
import pytest

from services.sim import procgen
from services.sim.world import load_world

AGV = [sys.executable, "-m", "services.cli"]


def agv(*args: str, cwd=None, timeout: float = 240) -> subprocess.CompletedProcess:
    env = dict(os.environ, PYTHONHASHSEED="12345")  # another hash salt than this process: no hash() in worlds
    return subprocess.run([*AGV, *args], capture_output=True, text=True, timeout=timeout, cwd=cwd, env=env)


def one_line_error(p: subprocess.CompletedProcess, fragment: str) -> None:
    lines = [ln for ln in p.stderr.splitlines() if ln.strip() and not ln.startswith("pybullet build")]
    assert p.returncode == 2 and len(lines) == 1 and fragment in lines[0], (p.returncode, p.stderr)
    assert "Traceback" not in p.stderr


def test_world_gen_writes_the_same_world_as_its_gen_name(tmp_path):
    toml, png = tmp_path / "w.toml", tmp_path / "w.png"
    p = agv("world", "gen", "warehouse", "--seed", "12", "--param", "aisle=1.0", "--param", "movers=2",
            "--out", str(toml), "--snapshot", str(png))
    assert p.returncode == 0, p.stderr
    assert p.stdout.split() == [str(toml), str(png)] and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    here = load_world("gen:warehouse:seed=12:aisle=1.0:movers=2")
    there = load_world(str(toml))
    assert dataclasses.replace(there, source=here.source) == here and len(here.movers) == 2
    p = agv("world", "gen", "gen:clutter:seed=3:n=12")  # a gen: name, TOML on stdout
    assert p.returncode == 0 and 'name = "gen:clutter:seed=3:n=12"' in p.stdout and p.stdout.count("[[") == 12
    one_line_error(agv("world", "gen", "warehouse", "--param", "aisle=0.5"), "aisle=0.5 is outside 0.8..1.6")


def test_sim_and_plan_take_gen_worlds(tmp_path):
    png = tmp_path / "x.png"
    p = agv("sim", "--world", "gen:clutter:seed=3", "--snapshot", str(png))
    assert p.returncode == 0 and png.is_file(), p.stderr
    w = procgen.generate("corridor", 2)
    gx, gy = procgen.valid_goals(w, 1, np.random.default_rng(0), min_distance=3.0, margin=0.15)[0]
    p = agv("plan", "--world", "gen:corridor:seed=2", "--start", str(w.start[0]), str(w.start[1]),
            "--goal", str(gx), str(gy), "--algo", "astar")
    assert p.returncode == 0, p.stderr
    plan = json.loads(p.stdout)
    assert plan["status"] == "ok" and plan["points"][-1] == pytest.approx([gx, gy], abs=1e-3)
    assert plan["length"] >= 3.0


def test_eval_runs_a_scenario_file_in_a_generated_world(tmp_path):
    name = "gen:clutter:seed=3"
    w = load_world(name)
    gx, gy = procgen.valid_goals(w, 1, np.random.default_rng(0), min_distance=1.5, margin=0.15)[0]
    scen = tmp_path / "s.json"
    scen.write_text(json.dumps({"world": name, "time_limit": 3.0,
                                "episodes": [{"start": list(w.start), "goal": [float(gx), float(gy)], "seed": 0}]}))
    out = tmp_path / "r.json"
    p = agv("eval", str(scen), "--planner", "astar", "--controller", "pid", "--out", str(out))
    assert p.returncode in (0, 1), p.stderr  # 1: the job ran, the goal was not reached in 3 s
    res = json.loads(out.read_text())
    assert res["world"] == name and res["summary"]["episodes"] == 1
    assert res["episodes"][0]["outcome"] in ("reached", "timeout")


def test_training_refuses_benchmark_seeds_and_bad_gen_names(tmp_path):
    first = procgen.BENCHMARK_SEED_MIN
    # were a check broken, these would train: keep such a run to seconds, and out of the tree
    short = ["--steps", "20", "--out", str(tmp_path / "run")]
    local = [*short, "--max-minutes", "0.05", "--eval-every", "10", "--eval-episodes", "1", "--final-eval", "1"]
    one_line_error(agv("train", "local", "--world", f"gen:clutter:seed={first}", *local), "reserved for the benchmark")
    one_line_error(agv("train", "global", "--world", f"gen:office:seed={first + 1}", *short), "reserved for the benchmark")
    one_line_error(agv("train", "local", "--world", "open8x8,gen:clutter:n=99", *local), "n=99 is outside 5..20")


def test_demo_draws_its_goals_in_a_generated_world():
    """agv demo's own path is processes and minutes; its world check and goal choice are what a
    generated world changes, so they are run here (the processes are agv sim etc., tested above)."""
    from services.stack.cli import _check_world, _default_goals

    for name in ("gen:office:seed=4", "gen:warehouse:seed=2:movers=2", "gen:clutter:seed=5"):
        _check_world(name)
        goals = _default_goals(name)
        w = load_world(name)
        assert len(goals) == 4 and goals == _default_goals(name)
        reach = procgen.reach(w, 0.15)  # the planner's inflation: the demo's planner can reach them
        for gx, gy in goals:
            r, c = reach.grid.world_to_cell(gx, gy)
            assert reach.mask[int(r), int(c)] and np.hypot(gx - w.start[0], gy - w.start[1]) >= 2.0, (name, gx, gy)
