"""The trainer: actor -> ExperienceBatch/EpisodeSummary, learner -> PolicyWeights, a short run beats random."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from common import codec
from common.messages import ExperienceBatch
from services.trainer.actor import Actor
from services.trainer.algos import LOCAL_ALGOS
from services.trainer.envs import make_env, reset_options
from services.trainer.learner import Learner, LearnerConfig


@pytest.fixture(scope="module")
def env():
    e = make_env("open8x8")
    yield e
    e.close()


@pytest.mark.parametrize("algo", ["oddpg", "ddpg", "dqn"])
def test_actor_and_learner_exchange_only_messages(env, algo):
    obs_dim = env.observation_space.shape[0]
    parts = LOCAL_ALGOS[algo](obs_dim, env.action_space.low, env.action_space.high, 0, 1000, batch_size=32)
    actor = Actor(env, parts.policy, "a0", batch_size=40, seed=1, reset_options=lambda rng: reset_options())
    learner = Learner(parts.rule, obs_dim, parts.act_dim, LearnerConfig(batch_size=32, warmup=64, utd=0.25))
    out = actor.run(100)
    assert [b.seq for b in out.batches] == [0, 1, 2] and sum(len(b.rew) for b in out.batches) == 100
    for b in out.batches:
        back = codec.decode(codec.encode(b), ExperienceBatch)  # what would cross the wire
        assert back.act.shape[1] == parts.act_dim
        learner.add(back)
    losses = learner.train()
    assert losses and all(np.isfinite(v) for v in losses.values())
    assert learner.updates == 25
    w = learner.weights()
    parts.policy.load(codec.decode(codec.encode(w), type(w)))
    assert parts.policy.version == w.version == 1
    obs = np.asarray(out.batches[0].obs[0])
    a_actor, stored = parts.policy.act(obs, explore=False, step=10**9)
    assert env.action_space.contains(a_actor.astype(np.float32))
    if algo == "ddpg":  # the actor now acts with the learner's weights
        np.testing.assert_allclose(a_actor, parts.rule.act(obs), atol=1e-6)


def test_episode_summaries_and_lost_batch_count(env):
    parts = LOCAL_ALGOS["oddpg"](124, env.action_space.low, env.action_space.high, 0, 10**6)
    actor = Actor(env, parts.policy, "a1", batch_size=1000, seed=2, reset_options=lambda rng: reset_options())
    out = actor.run(300)  # the PID floor is 1 at the start: the guide drives
    assert out.episodes, "300 steps of PID in open8x8 finish at least one episode"
    for ep in out.episodes:
        assert ep.outcome in ("reached", "collision", "timeout") and ep.length > 0 and ep.actor == "a1"
    assert parts.policy.pop_stats()["guide_share"] == 1.0
    learner = Learner(parts.rule, 124, 2, LearnerConfig())
    b = out.batches[0]
    learner.add(b)
    learner.add(ExperienceBatch(**{**b.__dict__, "seq": b.seq + 3}))
    assert learner.stats()["lost_batches"] == {"a1": 2}


def _random_policy(env, episodes: int, base_seed: int):
    from services.trainer.evaluate import EvalResult

    rng = np.random.default_rng(0)
    res = EvalResult("random")
    for i in range(episodes):  # a uniformly random policy on the same targets
        obs, _ = env.reset(seed=base_seed + i, options=reset_options())
        ret, steps, done = 0.0, 0, False
        while not done:
            obs, r, term, trunc, info = env.step(rng.uniform(env.action_space.low, env.action_space.high))
            ret, steps, done = ret + r, steps + 1, term or trunc
        res.episodes.append({"outcome": info["outcome"], "ret": ret, "steps": steps})
    return res.summary()


TARGETS = 12        # evaluation targets (env seeds eval_seed ...)
RETURN_BAR = -60.0  # mean return the actor alone must beat: a random policy collides nearly always (about -95)


def test_short_training_run_beats_a_random_policy(tmp_path, env):
    """The actor's own driving after a short run beats a random policy on the same targets.

    The PID floor and the Q-filter are off, so every executed action in training is the actor's (the log
    says so, per episode), and the evaluation runs the actor alone (`oddpg-actor`): nothing the PID
    would do is counted. What 1500 steps reliably teach the actor is to stop crashing (eq. (3)'s -100
    for a collision) and, on some targets, to drive to them (helped by ODDPG's Q-filtered BC term toward
    the PID on the actor's own replayed states); so the bar is the mean return, which a random policy
    misses by far, and at least the random policy's success. It checks the loop: the actor's experience
    -> replay -> updates -> weights -> a better actor."""
    from services.trainer.evaluate import evaluate_named
    from services.trainer.local_train import LocalTrainConfig, train

    cfg = LocalTrainConfig(algo="oddpg", steps=1500, warmup=300, batch_size=64, utd=1.0, eval_every=10**9,
                           eval_episodes=4, final_eval=1, log_every=500, max_minutes=5.0)
    final = train(cfg, tmp_path, progress=False, floor_start=0.0, floor_end=0.0, q_filter=False, hidden=(64, 64),
                  bc_weight=5.0)
    records = [json.loads(line) for line in (tmp_path / "log.jsonl").read_text().splitlines()]
    episodes = [r for r in records if r["type"] == "episode"]
    assert episodes and all(r["pid_share"] == 0.0 for r in episodes)  # the PID executed nothing in training
    assert all(r["guide_share"] == 0.0 for r in records if r["type"] == "interval")
    assert final.get("pid_share", 0.0) == 0.0 and final["actor_alone"]["controller"] == "oddpg-actor"

    ours = evaluate_named(env, "oddpg-actor", str(tmp_path / "weights.safetensors"), TARGETS, cfg.eval_seed).summary()
    rand = _random_policy(env, TARGETS, cfg.eval_seed)
    assert ours["pid_share"] == 0.0  # every evaluated command was the actor's
    assert rand["mean_return"] < RETURN_BAR < ours["mean_return"], (ours, rand)
    assert ours["success_rate"] >= rand["success_rate"] and ours["collision_rate"] < rand["collision_rate"], (ours, rand)
    kinds = {r["type"] for r in records}
    assert {"config", "episode", "interval", "final"} <= kinds
    assert (tmp_path / "weights.safetensors").is_file() and json.loads((tmp_path / "eval.json").read_text())


def test_window_stats_by_hand():
    from services.trainer.local_train import window_stats

    eps = [("reached", 100, 90),   # reached, but the PID chose 90% of the steps: not the actor's
           ("reached", 50, 10),    # reached with the actor choosing 80%: the actor's own success
           ("collision", 40, 0),
           ("reached", 10, 5)]     # exactly half the PID's: not "less than half", so not the actor's
    w = window_stats(eps)
    assert w["episodes"] == 4 and w["success"] == 0.75 and w["actor_led_success"] == 0.25
    assert w["pid_share"] == pytest.approx(105 / 200)
    assert window_stats([]) == {"episodes": 0, "success": 0.0, "actor_led_success": 0.0, "pid_share": 0.0}


@pytest.mark.parametrize("floor,expect", [(1.0, 1.0), (0.0, 0.0)])
def test_each_training_episode_records_who_acted(env, floor, expect):
    # floor 1: the PID executes every action; floor 0 and no Q-filter: the actor executes every action
    from services.trainer.local_train import _WhoActed

    parts = LOCAL_ALGOS["oddpg"](124, env.action_space.low, env.action_space.high, 0, 10**6, floor_start=floor,
                                 floor_end=floor, q_filter=False, hidden=(16,))
    policy = _WhoActed(parts.policy)
    actor = Actor(env, policy, "a", batch_size=1000, seed=2, reset_options=lambda rng: reset_options())
    out = actor.run(520)  # at least one episode ends (500-step limit)
    assert out.episodes
    for ep in out.episodes:
        assert policy.episode_guided(ep.length) == expect * ep.length
    assert policy.pop_stats()["guide_share"] == expect


def test_figure6_png_from_logs(tmp_path):
    from services.trainer.plot import figure6

    for algo in ("oddpg", "ddpg"):
        d = tmp_path / algo
        d.mkdir()
        lines = [json.dumps({"type": "config", "algo": algo})]
        lines += [json.dumps({"type": "episode", "episode": i, "ret": float(i), "steps": 100 - i}) for i in range(60)]
        (d / "log.jsonl").write_text("\n".join(lines) + "\n")
    out = figure6([tmp_path / "oddpg", tmp_path / "ddpg"], tmp_path / "fig6.png")
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_moving_mean_by_hand():
    from services.trainer.plot import moving_mean, window_for

    m = moving_mean(np.array([1.0, 2.0, 6.0, 3.0, 0.0]), 2)
    np.testing.assert_allclose(m, [np.nan, 1.5, 4.0, 4.5, 1.5])  # trailing, never cumulative
    m = moving_mean(np.array([1.0, 2.0, 6.0, 3.0, 0.0]), 3)
    np.testing.assert_allclose(m, [np.nan, np.nan, 3.0, 11 / 3, 3.0])
    assert np.isnan(moving_mean(np.arange(3.0), 4)).all()
    assert window_for(1000, 50) == 50 and window_for(44, 50) == 11 and window_for(2, 50) == 1


def _fig(runs):
    import matplotlib

    matplotlib.use("Agg")
    from services.trainer.plot import figure6_figure, read_log

    fig = figure6_figure([read_log(r) for r in runs], 50)
    fig.canvas.draw()
    return fig


def test_figure6_title_fits_and_the_evaluation_panel_shows_every_evaluation(tmp_path):
    import matplotlib.pyplot as plt

    _fake_run(tmp_path / "a0", "oddpg", 0, 0.8, evals=(0.4,), n_episodes=44)  # one periodic evaluation
    fig = _fig([tmp_path / "a0"])
    try:
        box, page = fig._suptitle.get_window_extent(), fig.bbox
        assert page.x0 <= box.x0 and box.x1 <= page.x1 and box.y1 <= page.y1  # not cut at the edges
        assert "moving mean over 11 episodes" in fig.get_suptitle()  # the window it used, said
        ev = fig.axes[2]
        pts = {(float(x), float(y)) for line in ev.get_lines() for x, y in zip(*line.get_data(), strict=True)
               if line.get_marker() not in (None, "None", "")}
        assert (1000.0, 0.4) in pts  # one evaluation is a marked point, not an invisible one-point line
        reward = fig.axes[0].get_lines()[1].get_ydata()  # the mean over the last 11 episodes (ret = episode index)
        assert np.isnan(reward[:10]).all() and reward[10] == pytest.approx(5.0) and reward[43] == pytest.approx(38.0)
    finally:
        plt.close(fig)
    _fake_run(tmp_path / "b0", "ddpg", 0, None, evals=(), n_episodes=44)  # no evaluation at all: said so
    fig = _fig([tmp_path / "b0"])
    try:
        assert any("no evaluation" in t.get_text() for t in fig.axes[2].texts)
    finally:
        plt.close(fig)


@pytest.mark.parametrize("args", [["train", "local", "--algo", "sac"], ["train", "local", "--steps", "0"],
                                  ["train", "local", "--world", "nowhere"], ["controller", "--algo", "x"],
                                  ["controller", "--weights", "/nonexistent.safetensors"],
                                  ["train", "eval", "--algo", "bogus"], ["train", "plot", "/nonexistent"],
                                  ["train", "local", "--world", "open8x8,nowhere"],
                                  ["train", "local", "--init", "/nonexistent.safetensors"],
                                  ["train", "local", "--init", "services/local_controller/weights/dqn.safetensors"],
                                  ["train", "local", "--floor-start", "1.5"],
                                  ["train", "local", "--starts", "anywhere"]])
def test_bad_arguments_exit_2_with_one_line(args):
    from services.cli import app

    res = CliRunner().invoke(app, args)
    assert res.exit_code == 2, res.output
    assert "Traceback" not in res.output


def test_n_step_returns_match_one_step_rewards(env):
    def rollout(n):
        parts = LOCAL_ALGOS["ddpg"](124, env.action_space.low, env.action_space.high, 0, 1000, hidden=(16,))
        actor = Actor(env, parts.policy, "a", batch_size=10**6, seed=5, reset_options=lambda rng: reset_options(),
                      n_step=n, gamma=0.9)
        out = actor.run(120, explore=False)
        return out, np.concatenate([b.rew for b in out.batches]), np.concatenate([b.terminated for b in out.batches])

    one, r1, _ = rollout(1)
    three, r3, t3 = rollout(3)
    ends = np.cumsum([e.length for e in one.episodes])
    start = 0
    for end in ends:  # the first episode(s) that finished in both rollouts
        for t in range(start, end):
            k = np.arange(t, min(t + 3, end))
            assert np.isclose(r3[t], np.sum(r1[k] * 0.9 ** (k - t)), rtol=1e-5)
        start = end
    assert t3[ends[0] - 1] == one.batches[0].terminated[ends[0] - 1]
    assert len(r3) <= len(r1)  # the open episode's last n-1 transitions are still pending


def test_fine_tuning_starts_from_the_saved_networks(tmp_path, env):
    """--init: the run's learner and actor start with the file's networks; mismatches are one-line errors."""
    from services.trainer.algos import init_from

    low, high = env.action_space.low, env.action_space.high
    src = LOCAL_ALGOS["oddpg"](124, low, high, 0, 1000, hidden=(32, 32))
    obs = np.random.default_rng(3).normal(size=(5, 124)).astype(np.float32)
    src.save(tmp_path / "w.safetensors", {})
    dst = LOCAL_ALGOS["oddpg"](124, low, high, 7, 1000, hidden=(32, 32))
    assert not np.allclose(dst.rule.ddpg.act(obs[0]), src.rule.ddpg.act(obs[0]))
    init_from(dst, "oddpg", tmp_path / "w.safetensors")
    for o in obs:
        np.testing.assert_allclose(dst.rule.ddpg.act(o), src.rule.ddpg.act(o), atol=1e-6)
    # the targets start equal to the networks (the file holds no targets)
    t = dst.rule.ddpg.state_tensors()
    for k in ("0.weight", "0.bias"):
        np.testing.assert_array_equal(t[f"actor_target.net.{k}"].numpy(), t[f"actor.net.{k}"].numpy())
    with pytest.raises(ValueError, match="do not match"):
        init_from(LOCAL_ALGOS["oddpg"](124, low, high, 0, 1000, hidden=(16,)), "oddpg", tmp_path / "w.safetensors")
    with pytest.raises(ValueError, match="cannot start"):
        init_from(LOCAL_ALGOS["dqn"](124, low, high, 0, 1000, hidden=(32, 32)), "dqn", tmp_path / "w.safetensors")


def test_world_mix_picks_the_world_from_the_seed():
    mix = make_env("open8x8,arena_dynamic", "line_of_sight")
    try:
        names = []
        for seed in range(4):
            mix.reset(seed=seed, options=reset_options())
            assert mix.unwrapped is mix.envs[seed % 2].unwrapped
            names.append(mix.unwrapped.world.name)
            obs, *_ = mix.step(np.zeros(2, np.float32))
            assert obs.shape == mix.observation_space.shape
        assert names[0] == names[2] and names[1] == names[3] and names[0] != names[1]
        assert mix.envs[1].unwrapped.core.mover_xy and not mix.envs[0].unwrapped.core.mover_xy
    finally:
        mix.close()


def test_random_starts_for_training_only():
    env = make_env("open8x8", "line_of_sight", random_start=True)
    try:
        starts = set()
        for seed in range(3):
            env.reset(seed=seed, options=reset_options("random"))
            starts.add(tuple(round(v, 3) for v in env.unwrapped.start))
        assert len(starts) == 3 and (0.0, 0.0, 0.0) not in starts
        env.reset(seed=0, options=reset_options())  # evaluations: the paper's origin
        assert env.unwrapped.start == (0.0, 0.0, 0.0)
    finally:
        env.close()


def _shippable_run(d: Path, algo: str, weights: Path, final_extra: dict | None = None) -> Path:
    d.mkdir(parents=True)
    train_cfg = {"algo": algo, "goals": "line_of_sight", "starts": "random", "eval_episodes": 100,
                 "init": "services/local_controller/weights/oddpg.safetensors"}
    (d / "log.jsonl").write_text("\n".join(json.dumps(r) for r in [
        {"type": "config", "algo": algo, "train": train_cfg, "algo_config": {}},
        {"type": "eval", "step": 5000, "wall": 60.0, "success_rate": 0.9, "collision_rate": 0.1, "timeout_rate": 0.0},
    ]) + "\n")
    (d / "eval.json").write_text(json.dumps({
        "controller": algo, "episodes": 200, "success_rate": 0.92, "collision_rate": 0.08, "timeout_rate": 0.0,
        "pid_share": 0.25, "train_steps": 5000, "train_wall_s": 60.0, "best_step": 5000, "seed": 0,
        "world": "arena_dynamic", "goals": "line_of_sight", **(final_extra or {})}))
    (d / "weights.safetensors").write_bytes(weights.read_bytes())
    return d


def test_model_card_says_how_the_weights_were_trained_and_exactly_what_runs(tmp_path):
    from services.local_controller.oddpg import ODDPG, ODDPGConfig
    from services.trainer.ship import ship

    w = tmp_path / "oddpg.safetensors"
    ODDPG(124, 2, [0.0, -1.0], [0.5, 1.0], ODDPGConfig(q_margin=-2.5)).save(w)
    alone = {"controller": "oddpg-actor", "episodes": 200, "success_rate": 0.5, "collision_rate": 0.5,
             "timeout_rate": 0.0, "pid_share": 0.0}
    run = _shippable_run(tmp_path / "run", "oddpg", w, {"actor_alone": alone})
    ship(run, "oddpg_test", "agv train local ...", [], dest=tmp_path / "w")
    card = (tmp_path / "w" / "MODEL_CARD_oddpg_test.md").read_text()
    assert "a random reachable start, a target with a clear straight line per episode" in card
    assert "start from `oddpg.safetensors`" in card and "(100 targets each)" in card
    assert "--algo oddpg --weights services/local_controller/weights/oddpg_test.safetensors" in card
    assert "| arena_dynamic | line_of_sight | oddpg | 200 | 92.0% | 8.0% | 0.0% | 25.0% |" in card
    assert "| arena_dynamic | line_of_sight | oddpg-actor | 200 | 50.0% | 50.0% | 0.0% | 0.0% |" in card
    # the margin is the shipped file's, and the actor-alone variant is named
    assert "Q(s, a) > Q(s, p) - 2.5" in card and "`oddpg-actor` runs the same file's actor alone" in card

    # ddpg and dqn: no PID, no Q-filter (ship used to say "the PID and the Q-filter are part of the controller")
    from common.rl.ddpg import DDPG, DDPGConfig
    from services.trainer.algos import LOCAL_ALGOS

    DDPG(124, 2, [0.0, -1.0], [0.5, 1.0], DDPGConfig(hidden=(8,))).save(tmp_path / "d.safetensors")
    LOCAL_ALGOS["dqn"](124, [0.0, -1.0], [0.5, 1.0], 0, 100, hidden=(8,)).save(tmp_path / "q.safetensors", {})
    for algo, f, says in (("ddpg", "d", "`ddpg` = the actor alone, a = mu(s)"),
                          ("dqn", "q", "`dqn` = argmax of the Q-network over the 15 (v, w) commands")):
        ship(_shippable_run(tmp_path / f"run_{algo}", algo, tmp_path / f"{f}.safetensors"), f"{algo}_test", "",
             [], dest=tmp_path / "w")
        card = (tmp_path / "w" / f"MODEL_CARD_{algo}_test.md").read_text()
        runs = next(line for line in card.splitlines() if line.startswith("- what runs:"))
        assert says in runs and "no PID, no Q-filter" in runs, runs
        assert "PID and the Q-filter are part" not in card and "Q-filter +" not in runs
        assert "- command: `agv train local --algo " + algo in card  # written from the run's config


ABLATION_FLAGS = ("--steps 1000000 --max-minutes 35 --hidden 128,128 --batch-size 128 --utd 1.0 "
                  "--floor-decay-steps 60000 --n-step 5 --noise ou --noise-std 0.25 --bc-weight 0.0 --q-margin -3.0")


def _train_call(monkeypatch, args):
    """What `agv train local ARGS` hands the trainer (config and algorithm options), without training."""
    import services.trainer.local_train as local_train
    from services.cli import app

    calls = []

    def fake_train(cfg, out, progress=True, **kw):
        calls.append((cfg, kw))
        return {"controller": cfg.algo, "episodes": 0, "success_rate": 0.0, "collision_rate": 0.0,
                "timeout_rate": 0.0, "mean_steps_reached": 0.0, "best_step": 0}

    monkeypatch.setattr(local_train, "train", fake_train)
    res = CliRunner().invoke(app, ["train", "local", *args])
    assert res.exit_code == 0, res.output
    return calls[0]


def _resolved(cfg, kw) -> dict:
    """The algorithm config (as the weights' metadata holds it) that a run of ``cfg`` with ``kw`` trains:
    the options train() resolves (algo_options), built by LOCAL_ALGOS, without an env."""
    from services.local_controller.core import V_LIMITS, W_LIMITS
    from services.trainer.local_train import algo_options

    parts = LOCAL_ALGOS[cfg.algo](124, [V_LIMITS[0], W_LIMITS[0]], [V_LIMITS[1], W_LIMITS[1]], cfg.seed, cfg.steps,
                                  batch_size=cfg.batch_size, **algo_options(cfg, **kw))
    return json.loads(json.dumps(parts.config))  # tuples -> lists, as in the metadata


@pytest.mark.parametrize("algo", ["oddpg", "ddpg"])
def test_default_train_local_is_the_ablation_recipe(monkeypatch, algo):
    # the README's `agv train local --algo oddpg|ddpg --seed S` must be the run its ablation table reports
    plain = _train_call(monkeypatch, ["--algo", algo, "--seed", "3"])
    spelled = _train_call(monkeypatch, ["--algo", algo, "--seed", "3", *ABLATION_FLAGS.split()])
    assert plain[0] == spelled[0] and _resolved(*plain) == _resolved(*spelled)
    cfg, kw = plain
    assert (cfg.steps, cfg.max_minutes, cfg.utd, cfg.batch_size) == (1_000_000, 35.0, 1.0, 128)
    algo_cfg = _resolved(cfg, kw)
    ddpg = algo_cfg["ddpg"] if algo == "oddpg" else algo_cfg
    assert (ddpg["hidden"], ddpg["n_step"], ddpg["noise"], ddpg["noise_std"], ddpg["bc_weight"]) == (
        [128, 128], 5, "ou", 0.25, 0.0)
    assert (ddpg["gamma"], ddpg["actor_lr"], ddpg["critic_lr"], ddpg["tau"], ddpg["buffer_size"]) == (
        0.99, 1e-3, 1e-3, 0.001, 20000)  # Table 1 stays the paper's
    if algo == "oddpg":
        assert (algo_cfg["floor_decay_steps"], algo_cfg["q_margin"], algo_cfg["floor_start"]) == (60_000, -3.0, 1.0)


def test_recipe_names_the_registry_and_options_have_no_second_default():
    from services.trainer import algos, recipe

    assert recipe.LOCAL_ALGOS == tuple(algos.LOCAL_ALGOS)
    for a in recipe.LOCAL_ALGOS:  # every recipe option is one the algorithm takes (no silent fallback)
        algos.LOCAL_ALGOS[a](124, [0.0, -1.0], [0.5, 1.0], 0, 1000, **recipe.RECIPE.kwargs(a))
    with pytest.raises(TypeError, match="unknown option"):
        algos.LOCAL_ALGOS["ddpg"](124, [0.0, -1.0], [0.5, 1.0], 0, 1000, q_margin=1.0)  # oddpg's, not ddpg's
    # an option left out is the algorithm config's default, not a literal in algos.py
    from common.rl.ddpg import DDPGConfig
    from services.local_controller.oddpg import ODDPGConfig

    bare = algos.LOCAL_ALGOS["oddpg"](124, [0.0, -1.0], [0.5, 1.0], 0, 1000, floor_decay_steps=10).config
    d, o = DDPGConfig(), ODDPGConfig()
    assert (bare["ddpg"]["hidden"], bare["ddpg"]["batch_size"], bare["ddpg"]["noise_std"]) == (
        d.hidden, d.batch_size, d.noise_std)
    assert (bare["q_margin"], bare["floor_start"], bare["q_filter"]) == (o.q_margin, o.floor_start, o.q_filter)


def _card_command(card: str) -> str | None:
    for line in card.splitlines():
        if line.startswith("- command: `") and line.rstrip().endswith("`"):
            return line.split("`")[1]
    return None


def _card_train_config(card: str) -> dict:
    block = card.split("## Configuration", 1)[1].split("```json", 1)[1].split("```", 1)[0]
    return json.loads(block)["train"]


def _diff(a: dict, b: dict, prefix: str = "") -> list[str]:
    """The keys where two nested dicts differ, as 'key: a != b' (for a readable failure)."""
    out = []
    for k in sorted(set(a) | set(b)):
        x, y = a.get(k), b.get(k)
        if isinstance(x, dict) and isinstance(y, dict):
            out += _diff(x, y, f"{prefix}{k}.")
        elif x != y:
            out.append(f"{prefix}{k}: {x!r} != {y!r}")
    return out


def test_every_card_command_trains_its_weights_config(monkeypatch):
    """Rerunning a shipped card's command trains the configuration its weights were trained with: the
    command, parsed by `agv train local` today, gives the algorithm config in the file's metadata and the
    loop config the card records."""
    import shlex

    from common.rl.io import load_weights
    from services.local_controller.core import WEIGHTS_DIR

    checked = []
    for path in sorted(WEIGHTS_DIR.glob("*.safetensors")):
        card = (WEIGHTS_DIR / f"MODEL_CARD_{path.stem}.md").read_text()
        command = _card_command(card)
        if not command:
            continue
        argv = shlex.split(command)
        assert argv[:3] == ["agv", "train", "local"], (path.name, command)
        cfg, kw = _train_call(monkeypatch, argv[3:])
        _, meta = load_weights(path)
        algo_cfg = _resolved(cfg, kw)
        assert cfg.algo == meta["algo"] and cfg.seed == meta["seed"], path.name
        want = meta["oddpg"] if meta["algo"] == "oddpg" else meta["config"]
        assert algo_cfg == want, (path.name, _diff(algo_cfg, want))
        recorded = {**_card_train_config(card), **meta.get("train", {})}
        # ranges are tuples in the config and lists once they went through the metadata's JSON
        got = {k: list(v) if isinstance(v := getattr(cfg, k), tuple) else v for k in recorded}
        assert got == recorded, (path.name, _diff(got, recorded))
        checked.append(path.stem)
    assert {"oddpg", "ddpg", "dqn", "oddpg_nobc"} <= set(checked)


def test_ship_writes_a_command_that_reproduces_the_run(monkeypatch):
    import shlex

    from services.trainer.local_train import LocalTrainConfig, algo_options
    from services.trainer.ship import train_command

    cases = [
        (LocalTrainConfig.for_algo("oddpg", seed=2, max_minutes=40.0, world="arena_dynamic", goals="line_of_sight",
                                   eval_every=5000, init="services/local_controller/weights/oddpg.safetensors"),
         {"bc_weight": 1.0, "q_margin": 0.0, "floor_start": 0.3, "twin_critic": True}),
        (LocalTrainConfig.for_algo("ddpg", seed=1, utd=0.5, batch_size=64), {"noise": "gaussian", "n_step": 1}),
        (LocalTrainConfig.for_algo("dqn", proximity_penalty=1.0), {"hidden": [64, 32]}),
        (LocalTrainConfig.for_algo("oddpg", world="gen:mixed,open8x8", world_every=5, curriculum="open-to-narrow",
                                   curriculum_steps=80_000, lidar_bias_range=(-0.01, 0.03), odom_noise=(0.02, 0.5),
                                   sensors="fixed", eval_worlds=3, goal_max_distance=5.0), {}),
        (LocalTrainConfig.for_algo("oddpg", envs=4), {}),  # --envs: 1 update per vector step (--utd's)
        (LocalTrainConfig.for_algo("ddpg", envs=16, updates_per_step=4.0), {}),
    ]
    for cfg, given in cases:
        opts = algo_options(cfg, **given)
        command = train_command(dataclasses.asdict(cfg), json.loads(json.dumps(opts)), "runs/x")
        back_cfg, back_kw = _train_call(monkeypatch, shlex.split(command)[3:])
        assert back_cfg == cfg and _resolved(back_cfg, back_kw) == _resolved(cfg, given), command
    with pytest.raises(ValueError, match="warmup"):  # a field no flag sets cannot be reproduced by a command
        train_command(dataclasses.asdict(LocalTrainConfig(warmup=5)), {}, "runs/x")

def test_dqn_default_keeps_its_shipped_update_ratio(monkeypatch):
    cfg, kw = _train_call(monkeypatch, ["--algo", "dqn"])
    assert cfg.utd == 0.5 and "n_step" not in kw
    assert _train_call(monkeypatch, ["--algo", "dqn", "--utd", "2"])[0].utd == 2.0


def _fake_run(d: Path, algo: str, seed: int, final: float | None, evals=(), n_episodes=60, ep_len=100):
    d.mkdir(parents=True)
    lines = [json.dumps({"type": "config", "algo": algo, "train": {"seed": seed}})]
    lines += [json.dumps({"type": "episode", "episode": i, "step": (i + 1) * ep_len, "ret": float(i),
                          "steps": ep_len}) for i in range(n_episodes)]
    lines += [json.dumps({"type": "eval", "step": 1000 * (k + 1), "wall": 60.0 * (k + 1), "success_rate": s})
              for k, s in enumerate(evals)]
    (d / "log.jsonl").write_text("\n".join(lines) + "\n")
    if final is not None:
        (d / "eval.json").write_text(json.dumps({"seed": seed, "episodes": 200, "success_rate": final,
                                                 "collision_rate": 1 - final, "timeout_rate": 0.0}))


def test_seed_summary_reads_each_finished_seed(tmp_path):
    from services.trainer.plot import read_log, seed_summary

    _fake_run(tmp_path / "a0", "oddpg", 0, 0.96, evals=(0.5, 0.92, 0.95))
    _fake_run(tmp_path / "a1", "oddpg", 1, 0.90, evals=(0.3, 0.6, 0.91))
    _fake_run(tmp_path / "b0", "ddpg", 0, 0.0, evals=(0.0, 0.0))
    _fake_run(tmp_path / "b1", "ddpg", 1, None, evals=(0.99,))  # still running: no eval.json, left out
    s = seed_summary([read_log(tmp_path / n) for n in ("a0", "a1", "b0", "b1")])
    assert s["oddpg"]["seeds"] == 2 and s["oddpg"]["mean_success"] == pytest.approx(0.93)
    assert s["oddpg"]["min_success"] == 0.90 and s["oddpg"]["seeds_at_good"] == 2
    assert [r["minutes_to_good"] for r in s["oddpg"]["per_seed"]] == [2.0, 3.0]
    assert s["ddpg"]["seeds"] == 1 and s["ddpg"]["seeds_at_good"] == 0
    assert s["ddpg"]["per_seed"][0]["minutes_to_good"] is None


def test_figure6_pools_seeds_and_writes_the_summary(tmp_path):
    from services.cli import app

    _fake_run(tmp_path / "a0", "oddpg", 0, 0.96, evals=(0.5, 0.95))
    _fake_run(tmp_path / "a1", "oddpg", 1, 0.92, evals=(0.4, 0.9))
    _fake_run(tmp_path / "b0", "ddpg", 0, 0.0, evals=(0.0,), n_episodes=10, ep_len=500)  # stands still
    _fake_run(tmp_path / "b1", "ddpg", 1, 0.5, evals=(0.2, 0.5))
    out = tmp_path / "fig" / "f6.png"
    res = CliRunner().invoke(app, ["train", "plot", *(str(tmp_path / n) for n in ("a0", "a1", "b0", "b1")),
                                   "--out", str(out)])
    assert res.exit_code == 0, res.output
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    written = json.loads(out.with_suffix(".json").read_text())
    ddpg = written["algorithms"]["ddpg"]
    assert ddpg["mean_success"] == 0.25 and ddpg["min_success"] == 0.0
    assert written["improvement"] == {"oddpg > ddpg": 1.0}
    assert "over the seeds" in res.output and "P(oddpg > ddpg) = 1.00" in res.output


def test_probability_of_improvement_and_bootstrap_by_hand():
    from services.trainer.plot import bootstrap_ci, probability_of_improvement

    # pairs (1,0) win, (1,2) lose, (2,0) win, (2,2) tie -> (1 + 0 + 1 + 0.5) / 4
    assert probability_of_improvement([1.0, 2.0], [0.0, 2.0]) == 0.625
    assert bootstrap_ci(np.array([0.9, 0.9, 0.9])) == [0.9, 0.9]
    # [0, 1, 1, 1]: a resample's mean is k/4 with k ~ Binomial(4, 3/4); P(k <= 0) = 0.4%, P(k <= 1) = 5.1%,
    # P(k <= 3) = 68.4%: the 2.5th percentile is k = 1 and the 97.5th k = 4, so the interval is [0.25, 1.0]
    assert bootstrap_ci(np.array([0.0, 1.0, 1.0, 1.0])) == [0.25, 1.0]


@pytest.mark.parametrize("algo", ["oddpg", "ddpg"])
def test_a_seed_reproduces_the_training_run(tmp_path, algo):
    # the loop is counted in env steps, not wall time: a seed gives the same episodes and weights
    # (only --max-minutes can cut two runs at different steps), so a failed seed fails again
    from common.rl.io import load_weights
    from services.trainer.local_train import LocalTrainConfig, train

    cfg = LocalTrainConfig(algo=algo, steps=500, seed=7, warmup=100, batch_size=32, utd=0.5,
                           eval_every=10**9, eval_episodes=2, final_eval=2, log_every=250)
    kw = {"hidden": (32, 32), "n_step": 5, "noise": "ou", "noise_std": 0.25}
    if algo == "oddpg":
        kw.update(floor_decay_steps=300, q_margin=-3.0)

    def run(d):
        train(cfg, d, progress=False, **kw)
        eps = [(r["ret"], r["steps"], r["outcome"]) for r in map(json.loads, (d / "log.jsonl").read_text().splitlines())
               if r["type"] == "episode"]
        return eps, load_weights(d / "weights.safetensors")[0]

    (eps_a, w_a), (eps_b, w_b) = run(tmp_path / "a"), run(tmp_path / "b")
    assert len(eps_a) >= 2 and eps_a == eps_b
    assert w_a.keys() == w_b.keys() and all(torch.equal(w_a[k], w_b[k]) for k in w_a)
