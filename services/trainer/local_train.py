"""`agv train local`: the controller's actor and learner joined in one process.

Loop: the actor steps the env ``chunk`` times (ExperienceBatch, EpisodeSummary), the learner adds the
batches and does the updates the update-to-data ratio has earned, and every ``sync_every`` steps the
actor takes the learner's PolicyWeights. Every ``eval_every`` steps the current weights are saved and
evaluated without exploration through the run-time controller (the best are kept). At the end the
best weights get the full evaluation (``final_eval`` targets): for oddpg both as run (actor + critic
Q-filter + PID) and the actor alone (``oddpg-actor``), so the table says what the network does on its own.

Who acted: ODDPG's executed actions come from the actor or from the PID (the decaying floor and the
Q-filter). Each training episode records ``pid_share`` (its executed actions the PID chose), and the
progress display separates, over the last :data:`WINDOW` training episodes:

- ``reached`` (``success``): the episodes that reached the target (with exploration noise and the PID floor);
- ``actor's own`` (``actor_led_success``): the episodes that reached it with the actor choosing more than
  half of the executed actions (pid_share < 0.5), over the same episodes: the policy's own success;
- ``PID acted`` (``pid_share``): the executed actions the PID chose, over all steps of those episodes.

The periodic and final evaluations (no exploration, fixed targets) are labelled with the controller
they ran and their number of targets, so they are not read as the training rates.

N robots (``envs`` > 1, ``agv train local --envs N``): the actor steps an :class:`AgvNavVectorEnv`
(services/trainer/vector.py) and the policy acts on the N observations in one forward, with a PID
tracker and a noise process per robot (policies.batch_policy). The learner does ``updates_per_step``
updates per vector step (default ``utd``), so the update-to-data ratio is that over N
(:func:`update_ratio`); ``chunk`` stays in env steps (whole vector steps, at least one). One robot runs
the single-env actor, as before ``envs`` existed.

Files in ``out``: ``log.jsonl`` (one "config" line; per episode: return, steps, outcome, pid_share, and
its robot with N; per interval: losses, PID share, steps/s since the start (``sps``), the interval's env
steps/s and updates/s over its training time, evaluations left out (``env_sps``, ``updates_per_s``,
``train_s``, and its CPU time ``cpu_s``), the window's rates; per evaluation: rates), ``weights.safetensors``
(best), ``last.safetensors``, ``eval.json`` (final evaluation). The weights' metadata carries the loop's
config and the algorithm options, so a file says how it was trained.
"""

from __future__ import annotations

import json
import logging
import time
from collections import deque
from collections.abc import Callable
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np

from services.trainer.recipe import RECIPE, LocalTrainConfig

__all__ = ["LocalTrainConfig", "JsonlLog", "algo_options", "final_evaluation", "train", "window_stats", "WINDOW"]

log = logging.getLogger("agv.trainer")

WINDOW = 100           # training episodes the progress display's rates are over
ACTOR_LED = 0.5        # an episode is the actor's when the PID chose less than this share of its actions


class JsonlLog:
    def __init__(self, path: Path) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        self.f = path.open("w")

    def write(self, kind: str, **rec: Any) -> None:
        self.f.write(json.dumps({"type": kind, **rec}) + "\n")
        self.f.flush()

    def close(self) -> None:
        self.f.close()


class _WhoActed:
    """The actor's policy, recording for each executed action whether its guide (ODDPG's PID) chose it.

    It uses only the Policy protocol: after every ``act`` the inner policy's ``pop_stats()`` says
    whether that one action was the guide's; the counts are kept here, per step (so each finished
    episode takes its own steps, in order) and per interval (``pop_stats``, as before).
    """

    def __init__(self, policy: Any) -> None:
        self.policy = policy
        self.algo = policy.algo
        self._steps: deque[bool] = deque()
        self._n = self._guide = 0

    @property
    def version(self) -> int:
        return self.policy.version

    def reset(self) -> None:
        self.policy.reset()

    def act(self, obs: np.ndarray, explore: bool, step: int) -> tuple[np.ndarray, np.ndarray]:
        out = self.policy.act(obs, explore, step)
        guided = self.policy.pop_stats().get("guide_share", 0.0) > 0.5
        self._steps.append(guided)
        self._n += 1
        self._guide += guided
        return out

    def load(self, weights: Any) -> None:
        self.policy.load(weights)

    def pop_stats(self) -> dict[str, float]:
        share = self._guide / self._n if self._n else 0.0
        self._n = self._guide = 0
        return {"guide_share": share}

    def episode_guided(self, length: int) -> int:
        """The guide's actions among the oldest ``length`` recorded steps (one finished episode)."""
        return sum(self._steps.popleft() for _ in range(min(length, len(self._steps))))


def window_stats(episodes: list[tuple[str, int, int]]) -> dict[str, float]:
    """Rates over training episodes given as (outcome, steps, PID-chosen steps): ``success`` (reached),
    ``actor_led_success`` (reached with the PID choosing less than half the steps), ``pid_share``
    (PID-chosen steps over all steps). Empty: zeros."""
    n = len(episodes)
    steps = sum(s for _, s, _ in episodes)
    return {"episodes": n,
            "success": sum(o == "reached" for o, _, _ in episodes) / n if n else 0.0,
            "actor_led_success": sum(o == "reached" and g < ACTOR_LED * s for o, s, g in episodes) / n if n else 0.0,
            "pid_share": sum(g for _, _, g in episodes) / steps if steps else 0.0}


def algo_options(cfg: LocalTrainConfig, **options: Any) -> dict[str, Any]:
    """The LOCAL_ALGOS keywords a run of ``cfg`` gets: the recipe's for ``cfg.algo`` with ``options`` over them
    (an option in neither is the algorithm config's own default)."""
    return {**RECIPE.kwargs(cfg.algo), **options}


def train(cfg: LocalTrainConfig, out: Path, progress: bool = True, **options: Any) -> dict[str, Any]:
    """Train ``cfg.algo``; ``options`` are LOCAL_ALGOS keywords over the recipe's (``recipe.RECIPE``)."""
    import torch

    from services.sim.env import RewardConfig
    from services.trainer.actor import Actor, VectorActor
    from services.trainer.algos import LOCAL_ALGOS, load_init, read_init
    from services.trainer.envs import reset_options
    from services.trainer.learner import Learner, LearnerConfig
    from services.trainer.policies import batch_policy

    torch.set_num_threads(1)
    init = read_init(Path(cfg.init), cfg.algo) if cfg.init else None  # a bad file fails before anything starts
    opts = algo_options(cfg, **options)
    out.mkdir(parents=True, exist_ok=True)
    reward = RewardConfig(time_penalty=cfg.time_penalty, proximity_penalty=cfg.proximity_penalty)
    env, eval_env = make_envs(cfg, reward)
    obs_dim = int(env.observation_space.shape[0])
    low, high = env.action_space.low, env.action_space.high
    parts = LOCAL_ALGOS[cfg.algo](obs_dim, low, high, cfg.seed, cfg.steps, batch_size=cfg.batch_size, **opts)
    learner = Learner(parts.rule, obs_dim, parts.act_dim,
                      LearnerConfig(batch_size=cfg.batch_size, warmup=cfg.warmup, utd=update_ratio(cfg)), cfg.seed)
    # one robot: the single-env actor, exactly as before --envs; N: one batched policy call per vector step
    policy: Any = _WhoActed(parts.policy) if cfg.envs == 1 else batch_policy(parts.policy, cfg.envs)
    if init is not None:
        load_init(parts, init, Path(cfg.init))
        policy.load(learner.weights())
    actor_cls = Actor if cfg.envs == 1 else VectorActor
    actor = actor_cls(env, policy, "a0", batch_size=cfg.chunk, seed=cfg.seed,
                      reset_options=lambda rng: reset_options(cfg.starts), n_step=parts.n_step)
    rates = _Rates()
    jl = JsonlLog(out / "log.jsonl")
    jl.write("config", algo=cfg.algo, train=asdict(cfg), algo_config=parts.config, extra=opts)
    if hasattr(eval_env, "names"):  # training across generated worlds: the fixed evaluation set
        jl.write("eval_worlds", worlds=list(eval_env.names))
    meta = {"seed": cfg.seed, "train": asdict(cfg), "options": opts}
    t0 = time.monotonic()
    best = (-1.0, 0)
    recent: deque[tuple[str, int, int]] = deque(maxlen=WINDOW)
    loss_sums: dict[str, float] = {}
    n_loss = 0
    next_log, next_eval = cfg.log_every, cfg.eval_every
    screen = _Screen(cfg.steps, cfg.algo, progress, cfg.eval_every)

    def evaluate(step: int) -> None:
        nonlocal best
        ck = out / "last.safetensors"
        parts.save(ck, {"step": step, **meta})
        t_eval, cpu_eval = time.monotonic(), time.process_time()
        s = _evaluate(eval_env, cfg.algo, ck, cfg.eval_episodes, cfg.eval_seed + 50_000,
                      screen.task(f"evaluating step {step}", cfg.eval_episodes, transient=True))
        rates.pause(time.monotonic() - t_eval, time.process_time() - cpu_eval)
        jl.write("eval", step=step, wall=time.monotonic() - t0, **s)
        screen.evaluated(step, s)
        if s["success_rate"] > best[0]:
            best = (s["success_rate"], step)
            (out / "weights.safetensors").write_bytes(ck.read_bytes())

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
                policy.load(learner.weights())
            for ep, info in zip(o.episodes, o.infos, strict=True):
                guided = policy.episode_guided(ep.length) if cfg.envs == 1 else info["guided_steps"]
                recent.append((ep.outcome, ep.length, guided))
                robot = {"robot": info["robot"]} if cfg.envs > 1 else {}
                jl.write("episode", episode=ep.episode, step=actor.steps, ret=ep.ret, steps=ep.length,
                         outcome=ep.outcome, pid_share=guided / ep.length, version=ep.policy_version,
                         wall=time.monotonic() - t0, **robot, **_world_fields(info))
            if actor.steps >= next_log:
                next_log += cfg.log_every
                wall = time.monotonic() - t0
                w = window_stats(list(recent))
                jl.write("interval", step=actor.steps, wall=wall, sps=actor.steps / wall,
                         **rates.interval(actor.steps, learner.updates),
                         losses={k: v / max(1, n_loss) for k, v in loss_sums.items()},
                         **policy.pop_stats(), **learner.stats(), success_recent=w["success"],
                         actor_led_success_recent=w["actor_led_success"], pid_share_recent=w["pid_share"])
                loss_sums, n_loss = {}, 0
            if actor.steps >= next_eval:
                next_eval += cfg.eval_every
                evaluate(actor.steps)
            screen.training(actor.steps, actor.episode, window_stats(list(recent)), rates.last)
        wall = time.monotonic() - t0
        if best[1] == 0:  # no periodic evaluation yet: the last weights are the only candidate
            parts.save(out / "last.safetensors", {"step": actor.steps, **meta})
            (out / "weights.safetensors").write_bytes((out / "last.safetensors").read_bytes())
            best = (best[0], actor.steps)
        elif next_eval - cfg.eval_every != actor.steps:  # the last steps were not evaluated yet
            evaluate(actor.steps)
        final = final_evaluation(eval_env, cfg, out / "weights.safetensors", screen.task)
        final.update(train_steps=actor.steps, train_wall_s=wall, best_step=best[1], seed=cfg.seed,
                     world=cfg.world, goals=cfg.goals, algo=cfg.algo)
        jl.write("final", **final)
        (out / "eval.json").write_text(json.dumps(final, indent=2) + "\n")
        return final
    finally:
        screen.close()
        jl.close()
        env.close()
        eval_env.close()


def make_envs(cfg: LocalTrainConfig, reward: Any) -> tuple[Any, Any]:
    """(training env, evaluation env): drawn generated worlds and a fixed evaluation set where --world
    names a generated family without a seed (services/trainer/worlds.py), else the named worlds."""
    from services.trainer.envs import make_env
    from services.trainer.worlds import make_eval_env, make_train_env, uses_schedule

    if cfg.envs > 1:
        from services.trainer.vector import make_vector_env

        train_env = make_vector_env(cfg, reward)
    elif uses_schedule(cfg.world):
        train_env = make_train_env(cfg, reward)
    else:
        train_env = make_env(cfg.world, cfg.goals, random_start=cfg.starts == "random", reward=reward)
    eval_env = make_eval_env(cfg, reward) if uses_schedule(cfg.world) else make_env(cfg.world, cfg.goals, reward=reward)
    return train_env, eval_env


def updates_per_vector_step(cfg: LocalTrainConfig) -> float:
    """Gradient updates per vector step (one step of all ``cfg.envs`` robots): ``updates_per_step``, or
    ``utd`` where it is not set (one robot: ``utd`` per env step, as before ``--envs``)."""
    return cfg.utd if cfg.updates_per_step is None else cfg.updates_per_step


def update_ratio(cfg: LocalTrainConfig) -> float:
    """Updates per env step (the learner's update-to-data ratio): per vector step over the robots, so
    with a fixed count per vector step (Stable-Baselines3's train_freq / gradient_steps with n_envs) the
    ratio falls as 1 / envs. One robot and no ``updates_per_step``: ``utd`` itself, the same float."""
    if cfg.envs == 1 and cfg.updates_per_step is None:
        return cfg.utd
    return updates_per_vector_step(cfg) / cfg.envs


class _Rates:
    """Env steps/s and updates/s per log interval, over training time only (evaluations paused out), and
    the process's CPU time in it (``cpu_s``): on a shared machine steps per CPU second compare where
    wall-clock rates follow the other processes' load."""

    def __init__(self) -> None:
        self.t, self.cpu = time.monotonic(), time.process_time()
        self.steps = self.updates = 0
        self.paused = self.paused_cpu = 0.0
        self.last: dict[str, float] = {}

    def pause(self, seconds: float, cpu_seconds: float) -> None:
        self.paused += seconds
        self.paused_cpu += cpu_seconds

    def interval(self, steps: int, updates: int) -> dict[str, float]:
        now, cpu = time.monotonic(), time.process_time()
        dt = max(1e-9, now - self.t - self.paused)
        self.last = {"env_sps": (steps - self.steps) / dt, "updates_per_s": (updates - self.updates) / dt,
                     "train_s": dt, "cpu_s": cpu - self.cpu - self.paused_cpu}
        self.t, self.cpu, self.steps, self.updates, self.paused, self.paused_cpu = now, cpu, steps, updates, 0.0, 0.0
        return self.last


def _world_fields(info: dict[str, Any]) -> dict[str, Any]:
    """The episode's world and sensor draws, for its log line (training across worlds only)."""
    return {k: info[k] for k in ("world", "sensors") if k in info}


def final_evaluation(env: Any, cfg: LocalTrainConfig, weights: Path,
                     task: Callable[..., Callable[[dict[str, Any]], None] | None] | None = None) -> dict[str, Any]:
    """The best weights over ``cfg.final_eval`` targets (seeds ``eval_seed`` on): the run-time controller's
    summary, and for oddpg its actor alone under ``"actor_alone"`` (``oddpg-actor``)."""
    names = [cfg.algo] + (["oddpg-actor"] if cfg.algo == "oddpg" else [])
    rows = [_evaluate(env, n, weights, cfg.final_eval, cfg.eval_seed,
                      task(f"final evaluation: {n}", cfg.final_eval) if task else None) for n in names]
    final = {**rows[0], "eval_seed": cfg.eval_seed}
    if len(rows) > 1:
        final["actor_alone"] = rows[1]
    return final


def _evaluate(env: Any, controller: str, weights: Path, episodes: int, seed: int,
              on_episode: Callable[[dict[str, Any]], None] | None) -> dict[str, Any]:
    from services.trainer.evaluate import evaluate_named

    return evaluate_named(env, controller, str(weights), episodes, seed, on_episode=on_episode).summary()


def final_rows(final: dict[str, Any]) -> tuple[list[dict[str, Any]], str]:
    """The final evaluation as table rows (the run-time controller, then for oddpg its actor alone) and
    a legend that says what each row ran and how it differs from the progress display's numbers."""
    from services.trainer.ship import RUNS_SHORT

    rows = [final] + ([final["actor_alone"]] if final.get("actor_alone") else [])
    first = final.get("eval_seed")
    seeds = f"env seeds {first}-{first + final['episodes'] - 1}" if first is not None else "fixed env seeds"
    lines = [f"  {r['controller']}: {RUNS_SHORT.get(r['controller'], r['controller'])}" for r in rows]
    lines.append(f"  targets: {seeds}, the same for every row, no exploration. The progress display's 'train' "
                 f"rates are training episodes (exploration noise, the PID floor); its 'eval' used other targets and "
                 f"that step's weights")
    if final.get("algo") == "oddpg":
        lines.append("  actor's own: training episodes that reached the target with the actor choosing more than half "
                     "of the executed actions; PID acted: the executed actions the PID chose")
    return rows, "\n".join(lines)


def describe_eval(s: dict[str, Any]) -> str:
    share = s.get("pid_share")
    return f"{s['success_rate']:.1%}" + ("" if share is None else f", PID chose {share:.1%}")


class _Screen:
    """The progress display on stderr (nothing when ``enabled`` is false): the training bar, a line of
    training rates over the last WINDOW episodes, a line for the latest periodic evaluation, and a bar per
    evaluation while it runs (the final ones stay on screen)."""

    def __init__(self, total: int, algo: str, enabled: bool, eval_every: int = 0) -> None:
        self.live = None
        self.algo = algo
        if not enabled:
            return
        from rich.console import Console, Group
        from rich.live import Live
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

        self.progress = Progress(TextColumn("[bold]{task.description}"), BarColumn(bar_width=30),
                                 MofNCompleteColumn(), TextColumn("{task.fields[info]}"), TimeElapsedColumn())
        self.train_task = self.progress.add_task(f"train {algo}", total=total, info="")
        self.lines = _Lines()
        self.lines.set("train", "train: no episode finished yet")
        self.lines.set("eval", f"eval: none yet (every {eval_every} steps)")
        self.live = Live(Group(self.progress, self.lines), console=Console(stderr=True), refresh_per_second=2)
        self.live.start()

    def training(self, steps: int, episodes: int, w: dict[str, float], rates: dict[str, float] | None = None) -> None:
        if not self.live:
            return
        info = f"ep {episodes}"
        if rates:
            info += f" | {rates['env_sps']:.0f} env steps/s, {rates['updates_per_s']:.0f} updates/s"
        self.progress.update(self.train_task, completed=steps, info=info)
        if w["episodes"]:
            text = f"train, last {w['episodes']} ep (exploring): reached {w['success']:.0%}"
            if self.algo == "oddpg":
                text += f" | actor's own {w['actor_led_success']:.0%} | PID acted {w['pid_share']:.0%}"
            self.lines.set("train", text)

    def evaluated(self, step: int, s: dict[str, Any]) -> None:
        if self.live:
            self.lines.set("eval", f"eval @{step} ({s['controller']} as run, {s['episodes']} targets): "
                                   f"reached {describe_eval(s)}")

    def task(self, label: str, total: int, transient: bool = False) -> Callable[[dict[str, Any]], None] | None:
        """A bar for an evaluation of ``total`` episodes; returns its per-episode callback (None: no display)."""
        if not self.live:
            return None
        t = self.progress.add_task(label, total=total, info="")
        done = {"n": 0, "reached": 0}

        def advance(ep: dict[str, Any]) -> None:
            done["n"] += 1
            done["reached"] += ep["outcome"] == "reached"
            self.progress.update(t, advance=1, info=f"reached {done['reached'] / done['n']:.1%}")
            if transient and done["n"] >= total:
                self.progress.remove_task(t)

        return advance

    def close(self) -> None:
        if self.live:
            self.live.stop()


class _Lines:
    """Named text lines, rendered in the order first set (a rich renderable)."""

    def __init__(self) -> None:
        self.text: dict[str, str] = {}

    def set(self, key: str, text: str) -> None:
        self.text[key] = text

    def __rich__(self) -> Any:
        from rich.text import Text

        return Text("\n".join(self.text.values()))
