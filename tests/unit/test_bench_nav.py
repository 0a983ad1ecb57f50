"""`agv bench nav` (services/stack/benchmarks/nav.py, services/stack/bench_cli.py): the suite is fixed
(the same episodes from two builds with every cache cleared), uses only the reserved benchmark seeds
(refuses others; training refuses every world it names), includes 0.9 and 1.0 m aisles, draws
reachable pairs >= 2 m apart off the movers' routes; lidar noise is the benchmark's (0.01 m, 1%
dropouts) on the scans; odometry noise drifts the pose the stack sees; a tiny run through the CLI
writes the JSON (per-family rows, every episode) and the PNG; bad options are one line, rc 2."""

from __future__ import annotations

import json
import math
import subprocess
import sys

import numpy as np
import pytest

from common.messages import LaserScan, Odometry
from services.sim import procgen
from services.stack.benchmarks import nav

AGV = [sys.executable, "-m", "services.cli"]
FEW = dict(worlds_per_cell=1, episodes_per_world=2)


def _clear_caches() -> None:
    procgen._generate.cache_clear()
    procgen._REACH.clear()


def test_the_suite_is_the_same_episodes_twice():
    _clear_caches()
    a = nav.build_suite(**FEW)
    _clear_caches()
    b = nav.build_suite(**FEW)
    assert a.to_json() == b.to_json()
    assert nav.fingerprint(a) == nav.fingerprint(b)
    assert nav.fingerprint(a) != nav.fingerprint(nav.build_suite(worlds_per_cell=1, episodes_per_world=1))
    assert a.n_episodes == 18 * 2 and len(a.cells) == 18
    # and the episodes are not all alike: distinct starts and goals across the worlds
    pairs = {(e.start, e.goal) for t in a.tasks for e in t.episodes}
    assert len(pairs) == 9 * 2  # a cell's movers variant repeats its static pairs, nothing else repeats
    # the default is the full suite: K and M larger than the quick one's
    assert (nav.FULL_WORLDS, nav.FULL_EPISODES) > (nav.QUICK_WORLDS, nav.QUICK_EPISODES)


def test_every_world_is_a_reserved_benchmark_seed_that_training_refuses():
    suite = nav.build_suite(**FEW)
    for t in suite.tasks:
        assert procgen.is_benchmark_seed(procgen.parse_gen_name(t.world).seed), t.world
        with pytest.raises(procgen.GenError, match="reserved for the benchmark"):
            procgen.check_training_world(t.world)


def test_the_builder_refuses_a_seed_outside_the_reserved_range(monkeypatch):
    monkeypatch.setattr(nav, "SEED_BASE", procgen.BENCHMARK_SEED_MIN - 1)
    with pytest.raises(nav.SuiteError, match="outside the reserved benchmark range"):
        nav.build_suite(["office"], worlds_per_cell=2, episodes_per_world=1)
    with pytest.raises(nav.SuiteError):
        nav.check_benchmark_world("arena")


def test_warehouse_has_0_9_and_1_0_m_aisles_static_and_with_movers():
    suite = nav.build_suite(["warehouse"], worlds_per_cell=1, episodes_per_world=1)
    aisles = {}
    for t in suite.tasks:
        spec = procgen.parse_gen_name(t.world)
        info = procgen.generate_info(spec.family, spec.seed, **dict(spec.params))
        aisles.setdefault(info.params.aisle, set()).add(len(info.world.movers))
    assert {0.9, 1.0} <= set(aisles)
    assert aisles[0.9] == {0, 2} and aisles[1.0] == {0, 2}


def test_pairs_are_reachable_apart_and_off_the_movers_routes():
    suite = nav.build_suite(["clutter", "corridor"], worlds_per_cell=2, episodes_per_world=3)
    for t in suite.tasks:
        world = procgen.load_gen(t.world)
        pts = procgen.reachable_points(world)
        for e in t.episodes:
            (sx, sy, _), (gx, gy) = e.start, e.goal
            assert math.hypot(gx - sx, gy - sy) >= nav.MIN_GOAL_DISTANCE
            assert np.hypot(pts[:, 0] - gx, pts[:, 1] - gy).min() < 1e-3  # a reachable cell centre
            assert np.hypot(pts[:, 0] - sx, pts[:, 1] - sy).min() < 0.05
            for m in world.movers:
                assert nav._route_distance(m, sx, sy) >= nav._mover_extent(m.shape) + 0.2 + nav.MOVER_KEEP - 1e-9


def test_the_stack_scans_with_the_benchmark_lidar_noise():
    suite = nav.build_suite(["clutter"], worlds_per_cell=1, episodes_per_world=1)
    stack = nav.make_stack(suite.tasks[0].world, nav.Method("astar", "pid"))
    try:
        core = stack.core
        out = stack.sim.reset(seed=5, start=suite.tasks[0].episodes[0].start)
        assert any(isinstance(m, LaserScan) for _, m in out)
        bench_cfg = core.lidar_cfg
        core.lidar_cfg = type(bench_cfg)(**{**bench_cfg.__dict__, "noise_std": 0.0, "dropout": 0.0})
        exact = core.scan()
        core.lidar_cfg = bench_cfg
        scans = np.stack([core.scan() for _ in range(60)])
    finally:
        stack.close()
    seen = np.isfinite(exact)
    assert seen.sum() > 300  # a walled room: nearly every beam returns
    dropped = float((~np.isfinite(scans[:, seen])).mean())
    assert 0.007 < dropped < 0.014, dropped  # 1% (the sim's default is 0.5%)
    err = scans[:, seen] - exact[seen]
    assert abs(float(err[np.isfinite(err)].std()) - 0.01) < 0.002


def test_odometry_noise_drifts_the_pose_the_stack_sees():
    suite = nav.build_suite(["clutter"], worlds_per_cell=1, episodes_per_world=1)
    t = suite.tasks[0]

    def drive(noise):
        stack = nav.make_stack(t.world, nav.Method("astar", "pid"), noise)
        try:
            out = stack.sim.reset(seed=9, start=t.episodes[0].start)
            for _ in range(100):  # 10 s turning on the spot: the robot stays clear of everything
                out = stack.sim.lockstep({stack.robot: (0.0, 0.5)})
            odom = [m for _, m in out if isinstance(m, Odometry)][-1]
            return odom, stack.core.ground_truth(stack.robot)
        finally:
            stack.close()

    odom, truth = drive(nav.OdomNoise(0.02, 0.5))
    err = math.degrees((odom.theta - truth.theta + math.pi) % (2 * math.pi) - math.pi)
    assert 3.0 < abs(err) < 8.0, err  # 0.5 deg/s for 10 s, plus the 2% error on 5 rad turned
    odom, truth = drive(None)
    assert (odom.x, odom.y, odom.theta) == (truth.x, truth.y, truth.theta)
    assert nav.OdomNoise.parse("0.02,0.5") == nav.OdomNoise(0.02, 0.5)
    for bad in ("0.02", "x,1", "0.9,0.5", "0.02,-1"):
        with pytest.raises(ValueError):
            nav.OdomNoise.parse(bad)


def test_a_tiny_run_through_the_cli_writes_the_json_and_the_png(tmp_path):
    out = subprocess.run(AGV + ["bench", "nav", "--methods", "astar+pid", "--families", "office",
                                "--worlds-per-cell", "1", "--episodes-per-world", "1", "--out", str(tmp_path)],
                         capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-3000:]
    assert "2 episodes per method" in out.stderr  # the count, up front
    assert "office" in out.stdout and "astar+pid" in out.stdout  # the table
    doc = json.loads((tmp_path / "bench_nav.json").read_text())
    assert set(doc["families"]) == {"office", "office+movers"}
    for row in doc["families"].values():
        s = row["astar+pid"]
        assert s["episodes"] == 1
        for k in ("success_rate", "collision_rate", "timeout_rate", "spl", "pid_share", "override_share",
                  "stage_shares"):
            assert k in s
    assert [e["group"] for e in doc["episodes"]] == ["office", "office+movers"]
    assert all(e["method"] == "astar+pid" and e["outcome"] in ("reached", "collision", "timeout", "no_path")
               for e in doc["episodes"])
    assert all(procgen.is_benchmark_seed(procgen.parse_gen_name(t["world"]).seed) for t in doc["suite"])
    assert len(doc["config"]["suite_sha256"]) == 64
    png = (tmp_path / "bench_nav.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 5000


def test_a_bad_method_is_one_line_rc_2():
    out = subprocess.run(AGV + ["bench", "nav", "--methods", "sac+oddpg,foo+pid"], capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 2, out.stderr[-2000:]
    err = out.stderr.strip()
    assert err.count("\n") == 0 and "Traceback" not in err, err
    assert "unknown planner 'foo'" in err and "astar" in err, err


@pytest.mark.parametrize("args, words", [
    (["--methods", "astar+nope"], ["unknown controller 'nope'", "oddpg"]),
    (["--methods", "sac"], ["PLANNER+CONTROLLER"]),
    (["--methods", "astar+pid,astar+pid"], ["given twice"]),
    (["--families", "garage"], ["unknown family 'garage'"]),
    (["--odom-noise", "2%"], ["--odom-noise"]),
    (["--localize"], ["--localize", "--odom-noise"]),
    (["--map-dir", "/tmp"], ["--map-dir", "--localize"]),
    (["--odom-noise", "0.02,0.5", "--localize", "--map-dir", "/nonexistent", "--quick", "--families", "office"],
     ["no built map for 1 site(s)", "gen_office_seed-1000000.yaml", "scripts/bench_site_maps.sh"]),
    (["--worlds-per-cell", "0"], ["--worlds-per-cell"]),
    (["--controller-weights", "/nonexistent.safetensors"], ["--controller-weights", "no such file"]),
    (["--methods", "astar+oddpg", "--controller-weights", "services/local_controller/weights/dqn.safetensors"],
     ["--methods astar+oddpg"]),
])
def test_bad_options_exit_2_with_one_line(args, words):
    from typer.testing import CliRunner

    from services.cli import app

    res = CliRunner().invoke(app, ["bench", "nav", *args])
    assert res.exit_code == 2, res.output
    text = res.output.strip()
    assert text.count("\n") == 0 and "Traceback" not in text, text
    for w in words:
        assert w in text, text


def test_a_worker_payload_runs_the_same_task():
    """What a spawned worker gets and returns is JSON text; the task survives the round trip."""
    suite = nav.build_suite(["office"], worlds_per_cell=1, episodes_per_world=1)
    t = suite.tasks[0]
    d = json.loads(nav.payload(t, nav.Method("astar", "pid"), nav.OdomNoise(0.02, 0.5)))
    assert nav.Task.from_json(d["task"]) == t and d["method"] == "astar+pid" and d["odom_noise"] == [0.02, 0.5, False, None]
    assert d["controller_weights"] is None
    d = json.loads(nav.payload(t, nav.Method("astar", "pid"), nav.OdomNoise(0.02, 0.5, localize=True)))
    assert nav.OdomNoise(*d["odom_noise"]).localize


def test_a_sites_map_serves_its_movers_variant_too():
    assert nav.site_world("gen:warehouse:seed=1000000:aisle=0.9:movers=2") == "gen:warehouse:seed=1000000:aisle=0.9"
    assert nav.site_map_name("gen:warehouse:seed=1000000:aisle=0.9:movers=2") == \
        nav.site_map_name("gen:warehouse:seed=1000000:aisle=0.9") == "gen_warehouse_seed-1000000_aisle-0.9.yaml"


def test_with_localize_the_stack_drives_on_the_localised_pose():
    suite = nav.build_suite(["clutter"], worlds_per_cell=1, episodes_per_world=1)
    task = suite.tasks[0]
    stack = nav.make_stack(task.world, nav.Method("astar", "pid"), nav.OdomNoise(0.02, 0.5, localize=True))
    try:
        assert stack.localize and stack.core.odom_noise.enabled
    finally:
        stack.close()


def test_controller_weights_reach_the_stack():
    """--controller-weights: the method's learned controller loads that file, in a worker too."""
    import dataclasses

    suite = nav.build_suite(["office"], worlds_per_cell=1, episodes_per_world=1)
    shipped = "services/local_controller/weights/oddpg.safetensors"
    m = dataclasses.replace(nav.Method("astar", "oddpg"), controller_weights=shipped)
    assert m.name == "astar+oddpg"  # the tables' row names stay the method's
    d = json.loads(nav.payload(suite.tasks[0], m, None))
    assert d["controller_weights"] == shipped
    nav.make_stack(suite.tasks[0].world, m).close()
    other = dataclasses.replace(m, controller_weights="services/local_controller/weights/dqn.safetensors")
    with pytest.raises(ValueError):  # the file is the one loaded: another algorithm's is refused
        nav.make_stack(suite.tasks[0].world, other)
