"""`agv train local`: the controller's actor and learner joined in one process.

Loop: the actor steps the env ``chunk`` times (ExperienceBatch, EpisodeSummary), the learner adds the
batches and does the updates the update-to-data ratio has earned, and every ``sync_every`` steps the
actor takes the learner's PolicyWeights. Every ``eval_every`` steps the current weights are saved and
evaluated without exploration through the run-time controller (the best are kept). At the end the
best weights get the full evaluation (``final_eval`` targets).

Files in ``out``: ``log.jsonl`` (one "config" line; per episode: return, steps, outcome; per interval:
losses, PID share, steps/s; per evaluation: rates), ``weights.safetensors`` (best), ``last.safetensors``,
``eval.json`` (final evaluation).
"""

from __future__ import annotations

import json
import logging
import time
from collections import deque
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import torch

from services.trainer.actor import Actor
from services.trainer.algos import LOCAL_ALGOS, load_init, read_init
from services.trainer.envs import make_env, reset_options
from services.trainer.evaluate import evaluate_named
from services.trainer.learner import Learner, LearnerConfig

log = logging.getLogger("agv.trainer")


@dataclass(frozen=True)
class LocalTrainConfig:
    algo: str = "oddpg"
    steps: int = 200_000
    seed: int = 0
    world: str = "open8x8"
    max_minutes: float = 60.0
    chunk: int = 50               # env steps between learner turns
    sync_every: int = 50          # env steps between weight hand-overs
    utd: float = 0.5              # updates per env step
    batch_size: int = 256
    warmup: int = 1000
    log_every: int = 2000         # steps between interval records
    eval_every: int = 10_000
    eval_episodes: int = 50
    final_eval: int = 200
    eval_seed: int = 10_000
    goals: str = "random"
    time_penalty: float = 0.0     # per-step penalty added to eq. (3) (0 = the paper's reward)
    proximity_penalty: float = 0.0  # shaping: up to this much per step near obstacles (0 = eq. (3))
    init: str = ""                # weights file to start from (fine-tuning); "" = fresh networks
    starts: str = "origin"        # training episodes start at the origin (the paper) or "random"


class JsonlLog:
    def __init__(self, path: Path) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        self.f = path.open("w")

    def write(self, kind: str, **rec: Any) -> None:
        self.f.write(json.dumps({"type": kind, **rec}) + "\n")
        self.f.flush()

    def close(self) -> None:
        self.f.close()


def train(cfg: LocalTrainConfig, out: Path, progress: bool = True, **algo_kw: Any) -> dict[str, Any]:
    torch.set_num_threads(1)
    init = read_init(Path(cfg.init), cfg.algo) if cfg.init else None  # a bad file fails before anything starts
    out.mkdir(parents=True, exist_ok=True)
    from services.sim.env import RewardConfig

    reward = RewardConfig(time_penalty=cfg.time_penalty, proximity_penalty=cfg.proximity_penalty)
    env = make_env(cfg.world, cfg.goals, random_start=cfg.starts == "random", reward=reward)
    eval_env = make_env(cfg.world, cfg.goals, reward=reward)
    obs_dim = int(env.observation_space.shape[0])
    low, high = env.action_space.low, env.action_space.high
    parts = LOCAL_ALGOS[cfg.algo](obs_dim, low, high, cfg.seed, cfg.steps,
                                  batch_size=cfg.batch_size, **algo_kw)
    learner = Learner(parts.rule, obs_dim, parts.act_dim,
                      LearnerConfig(batch_size=cfg.batch_size, warmup=cfg.warmup, utd=cfg.utd), cfg.seed)
    if init is not None:
        load_init(parts, init, Path(cfg.init))
        parts.policy.load(learner.weights())
    actor = Actor(env, parts.policy, "a0", batch_size=cfg.chunk, seed=cfg.seed,
                  reset_options=lambda rng: reset_options(cfg.starts), n_step=algo_kw.get("n_step", 1))
    jl = JsonlLog(out / "log.jsonl")
    jl.write("config", algo=cfg.algo, train=asdict(cfg), algo_config=parts.config, extra=algo_kw)
    t0 = time.monotonic()
    best = (-1.0, 0)
    recent: deque[str] = deque(maxlen=100)
    loss_sums: dict[str, float] = {}
    n_loss = 0
    next_log, next_eval = cfg.log_every, cfg.eval_every
    bar = _Bar(cfg.steps, cfg.algo, progress)

    def evaluate(step: int) -> float:
        nonlocal best
        ck = out / "last.safetensors"
        parts.save(ck, {"step": step, "seed": cfg.seed})
        res = evaluate_named(eval_env, cfg.algo, str(ck), cfg.eval_episodes, cfg.eval_seed + 50_000)
        s = res.summary()
        jl.write("eval", step=step, wall=time.monotonic() - t0, **s)
        if s["success_rate"] > best[0]:
            best = (s["success_rate"], step)
            (out / "weights.safetensors").write_bytes(ck.read_bytes())
        return s["success_rate"]

    try:
        while actor.steps < cfg.steps and time.monotonic() - t0 < cfg.max_minutes * 60:
            o = actor.run(cfg.chunk)
            for b in o.batches:
                learner.add(b)
            losses = learner.train()
            if losses:
                n_loss += 1
                for k, v in losses.items():
                    loss_sums[k] = loss_sums.get(k, 0.0) + v
            if actor.steps % cfg.sync_every < cfg.chunk and learner.ready:
                parts.policy.load(learner.weights())
            for ep in o.episodes:
                recent.append(ep.outcome)
                jl.write("episode", episode=ep.episode, step=actor.steps, ret=ep.ret, steps=ep.length,
                         outcome=ep.outcome, version=ep.policy_version, wall=time.monotonic() - t0)
            if actor.steps >= next_log:
                next_log += cfg.log_every
                wall = time.monotonic() - t0
                jl.write("interval", step=actor.steps, wall=wall, sps=actor.steps / wall,
                         losses={k: v / max(1, n_loss) for k, v in loss_sums.items()},
                         **parts.policy.pop_stats(), **learner.stats(),
                         success_recent=_rate(recent))
                loss_sums, n_loss = {}, 0
            if actor.steps >= next_eval:
                next_eval += cfg.eval_every
                bar.note(f"eval {evaluate(actor.steps):.0%}")
            bar.update(actor.steps, actor.episode, _rate(recent))
        wall = time.monotonic() - t0
        if next_eval - cfg.eval_every != actor.steps:  # the last steps were not evaluated yet
            evaluate(actor.steps)
        final = evaluate_named(eval_env, cfg.algo, str(out / "weights.safetensors"), cfg.final_eval,
                               cfg.eval_seed).summary()
        final.update(train_steps=actor.steps, train_wall_s=wall, best_step=best[1], seed=cfg.seed,
                     world=cfg.world, goals=cfg.goals, algo=cfg.algo)
        jl.write("final", **final)
        (out / "eval.json").write_text(json.dumps(final, indent=2) + "\n")
        return final
    finally:
        bar.close()
        jl.close()
        env.close()
        eval_env.close()


def _rate(outcomes) -> float:
    return sum(o == "reached" for o in outcomes) / len(outcomes) if outcomes else 0.0


class _Bar:
    """A rich progress bar on stderr (silent when ``enabled`` is false)."""

    def __init__(self, total: int, algo: str, enabled: bool) -> None:
        self.p = None
        if not enabled:
            return
        from rich.console import Console
        from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

        self.p = Progress(TextColumn(f"[bold]{algo}"), BarColumn(), TextColumn("{task.completed}/{task.total}"),
                          TextColumn("{task.fields[info]}"), TimeElapsedColumn(), TimeRemainingColumn(),
                          console=Console(stderr=True), refresh_per_second=2)
        self.task = self.p.add_task(algo, total=total, info="")
        self.extra = ""
        self.p.start()

    def update(self, steps: int, episodes: int, success: float) -> None:
        if self.p:
            self.p.update(self.task, completed=steps,
                          info=f"ep {episodes} success(100) {success:.0%} {self.extra}")

    def note(self, s: str) -> None:
        self.extra = s

    def close(self) -> None:
        if self.p:
            self.p.stop()
