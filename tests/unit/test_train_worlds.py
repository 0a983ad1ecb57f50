"""Training across generated worlds (services/trainer/worlds.py): swaps every K episodes, seeds,
sensor draws, the curriculum, the fixed evaluation set, pybullet bodies over many swaps, the CLI."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest
from typer.testing import CliRunner

from services.sim import procgen
from services.sim.env import RewardConfig
from services.trainer import worlds as tw
from services.trainer.recipe import LocalTrainConfig


def _cfg(**kw) -> LocalTrainConfig:
    return replace(LocalTrainConfig(), **{"world": "gen:mixed", "world_every": 2, **kw})


def _resets(cfg: LocalTrainConfig, n: int) -> list[tuple]:
    """(world, start, goal, lidar sigma) of n resets of a fresh training env."""
    env = tw.make_train_env(cfg, RewardConfig())
    try:
        out = []
        for i in range(n):
            _, info = env.reset(seed=i)
            u = env.unwrapped
            out.append((info["world"], tuple(np.round(u.start, 6)), tuple(np.round(u.goal, 6)),
                        u.core.lidar_cfg.noise_std))
        return out
    finally:
        env.close()


def _seed_of(name: str) -> int:
    return procgen.parse_gen_name(name).seed


def test_world_swaps_every_k_episodes_deterministic_per_seed():
    a, b, other = _resets(_cfg(seed=3), 6), _resets(_cfg(seed=3), 6), _resets(_cfg(seed=4), 6)
    assert a == b
    names = [r[0] for r in a]
    assert names[0] == names[1] and names[2] == names[3] and names[4] == names[5]
    assert len({names[0], names[2], names[4]}) == 3
    assert [r[0] for r in other] != names
    assert all(_seed_of(n) < tw.EVAL_SEED_MIN for n in names)
    assert len({r[1] for r in a}) == 6  # a new valid start each episode


def test_drawn_seeds_stay_below_the_evaluation_and_benchmark_seeds():
    sched = tw.WorldSchedule(tw.parse_items("gen:clutter:n=5,open8x8"), seed=0)
    names = [sched.world(b, 1.0)[0] for b in range(40)]
    assert "open8x8" in names  # fixed items are drawn as they are
    gen = [n for n in names if n != "open8x8"]
    assert gen and all(_seed_of(n) < tw.EVAL_SEED_MIN < procgen.BENCHMARK_SEED_MIN for n in gen)
    assert all(":n=5" in n for n in gen)  # a parameter the name gives is kept
    evals = [n for n, _ in tw.eval_world_names(tw.parse_items("gen:mixed"), 4)]
    assert all(tw.EVAL_SEED_MIN <= _seed_of(n) < procgen.BENCHMARK_SEED_MIN for n in evals)
    assert {procgen.parse_gen_name(n).family for n in evals} == set(procgen.BASE_FAMILIES)


def test_benchmark_seed_refused():
    with pytest.raises(procgen.GenError, match="reserved for the benchmark"):
        tw.generate_drawn(tw.Item("gen:clutter", "clutter"), procgen.BENCHMARK_SEED_MIN, 1.0,
                          np.random.default_rng(0))
    from services.cli import app

    res = CliRunner().invoke(app, ["train", "local", "--world", f"open8x8,gen:warehouse:seed={procgen.BENCHMARK_SEED_MIN}"])
    assert res.exit_code == 2 and "reserved for the benchmark" in res.output
    assert len(res.output.strip().splitlines()) == 1


def test_curriculum_opens_then_narrows():
    def aisles(p: float) -> list[float]:
        return [tw.draw_params("warehouse", p, np.random.default_rng(i))["aisle"] for i in range(200)]

    assert min(aisles(0.0)) >= 1.4 and min(aisles(1.0)) < 1.0
    assert all(tw.draw_params(f, 0.0, np.random.default_rng(i))["movers"] == 0
               for f in procgen.BASE_FAMILIES for i in range(50))
    assert max(tw.draw_params("clutter", 0.0, np.random.default_rng(i))["n"] for i in range(100)) <= 8
    full = [tw.draw_params("clutter", 1.0, np.random.default_rng(i)) for i in range(200)]
    assert max(d["n"] for d in full) > 15 and 0 < sum(d["movers"] > 0 for d in full) < 200
    env = tw.make_train_env(_cfg(curriculum="open-to-narrow", curriculum_steps=1000), RewardConfig())
    try:
        assert env.progress == 0.0
        env.steps = 500
        assert env.progress == 0.5
    finally:
        env.close()


def test_sensor_draws_within_bounds_and_applied():
    r = tw.SensorRanges((0.005, 0.02), (0.0, 0.02), (-0.03, 0.01), (0.02, 0.5))
    draws = [r.draw(np.random.default_rng(i)) for i in range(300)]
    for key, (lo, hi) in (("noise_std", r.noise), ("dropout", r.dropout), ("range_bias", r.bias),
                          ("velocity_error", (0.0, 0.02)), ("drift_deg_s", (0.0, 0.5))):
        vals = [d[key] for d in draws]
        assert lo <= min(vals) and max(vals) <= hi and max(vals) - min(vals) > 0.5 * (hi - lo)
    cfg = _cfg(lidar_bias_range=(-0.03, 0.01), odom_noise=(0.02, 0.5))
    env = tw.make_train_env(cfg, RewardConfig())
    try:
        for i in range(4):
            _, info = env.reset(seed=i)
            s, core = info["sensors"], env.unwrapped.core
            assert core.lidar_cfg.noise_std == pytest.approx(s["noise_std"], abs=1e-5)
            assert core.robots["r0"].range_bias == pytest.approx(s["range_bias"], abs=1e-5)
            assert core.odom_noise.enabled and core.robots["r0"].odom is not None
        assert len({json.dumps(env.reset(seed=9)[1]["sensors"]), json.dumps(info["sensors"])}) == 2
    finally:
        env.close()


def test_odometry_off_again_leaves_no_stale_pose():
    from services.sim.core import OdomNoiseConfig
    from services.sim.env import AgvNavEnv

    env = AgvNavEnv("open8x8")
    try:
        env.core.odom_noise = OdomNoiseConfig(velocity_error=0.05, heading_drift=0.1)
        env.reset(seed=0)
        for _ in range(20):
            env.step([0.3, 0.5])
        env.core.odom_noise = OdomNoiseConfig()
        env.reset(seed=1)
        env.step([0.3, 0.0])
        assert env.core.robots["r0"].odom is None and env.odom_pose == env.pose
    finally:
        env.close()


def test_bodies_and_shapes_stay_bounded_over_many_swaps():
    from services.sim.env import AgvNavEnv

    env = AgvNavEnv("open8x8")
    try:
        p, cid = env.core.p, env.core.cid
        shape_ids = []
        for k in range(40):
            w = procgen.generate(procgen.BASE_FAMILIES[k % 4], 100 + k, movers=k % 3)
            env.set_world(w)
            env.reset(seed=k, options={"start": list(procgen.valid_starts(w, 1, np.random.default_rng(k))[0])})
            env.step([0.2, 0.0])
            assert p.getNumBodies(physicsClientId=cid) == len(w.statics) + len(w.movers) + 1
            shape_ids.append(p.createCollisionShape(p.GEOM_SPHERE, radius=0.1, physicsClientId=cid))
        assert max(shape_ids) < 200  # resetSimulation frees the shapes too: ids start over per world
        assert env.core.cid == cid  # one client throughout
    finally:
        env.close()


def test_eval_set_is_fixed_and_starts_per_seed():
    cfg = _cfg(eval_worlds=2)
    a, b = tw.make_eval_env(cfg, RewardConfig()), tw.make_eval_env(replace(cfg, seed=7), RewardConfig())
    try:
        assert a.names == b.names and len(a.names) == 2
        for s in (0, 1, 2):
            _, ia = a.reset(seed=s, options={"start": [0.0, 0.0, 0.0]})
            _, ib = b.reset(seed=s)
            assert ia["world"] == a.names[s % 2] == ib["world"]
            assert a.unwrapped.start == b.unwrapped.start and a.unwrapped.goal == b.unwrapped.goal
    finally:
        a.close()
        b.close()


@pytest.mark.parametrize("args", [["--lidar-noise-range", "0.02,0.01"], ["--lidar-dropout-range", "0,1.5"],
                                  ["--lidar-bias-range", "x,0.1"], ["--odom-noise", "0.9,0.5"],
                                  ["--world-every", "0"], ["--curriculum", "hard-first"], ["--sensors", "maybe"],
                                  ["--goal-max-distance", "0.5"], ["--seed", "-1"]])
def test_cli_rejects_bad_options_with_one_line(args):
    from services.cli import app

    res = CliRunner().invoke(app, ["train", "local", "--world", "gen:mixed", *args])
    assert res.exit_code == 2, res.output
    assert "Traceback" not in res.output and len(res.output.strip().splitlines()) == 1


def test_training_log_carries_ranges_and_draws(tmp_path):
    from services.trainer.local_train import train

    cfg = _cfg(steps=150, warmup=50, chunk=50, sync_every=50, log_every=100, eval_every=10**6, final_eval=1,
               eval_worlds=1, world="gen:clutter:n=5", lidar_noise_range=(0.01, 0.015))
    train(cfg, tmp_path, progress=False, hidden=(16,))
    recs = [json.loads(line) for line in (tmp_path / "log.jsonl").read_text().splitlines()]
    conf = next(r for r in recs if r["type"] == "config")["train"]
    assert conf["lidar_noise_range"] == [0.01, 0.015] and conf["world_every"] == 2
    assert next(r for r in recs if r["type"] == "eval_worlds")["worlds"][0].startswith("gen:clutter:seed=900000")
    eps = [r for r in recs if r["type"] == "episode"]
    assert eps and all(0.01 <= r["sensors"]["noise_std"] <= 0.015 and r["world"].startswith("gen:clutter")
                       for r in eps)


def test_train_eval_on_a_generated_family_uses_the_fixed_set():
    from services.cli import app

    args = ["train", "eval", "--algo", "pid", "--world", "gen:clutter:n=5", "--episodes", "3"]
    runs = [CliRunner().invoke(app, args) for _ in range(2)]
    assert all(r.exit_code == 0 for r in runs), runs[0].output
    rows = [json.loads(r.stdout.strip().splitlines()[-1])["results"][0] for r in runs]
    assert rows[0] == rows[1] and rows[0]["episodes"] == 3
