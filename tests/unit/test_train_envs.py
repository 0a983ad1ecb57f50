"""`agv train local --envs N`: N robots in one AgvNavVectorEnv, one batched policy call per step."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from typer.testing import CliRunner

from common.observation import ObservationConfig
from services.local_controller.pid import pid_from_obs
from services.trainer.actor import Actor, VectorActor
from services.trainer.envs import make_env, reset_options

N, T, MAX_STEPS, SEED = 3, 60, 25, 11


class _PID:
    """A deterministic policy (the memoryless P law on the observation), single and batched."""

    algo, version = "oddpg", 0

    def reset(self, robot: int | None = None) -> None:
        pass

    def act(self, obs, explore, step):
        a = pid_from_obs(obs, target_scale=ObservationConfig().target_scale) * np.float32(1.5)  # fast: episodes end
        if a.ndim == 1:
            return a, a
        return a, a, np.zeros(len(a), bool)

    def load(self, weights) -> None:
        pass

    def pop_stats(self) -> dict[str, float]:
        return {}


def _rows(batches) -> dict[str, np.ndarray]:
    keys = ("obs", "act", "rew", "next_obs", "terminated", "truncated")
    return {k: np.concatenate([getattr(b, k) for b in batches]) for k in keys}


def test_vector_transitions_are_those_of_single_envs_with_the_same_seeds():
    """Robot i of a vector run stores exactly what a lone Actor with seed [SEED, i] stores (robot 0:
    SEED, a lone robot's), episode ends included: every stored step belongs to one episode and each
    ended episode is followed by a fresh reset, so no reset step is ever stored."""
    from services.sim.vector_env import AgvNavVectorEnv
    from services.trainer.vector import VectorTrain

    venv = VectorTrain(AgvNavVectorEnv(N, "open8x8", max_steps=MAX_STEPS))
    try:
        va = VectorActor(venv, _PID(), batch_size=10**6, seed=SEED, reset_options=lambda rng: reset_options())
        out = va.run(N * T)
    finally:
        venv.close()
    assert va.steps == N * T
    vec = {k: v.reshape(T, N, *v.shape[1:]) for k, v in _rows(out.batches).items()}  # robot order each step
    robots = [e["robot"] for e in out.infos]
    env = make_env("open8x8", max_steps=MAX_STEPS)
    try:
        for i in range(N):
            single = Actor(env, _PID(), batch_size=10**6, seed=SEED, reset_options=lambda rng: reset_options())
            single.rng = np.random.default_rng(SEED if i == 0 else [SEED, i])
            one = single.run(T)
            mine = _rows(one.batches)
            for k, v in mine.items():
                assert np.array_equal(vec[k][:, i], v), (i, k)
            ends = mine["terminated"].astype(bool) | mine["truncated"].astype(bool)
            assert ends.sum() >= 2 and robots.count(i) == len(one.episodes) == ends.sum()
            # within an episode each next_obs is the next obs; after an end the next obs is a new episode's
            same = np.all(mine["next_obs"][:-1] == mine["obs"][1:], axis=1)
            assert np.array_equal(same, ~ends[:-1])
    finally:
        env.close()
    assert sum(e.length for e in out.episodes) + sum(len(w) for w in va._windows) <= N * T


def test_batched_oddpg_keeps_one_pid_and_noise_per_robot():
    """The batch policy's choice per robot is the single controller's (no exploration: actor, PID
    tracker, Q-filter), with one tracker per robot; with the floor at 1 the PID runs for every robot;
    a robot's reset clears only its own noise."""
    from services.local_controller.oddpg import ODDPGController
    from services.trainer.algos import LOCAL_ALGOS
    from services.trainer.policies import BatchODDPGPolicy, batch_policy

    low, high = np.array([0.0, -1.0], np.float32), np.array([0.5, 1.0], np.float32)
    parts = LOCAL_ALGOS["oddpg"](124, low, high, 0, 1000, hidden=(16,), noise="ou", q_margin=0.0)
    batch = batch_policy(parts.policy, N)
    assert isinstance(batch, BatchODDPGPolicy) and batch.ctrl.agent is parts.policy.ctrl.agent
    singles = [ODDPGController(parts.policy.ctrl.agent, parts.policy.ctrl.cfg) for _ in range(N)]
    rng = np.random.default_rng(0)
    scale = ObservationConfig().target_scale
    n_guided = 0
    for _ in range(4):
        obs = rng.uniform(0, 1, (N, 124)).astype(np.float32)
        a, stored, guided = batch.act(obs, False, 0)
        n_guided += int(guided.sum())
        for i, c in enumerate(singles):
            want = c.act_obs(obs[i], (float(obs[i, -2]) * scale, float(obs[i, -1]) * scale), 0.1)
            assert np.allclose(a[i], want, atol=1e-5) and guided[i] == c.last_used_pid
            assert np.array_equal(stored[i], a[i])
    assert [p.prev_err for p in batch.pids] == [c.pid.prev_err for c in singles]  # each robot's own tracker
    _, _, guided = batch.act(obs, True, 0)  # floor_start 1: the PID at step 0, for every robot
    assert guided.all() and batch.pop_stats()["guide_share"] == (n_guided + N) / (5 * N)
    assert np.abs(batch.noise.state).sum() > 0
    batch.reset(1)
    assert not batch.noise.state[1].any() and batch.noise.state[0].any()


def _fake_evaluate(env, controller, weights, episodes, seed, on_episode):
    return {"controller": controller, "episodes": episodes, "success_rate": 0.0, "collision_rate": 0.0,
            "timeout_rate": 1.0, "mean_return": 0.0, "mean_steps_reached": 0.0}


@pytest.mark.parametrize("per_step", [None, 2.0])
def test_a_vector_training_run_logs_each_robot_and_updates_per_vector_step(tmp_path, monkeypatch, per_step):
    """A tiny `train` with 4 robots: episodes from every robot, each with its pid_share; the learner's
    updates follow updates_per_step per vector step (default utd: the ratio utd / 4); env steps/s and
    updates/s in every interval record. (The evaluations are stubbed: they are the single-env ones.)"""
    from services.trainer import local_train
    from services.trainer.local_train import LocalTrainConfig, train, update_ratio

    monkeypatch.setattr(local_train, "_evaluate", _fake_evaluate)
    cfg = LocalTrainConfig(algo="oddpg", steps=400, seed=3, warmup=64, batch_size=16, utd=1.0, eval_every=10**9,
                           eval_episodes=1, final_eval=1, log_every=100, envs=4, updates_per_step=per_step)
    train(cfg, tmp_path, progress=False, hidden=(16,), floor_decay_steps=200)
    recs = [json.loads(line) for line in (tmp_path / "log.jsonl").read_text().splitlines()]
    eps = [r for r in recs if r["type"] == "episode"]
    assert eps and {r["robot"] for r in eps} <= set(range(4)) and all(0 <= r["pid_share"] <= 1 for r in eps)
    iv = [r for r in recs if r["type"] == "interval"]
    assert iv and all(r["env_sps"] > 0 and "updates_per_s" in r for r in iv)
    ratio = update_ratio(cfg)
    assert ratio == (0.25 if per_step is None else 0.5)
    last = iv[-1]
    assert last["updates"] > 0 and last["updates"] == math.floor(last["added"] * ratio + 1e-9)
    assert last["step"] % 4 == 0 and (tmp_path / "weights.safetensors").is_file()


def test_generated_worlds_per_robot_and_the_batched_cast_follows_a_swap():
    """With --world gen:...: robot 0 draws a lone robot's worlds, the others their own; after a world
    swap the vector env's batched cast uses the robot's new caster (its ranges are the robot's own)."""
    from services.sim.env import RewardConfig
    from services.trainer.local_train import LocalTrainConfig
    from services.trainer.vector import make_vector_env
    from services.trainer.worlds import make_train_env

    cfg = LocalTrainConfig(world="gen:clutter:n=5", world_every=1, envs=2, seed=4, sensors="fixed")
    venv = make_vector_env(cfg, RewardConfig())
    lone = make_train_env(cfg, RewardConfig())
    try:
        names = []
        for ep in range(2):
            for i in range(2):
                venv.reset_one(i, 100 + ep, {})
            lone.reset(seed=100 + ep, options={})
            names.append((venv.worlds[0].world_name, venv.worlds[1].world_name, lone.world_name))
            inner = venv.venv
            assert all(inner._caster_batch().casters[i] is inner.envs[i].core.lidar2d for i in range(2))
            ranges = inner._cast([0, 1])
            for i in range(2):
                assert np.array_equal(ranges[i], inner.envs[i].core.exact_ranges("r0"))
        assert all(a == c and a != b for a, b, c in names)
        _, _, term, trunc, infos = venv.step(np.zeros((2, 2), np.float32))
        assert venv.steps == 2 and all(infos[i] == {} for i in range(2) if not (term[i] or trunc[i]))
    finally:
        venv.close()
        lone.close()


@pytest.mark.parametrize("args", [["--envs", "0"], ["--envs", "-2"], ["--envs", "4", "--updates-per-step", "0"],
                                  ["--envs", "4", "--utd", "1", "--updates-per-step", "2"],
                                  ["--envs", "3", "--world", "open8x8,arena,maze,warehouse"]])
def test_bad_envs_exit_2_with_one_line(args, tmp_path):
    from services.cli import app

    res = CliRunner().invoke(app, ["train", "local", *args, "--steps", "10", "--quiet", "--out", str(tmp_path)])
    assert res.exit_code == 2, res.output
    assert "Traceback" not in res.output and len(res.output.strip().splitlines()) == 1, res.output
