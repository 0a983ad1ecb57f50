"""`agv map` end to end on a small room (a real process), and the map it saves read back by the
planner's map_server importer."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np

from common.grid import FREE, OCCUPIED, UNKNOWN, load_map_server, save_map_server

AGV = [sys.executable, "-m", "services.cli"]

ROOM = """
name = "room"
bounds = [-1.5, -1.25, 1.5, 1.25]
perimeter = true
start = [-0.7, -0.5, 0.0]
[[box]]
center = [0.6, 0.35]
size = [0.5, 0.4]
yaw = 0.0
"""


def test_map_server_round_trip_through_the_planners_importer(tmp_path):
    from services.global_planner.core import AStarPlanner, PlannerConfig, PlanningContext
    from services.mapper.core import LogOddsGrid, MapperConfig

    g = LogOddsGrid(MapperConfig(), center=(0.0, 0.0), size=3.0)
    angles = np.linspace(-1.5, 1.5, 200)
    for _ in range(4):  # four passes make a cell free (-0.4 each, free below logit(0.196) = -1.41)
        g.integrate((0.0, 0.0, 0.0), 1.0 + 0.2 * np.cos(3 * angles), angles)
    grid = g.to_grid()
    assert {FREE, OCCUPIED, UNKNOWN} <= set(np.unique(grid.data).tolist())
    save_map_server(grid, tmp_path / "site.yaml")
    back = load_map_server(tmp_path / "site.yaml")
    assert np.array_equal(back.data, grid.data)
    assert back.resolution == grid.resolution and np.allclose(back.origin, grid.origin)
    # the planner plans on it as on any map (unknown blocked)
    ctx = PlanningContext.from_grid(back, PlannerConfig())
    assert ctx.cm.blocked[back.data == UNKNOWN].all()
    res = AStarPlanner(PlannerConfig(margin=0.0)).plan(ctx, (0.05, 0.0), (0.45, 0.3))
    assert res.status == "ok", res.detail


def test_agv_map_end_to_end(tmp_path):
    world = tmp_path / "room.toml"
    world.write_text(ROOM)
    out = tmp_path / "site.yaml"
    figures = tmp_path / "f.json"
    run = subprocess.run(AGV + ["map", "--world", str(world), "--out", str(out), "--max-minutes", "3",
                                "--json", str(figures)], capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr[-2000:]
    assert "IoU" in run.stdout and "explored" in run.stdout
    f = json.loads(figures.read_text())
    assert f["outcome"] == "done"
    assert f["iou"] >= 0.85 and f["explored"] >= 0.95
    # the pose graph ran: key scans, and the map before its final optimisation kept for comparison
    assert f["pose_graph_nodes"] > 5 and f["loop_edges"] >= 0 and 0.0 <= f["iou_before_loop_closure"] <= 1.0
    assert f["odom_noise"] == [0.02, 0.5] and f["lidar_noise"]
    # the final map's own poses against the truth, next to the live pose's (a small room: both a few cm)
    assert 0.0 < f["final_pose_error_p50_m"] <= f["final_pose_error_p95_m"] < 0.05
    assert f["pose_error_p95_m"] < 0.05
    grid = load_map_server(out)
    assert (tmp_path / "site.pgm").exists() and (tmp_path / "site.png").stat().st_size > 10_000
    assert (grid.data == OCCUPIED).sum() > 100 and (grid.data == FREE).sum() > 1000
    # agv plan reads the saved map (the planner's importer), and plans across the room
    plan = subprocess.run(AGV + ["plan", "--map", str(out), "--start", "-0.7", "-0.5", "--goal", "0.9", "-0.6",
                                 "--algo", "astar"], capture_output=True, text=True, timeout=120)
    assert plan.returncode == 0, plan.stderr
    assert json.loads(plan.stdout)["status"] == "ok"


def test_agv_map_bad_arguments_are_one_line(tmp_path):
    cases = [
        ["map", "--world", "no_such_world", "--out", str(tmp_path / "a.yaml")],
        ["map", "--world", "arena", "--out", str(tmp_path / "a.pgm")],
        ["map", "--world", "arena", "--out", str(tmp_path / "nope" / "a.yaml")],
        ["map", "--world", "arena", "--out", str(tmp_path / "a.yaml"), "--odom-noise", "0.02"],
        ["map", "--world", "arena", "--out", str(tmp_path / "a.yaml"), "--max-minutes", "0"],
        ["map", "--world", "arena", "--out", str(tmp_path / "a.yaml"), "--controller", "nope"],
    ]
    for args in cases:
        r = subprocess.run(AGV + args, capture_output=True, text=True, timeout=120)
        assert r.returncode == 2, (args, r.stderr)
        lines = [ln for ln in r.stderr.splitlines() if ln.strip() and not ln.startswith("pybullet build")]
        assert len(lines) == 1 and lines[0].startswith("error:"), (args, r.stderr)
    assert not list(tmp_path.glob("*.yaml"))


def test_agv_map_prints_a_generated_worlds_name_as_written(tmp_path):
    # rich reads ":office:" as an emoji code; the table must name the world the user typed
    world = "gen:office:seed=5:movers=0"
    run = subprocess.run(AGV + ["map", "--world", world, "--out", str(tmp_path / "o.yaml"), "--max-minutes", "0.05"],
                         capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr[-2000:]
    assert f"agv map {world}" in run.stdout and "\U0001f3e2" not in run.stdout + run.stderr
