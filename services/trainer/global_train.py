"""Training of the global planner: SAC (the paper's), DDPG and DQN, all A*-guided.

``train(algo, steps, seed, out)`` is what ``agv train global`` calls. The split is the local
controller's: a :class:`PlanActor` (the planner's vectorised planning env plus a policy and the A*
guide) turns its steps into ``ExperienceBatch`` / ``EpisodeSummary`` messages, and the generic
:class:`services.trainer.learner.Learner` (a replay plus the algorithm's update rule) consumes them,
so the distributed trainer can run the same actor in another process.

A*-guided training (PAPER.md: "A* is integrated in training to speed convergence"): in each step,
with probability ``guide_prob`` (decaying linearly to 0 over ``guide_decay`` of the run), an
episode's action is replaced by the A* step (see ``PlanningMap.guide``); both kinds of experience
enter the replay.

The run folder gets ``log.jsonl`` (config, progress, eval records), ``<algo>.safetensors`` (the
weights, with the planning env's config in the metadata), ``eval.json`` (per-target outcomes on
the training map, for Figure 7) and the PNGs made by :func:`plot_runs` (Figures 7 and 8).
"""

from __future__ import annotations

import dataclasses
import json
import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from common.grid import CostMap, GridMap
from common.messages import EpisodeSummary, ExperienceBatch
from services.global_planner.env import PlanEnvConfig, PlanningMap, VecPlanEnv
from services.global_planner.policies import DdpgPolicy, DqnPolicy, SacPolicy, dqn_actions
from services.trainer.plot import group_by_algo, pooled

ALGOS = ("sac", "ddpg", "dqn")


def world_grid(world: str | Path, resolution: float = 0.05) -> tuple[GridMap, tuple[float, float]]:
    """(occupancy grid, start point) of a shipped world / world TOML, or of a map_server YAML.

    The trainer composes services (DESIGN.md section 1), so this is where the sim's rasteriser
    meets the planner's grid. Raises ValueError naming the world if it cannot be read.
    """
    p = Path(str(world))
    if p.suffix in (".yaml", ".yml"):
        from common.grid import load_map_server

        return load_map_server(p), (0.0, 0.0)
    from services.sim.world import load_world, rasterize

    try:
        w = load_world(world)
    except Exception as e:  # WorldError and file errors: one line
        raise ValueError(str(e)) from None
    g = rasterize(w, resolution)
    start = (float(w.start[0]), float(w.start[1])) if getattr(w, "start", None) is not None else (0.0, 0.0)
    return GridMap(g.data, g.resolution, (g.origin_x, g.origin_y)), start


@dataclass(frozen=True)
class GlobalTrainConfig:
    algo: str = "sac"
    steps: int = 60_000          # environment steps (exploration points) over all envs
    seed: int = 0
    world: str = "map8x4"
    n_envs: int = 8
    hidden: tuple[int, ...] = (128, 128)
    batch_size: int = 256
    buffer_size: int = 200_000   # replay capacity here (Table 2's 10^7 would not fit the run)
    warmup: int = 2000
    utd: float = 0.25            # updates per environment step
    guide_prob: float = 0.5      # initial probability of the A* step
    guide_decay: float = 0.5     # fraction of the run over which it decays to 0
    log_every: int = 2000
    eval_targets: int = 500
    eval_worlds: tuple[str, ...] = ("arena", "warehouse", "open8x8")  # not trained on
    # SAC only. With Table 2's fixed alpha = 0.2 the entropy bonus (up to ~0.28 a point) rivals
    # the per-point reward (at most 0.8), so after ~40k steps the policy learned to dither until
    # the point limit (success fell from 95% to 65%); tuning alpha toward -act_dim keeps it at 99%.
    auto_alpha: bool = True
    select_every: int = 5_000    # quick check on the training map; the best weights are kept
    select_targets: int = 150    # random (start, goal) pairs: harder than from the origin only


def make_agent(algo: str, obs_dim: int, cfg: GlobalTrainConfig) -> Any:
    if algo == "sac":
        from common.rl.sac import SAC, SACConfig

        return SAC(obs_dim, 2, SACConfig(hidden=cfg.hidden, batch_size=cfg.batch_size, seed=cfg.seed,
                                         buffer_size=cfg.buffer_size, auto_alpha=cfg.auto_alpha))
    if algo == "ddpg":
        from common.rl.ddpg import DDPG, DDPGConfig

        return DDPG(obs_dim, 2, [-1.0, -1.0], [1.0, 1.0],
                    DDPGConfig(hidden=cfg.hidden, batch_size=cfg.batch_size, seed=cfg.seed, buffer_size=cfg.buffer_size))
    if algo == "dqn":
        from common.rl.dqn import DQN, DQNConfig

        return DQN(obs_dim, len(dqn_actions()), DQNConfig(hidden=cfg.hidden, batch_size=cfg.batch_size, seed=cfg.seed,
                                                          buffer_size=cfg.buffer_size,
                                                          eps_decay_steps=max(1, cfg.steps // (2 * cfg.n_envs))))
    raise ValueError(f"unknown algorithm {algo!r} (choose from {', '.join(ALGOS)})")


def as_policy(algo: str, agent: Any, env_cfg: PlanEnvConfig, frozen: bool = True):
    """The agent as a planning policy; ``frozen``: a numpy copy of its current weights (fast)."""
    return {"sac": SacPolicy, "ddpg": DdpgPolicy, "dqn": DqnPolicy}[algo](agent, env_cfg, frozen=frozen)


class PlanActor:
    """Vectorised planning env + policy + A* guide -> ExperienceBatch / EpisodeSummary messages."""

    def __init__(self, env: VecPlanEnv, algo: str, agent: Any, name: str = "g0") -> None:
        self.env, self.algo, self.agent, self.name = env, algo, agent, name
        self.rng = np.random.default_rng(env.rng.integers(1 << 31))
        self.obs = env.reset()
        self.seq = 0
        self.episodes = 0
        self.table = dqn_actions() if algo == "dqn" else None

    def _explore(self, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(env actions [N, 2], replay actions) from the learned policy with exploration."""
        if self.algo == "sac":
            a = self.agent.act(obs, deterministic=False)
            return a, a
        if self.algo == "ddpg":
            a = self.agent.act(obs, noise=True)
            return a, a
        idx = np.array([self.agent.act(o, explore=True) for o in obs])
        return self.table[idx], idx[:, None].astype(np.float32)

    def step(self, guide_prob: float) -> tuple[ExperienceBatch, list[EpisodeSummary], dict[str, Any]]:
        env = self.env
        a_env, a_rep = self._explore(self.obs)
        use = self.rng.random(env.n) < guide_prob
        if use.any():
            g = env.guide()
            if self.algo == "dqn":  # the A* step's nearest compass direction
                k = np.argmax(g @ self.table.T, axis=1)
                a_env = np.where(use[:, None], self.table[k], a_env)
                a_rep = np.where(use[:, None], k[:, None].astype(np.float32), a_rep)
            else:
                a_env = np.where(use[:, None], g, a_env)
                a_rep = a_env
        prev = self.obs
        next_obs, rew, term, trunc, obs, info = env.step(a_env)
        self.obs = obs
        batch = ExperienceBatch(actor=self.name, algo=self.algo, seq=self.seq, policy_version=0,
                                obs=prev.astype(np.float32), act=np.asarray(a_rep, np.float32),
                                rew=rew.astype(np.float32), next_obs=next_obs.astype(np.float32),
                                terminated=term.astype(np.uint8), truncated=trunc.astype(np.uint8))
        self.seq += 1
        eps = []
        done = np.nonzero(info["done"])[0]
        for j, i in enumerate(done):
            outcome = "reached" if info["reached"][i] else "collision" if info["collided"][i] else "timeout"
            eps.append(EpisodeSummary(actor=self.name, algo=self.algo, episode=self.episodes, ret=float(info["returns"][j]),
                                      length=int(info["lengths"][j]), outcome=outcome))
            self.episodes += 1
        return batch, eps, {"guided": float(use.mean())}


# ---------------------------------------------------------------------------- evaluation
def eval_targets(cm: CostMap, start, n: int, seed: int) -> np.ndarray:
    """n random reachable free targets (cell centres) from start, reproducible for a seed."""
    reach = cm.reachable(start)
    rows, cols = np.nonzero(reach)
    rng = np.random.default_rng(seed)
    pick = rng.choice(len(rows), size=min(n, len(rows)), replace=len(rows) < n)
    x, y = cm.grid.cell_to_world(rows[pick], cols[pick])
    return np.stack([x, y], axis=1)


def evaluate(planner, grid: GridMap, start, n: int = 500, seed: int = 12345, progress: bool = False) -> dict[str, Any]:
    """Success (status "ok" = no fallback) of a planner over n random reachable targets, and the
    mean ratio of its path length to A*'s (line-of-sight-thinned) path on the same targets."""
    from services.global_planner.core import AStarPlanner, PlannerConfig, PlanningContext

    cfg = getattr(planner, "cfg", PlannerConfig())
    ctx = PlanningContext.from_grid(grid, cfg)
    astar = AStarPlanner(cfg)
    targets = eval_targets(ctx.cm, start, n, seed)
    start = np.asarray(start, np.float64)
    rows, ratios, times, nontrivial_ok, nontrivial = [], [], [], 0, 0
    for g in targets:
        res = planner.plan(ctx, start, g)
        ref = astar.plan(ctx, start, g)
        ok = res.status == "ok"
        trivial = ctx.cm.line_of_sight(start, g)
        if not trivial:
            nontrivial += 1
            nontrivial_ok += ok
        if ok and ref.status == "ok" and ref.length > 1e-6:
            ratios.append(res.length / ref.length)
        times.append(res.plan_ms)
        rows.append({"goal": [round(float(g[0]), 3), round(float(g[1]), 3)], "status": res.status,
                     "length": res.length if math.isfinite(res.length) else None, "astar_length": ref.length,
                     "line_of_sight": bool(trivial)})
    # with the fallback on, every reachable target must get a collision-free path
    from services.global_planner.core import PolicyPlanner, segments_valid

    fb = PolicyPlanner(planner.policy, dataclasses.replace(cfg, fallback=True), planner.name) \
        if isinstance(planner, PolicyPlanner) else planner
    valid = 0
    for g, row in zip(targets, rows, strict=True):
        res = fb.plan(ctx, start, g) if row["status"] != "ok" else None
        if res is None or (res.status in ("ok", "fallback") and segments_valid(ctx, res.points.astype(np.float64))):
            valid += 1
    return {"targets": len(targets), "success_rate": float(np.mean([r["status"] == "ok" for r in rows])),
            "with_fallback_valid_rate": valid / max(1, len(targets)),
            "success_rate_non_line_of_sight": nontrivial_ok / max(1, nontrivial), "non_line_of_sight_targets": nontrivial,
            "mean_length_ratio": float(np.mean(ratios)) if ratios else None,
            "median_plan_ms": float(np.median(times)), "results": rows}


def quick_success(planner, ctx, starts: np.ndarray, targets: np.ndarray) -> float:
    """Share of (start, target) pairs planned without fallback (cheap enough to run often)."""
    return float(np.mean([planner.plan(ctx, s, g).status == "ok" for s, g in zip(starts, targets, strict=True)]))


def _snapshot(agent: Any) -> dict[str, Any]:
    return {k: v.clone() for k, v in agent.state_tensors(targets=True).items()}


# ---------------------------------------------------------------------------- training
def train(algo: str = "sac", steps: int = 60_000, seed: int = 0, out: str | Path = "runs/global",
          progress: bool = True, **overrides: Any) -> dict[str, Any]:
    """Train one planner on ``world`` (default map8x4) and evaluate it; returns the summary."""
    import torch

    from services.global_planner.core import PlannerConfig, PolicyPlanner
    from services.trainer.learner import Learner, LearnerConfig

    if algo not in ALGOS:
        raise ValueError(f"unknown algorithm {algo!r} (choose from {', '.join(ALGOS)})")
    cfg = GlobalTrainConfig(algo=algo, steps=int(steps), seed=int(seed), **overrides)
    torch.set_num_threads(1)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    env_cfg = PlanEnvConfig()
    grid, start = world_grid(cfg.world)
    pmap = PlanningMap(CostMap(grid, PlannerConfig().robot_radius, PlannerConfig().margin), env_cfg)
    env = VecPlanEnv(pmap, cfg.n_envs, start, seed=cfg.seed)
    agent = make_agent(algo, env_cfg.obs_dim, cfg)
    act_dim = 1 if algo == "dqn" else 2
    learner = Learner(agent, env_cfg.obs_dim, act_dim,
                      LearnerConfig(buffer_size=min(cfg.buffer_size, cfg.steps), batch_size=cfg.batch_size,
                                    warmup=cfg.warmup, utd=cfg.utd), seed=cfg.seed)
    actor = PlanActor(env, algo, agent)
    log = (out / "log.jsonl").open("w")

    def emit(rec: dict[str, Any]) -> None:
        log.write(json.dumps(rec) + "\n")
        log.flush()

    emit({"type": "config", "algo": algo, **{k: v for k, v in dataclasses.asdict(cfg).items() if k != "algo"},
          "env": dataclasses.asdict(env_cfg), "agent": dataclasses.asdict(agent.cfg),
          "costmap": {"robot_radius": PlannerConfig().robot_radius, "margin": PlannerConfig().margin}})
    t0 = time.perf_counter()
    done_steps, next_log = 0, cfg.log_every
    window: list[EpisodeSummary] = []
    losses: dict[str, list[float]] = {}
    guided: list[float] = []
    # checkpoint selection: every select_every steps, plan to fixed targets on the training map
    # with the current policy (no fallback); the best weights so far are the ones kept
    from services.global_planner.core import PlanningContext

    sel_ctx = PlanningContext(pmap.cm, env_cfg)
    sel_starts = eval_targets(pmap.cm, start, cfg.select_targets, seed=998)
    sel_targets = eval_targets(pmap.cm, start, cfg.select_targets, seed=999)
    sel_cfg = PlannerConfig(fallback=False, tries=1)
    best = (-1.0, 0, None)
    next_sel = cfg.select_every
    bar, task = _progress(progress, algo, cfg.steps)
    while done_steps < cfg.steps:
        gp = cfg.guide_prob * max(0.0, 1.0 - done_steps / max(1.0, cfg.guide_decay * cfg.steps))
        batch, eps, info = actor.step(gp)
        learner.add(batch)
        for k, v in learner.train().items():
            losses.setdefault(k, []).append(v)
        window.extend(eps)
        guided.append(info["guided"])
        done_steps += len(batch.rew)
        if bar is not None:
            bar.update(task, completed=min(done_steps, cfg.steps))
        if done_steps >= next_log or done_steps >= cfg.steps:
            next_log += cfg.log_every
            emit(_progress_record(done_steps, actor.episodes, window, losses, guided, gp, time.perf_counter() - t0))
            window, losses, guided = [], {}, []
        if done_steps >= next_sel or done_steps >= cfg.steps:
            next_sel += cfg.select_every
            sel_planner = PolicyPlanner(as_policy(algo, agent, env_cfg), sel_cfg, algo)  # current weights
            score = quick_success(sel_planner, sel_ctx, sel_starts, sel_targets)
            emit({"type": "select", "step": done_steps, "success_rate": score})
            if score >= best[0]:
                best = (score, done_steps, _snapshot(agent))
    if bar is not None:
        bar.stop()
    if best[2] is not None:
        agent.load_state_tensors(best[2])
        emit({"type": "selected", "step": best[1], "success_rate": best[0]})
    wall = time.perf_counter() - t0
    weights = out / f"{algo}.safetensors"
    pc = PlannerConfig()
    extra = {"env": dataclasses.asdict(env_cfg), "costmap": {"robot_radius": pc.robot_radius, "margin": pc.margin},
             "trained": {"world": cfg.world, "steps": cfg.steps, "seed": cfg.seed,
                                                              "wall_s": round(wall, 1), "selected_step": best[1]}}
    if algo == "sac":
        agent.save(weights, actor_only=True, extra=extra)
    else:
        agent.save(weights, extra=extra)
    planner = PolicyPlanner(as_policy(algo, agent, env_cfg), PlannerConfig(fallback=False), algo)
    summary: dict[str, Any] = {"algo": algo, "world": cfg.world, "steps": cfg.steps, "seed": cfg.seed,
                               "wall_s": round(wall, 1), "weights": str(weights), "selected_step": best[1]}
    evals = {}
    for w in (cfg.world, *cfg.eval_worlds):
        g_w, s_w = world_grid(w)
        ev = evaluate(planner, g_w, s_w, cfg.eval_targets, seed=12345)
        evals[w] = ev
        rec = {k: v for k, v in ev.items() if k != "results"}
        emit({"type": "eval", "world": w, "step": done_steps, **rec})
        summary[w] = rec
    (out / "eval.json").write_text(json.dumps({"algo": algo, "start": list(start), "evals": evals}))
    log.close()
    summary["figures"] = [str(p) for p in plot_runs([out], out)]  # this run alone; agv plan-figures compares runs
    _print_table(summary, [cfg.world, *cfg.eval_worlds])
    return summary


def reevaluate(run: str | Path, worlds: tuple[str, ...] = ("map8x4",), targets: int = 500,
               weights: str | Path | None = None) -> dict[str, Any]:
    """Evaluate a run's weights again (e.g. with the current planner code, identically for every
    algorithm) and rewrite its eval.json; returns {world: summary}."""
    from services.global_planner.core import PlannerConfig, PolicyPlanner
    from services.global_planner.policies import load_policy

    run = Path(run)
    rec = read_run(run)
    algo = rec["algo"]
    policy = load_policy(algo, weights or run / f"{algo}.safetensors")
    planner = PolicyPlanner(policy, PlannerConfig(fallback=False), algo)
    # the policy alone, as in the paper: one deterministic rollout, no early connection to a
    # visible goal, no stall cut-off (the post-pass still drops points in line of sight)
    alone = PolicyPlanner(policy, PlannerConfig(fallback=False, tries=1, connect_visible=False, stall_steps=0), algo)
    evals, summary = {}, {}
    for w in worlds:
        g_w, s_w = world_grid(w)
        evals[w] = evaluate(planner, g_w, s_w, targets, seed=12345)
        summary[w] = {k: v for k, v in evals[w].items() if k != "results"}
    g_w, s_w = world_grid(rec["world"])
    key = f"{rec['world']}:policy_alone"
    evals[key] = evaluate(alone, g_w, s_w, targets, seed=12345)
    summary[key] = {k: v for k, v in evals[key].items() if k != "results"}
    start = s_w
    (run / "eval.json").write_text(json.dumps({"algo": algo, "start": list(start), "evals": evals}))
    return summary


def _progress(enabled: bool, algo: str, total: int):
    if not enabled:
        return None, None
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TimeElapsedColumn, TimeRemainingColumn

    bar = Progress("[bold]train global", f"[cyan]{algo}", BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                   TimeRemainingColumn(), console=Console(stderr=True))
    task = bar.add_task(algo, total=total)
    bar.start()
    return bar, task


def _progress_record(step: int, episodes: int, window: list[EpisodeSummary], losses: dict[str, list[float]],
                     guided: list[float], gp: float, wall: float) -> dict[str, Any]:
    n = len(window)
    rec: dict[str, Any] = {"type": "progress", "step": step, "episodes": episodes, "wall_s": round(wall, 2),
                           "guide_prob": round(gp, 4), "guided_share": float(np.mean(guided)) if guided else 0.0,
                           "window_episodes": n}
    if n:
        rec["success_rate"] = sum(e.outcome == "reached" for e in window) / n
        rec["collision_rate"] = sum(e.outcome == "collision" for e in window) / n
        rec["return_mean"] = float(np.mean([e.ret for e in window]))
        rec["length_mean"] = float(np.mean([e.length for e in window]))
    for k, v in losses.items():
        rec[k] = float(np.mean(v))
    # one comparable "loss" for Figure 8: the critic's (SAC, DDPG) or the Q network's (DQN)
    if "critic_loss" in losses or "q_loss" in losses:
        rec["loss"] = rec.get("critic_loss", rec.get("q_loss"))
    return rec


def _print_table(summary: dict[str, Any], worlds: list[str]) -> None:
    from rich.console import Console
    from rich.table import Table

    t = Table(title=f"global planner {summary['algo']}: evaluation without fallback")
    for col in ("world", "targets", "success", "success (not in LOS)", "length / A*", "median plan ms"):
        t.add_column(col)
    for w in worlds:
        s = summary[w]
        ratio = s["mean_length_ratio"]
        t.add_row(w, str(s["targets"]), f"{s['success_rate']:.3f}", f"{s['success_rate_non_line_of_sight']:.3f}",
                  f"{ratio:.3f}" if ratio else "-", f"{s['median_plan_ms']:.2f}")
    Console(stderr=True).print(t)


# ---------------------------------------------------------------------------- figures
def read_run(run: Path) -> dict[str, Any]:
    recs = [json.loads(x) for x in (run / "log.jsonl").read_text().splitlines() if x.strip()]
    cfg = next((r for r in recs if r["type"] == "config"), {})
    ev = json.loads((run / "eval.json").read_text()) if (run / "eval.json").exists() else None
    return {"algo": cfg.get("algo", run.name), "world": cfg.get("world", "map8x4"),
            "progress": [r for r in recs if r["type"] == "progress"], "eval": ev}


def figure7_summary(groups: dict[str, list[dict[str, Any]]]) -> dict[str, dict[str, Any]]:
    """Per algorithm and evaluation row: the success of each seed's run and their mean (Figure 7's
    comparison; one seed of RL is an anecdote, so the order is read from the mean)."""
    out: dict[str, dict[str, Any]] = {}
    for algo, runs in groups.items():
        rows: dict[str, Any] = {}
        for d in runs:
            if not d["eval"]:
                continue
            for key, ev in d["eval"]["evals"].items():
                res = ev["results"]
                ok = sum(r["status"] == "ok" for r in res) / max(1, len(res))
                rows.setdefault(key, {"per_seed": [], "targets": 0})
                rows[key]["per_seed"].append(round(ok, 4))
                rows[key]["targets"] += len(res)
        for r in rows.values():
            r["mean"] = round(float(np.mean(r["per_seed"])), 4)
        out[algo] = rows
    return out


def _band(ax, runs: list[dict[str, Any]], key: str, label: str) -> None:
    """Mean over the runs (seeds) of one algorithm, with the min-max band when there are several."""
    pooled(ax, [[(p["step"], p[key]) for p in d["progress"] if key in p] for d in runs], label)


def plot_runs(runs: list[Path], out: Path) -> list[Path]:
    """Figure 8 (reward and loss per algorithm over training) and Figure 7 (reached / failed
    targets on the map per algorithm) from run folders; several runs of one algorithm are taken as
    seeds (curves: mean and min-max band; targets: pooled). Also writes ``figure7_summary.json``.
    Returns the PNG paths."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out.mkdir(parents=True, exist_ok=True)
    groups = group_by_algo([read_run(Path(r)) for r in runs])
    fig, (ax1, ax2, ax3) = plt.subplots(1, 3, figsize=(16, 4))
    for algo, g in groups.items():
        _band(ax1, g, "return_mean", algo)
        _band(ax2, g, "loss", algo)
        _band(ax3, g, "success_rate", algo)
    ax1.set(title="(a) episode return", xlabel="environment steps", ylabel="mean return")
    ax2.set(title="(b) critic loss (SAC, DDPG: MSE; DQN: Huber)", xlabel="environment steps", ylabel="loss",
            yscale="log")
    ax3.set(title="(c) training episodes reaching the target", xlabel="environment steps",
            ylabel="share", ylim=(0, 1.02))
    for a in (ax1, ax2, ax3):
        a.legend()
        a.grid(alpha=0.3)
    fig.tight_layout()
    f8 = out / "figure8_reward_loss.png"
    fig.savefig(f8, dpi=120)
    plt.close(fig)

    paths = [f8]
    with_eval = {a: [d for d in g if d["eval"]] for a, g in groups.items()}
    with_eval = {a: g for a, g in with_eval.items() if g}
    if with_eval:
        summary = figure7_summary(with_eval)
        (out / "figure7_summary.json").write_text(json.dumps(summary, indent=1))
        paths.append(_figure7(with_eval, summary, out, plt))
    return paths


def _figure7(groups: dict[str, list[dict[str, Any]]], summary: dict[str, dict[str, Any]], out: Path, plt) -> Path:
    # row 1: the planner as run (post-pass, K tries, no fallback); row 2, when evaluated: the
    # policy alone (one deterministic rollout), closest to the paper's Figure 7
    runs = [d for g in groups.values() for d in g]
    rows = [("", "planner")] + ([(":policy_alone", "policy alone")]
                                if all(f"{d['world']}:policy_alone" in d["eval"]["evals"] for d in runs) else [])
    fig, axes = plt.subplots(len(rows), len(groups), figsize=(5.5 * len(groups), 3.4 * len(rows)), squeeze=False)
    for i, (suffix, label) in enumerate(rows):
        for ax, (algo, g) in zip(axes[i], groups.items(), strict=True):
            world = g[0]["world"]
            grid, start = world_grid(world)
            xmin, ymin, xmax, ymax = grid.bounds
            ax.imshow(grid.data == 100, origin="lower", extent=(xmin, xmax, ymin, ymax), cmap="Greys")
            res = [r for d in g for r in d["eval"]["evals"][world + suffix]["results"]]
            ok = np.array([r["goal"] for r in res if r["status"] == "ok"]).reshape(-1, 2)
            bad = np.array([r["goal"] for r in res if r["status"] != "ok"]).reshape(-1, 2)
            ax.scatter(ok[:, 0], ok[:, 1], s=6, c="tab:green", label=f"reached ({len(ok)})")
            ax.scatter(bad[:, 0], bad[:, 1], s=10, c="tab:red", marker="x", label=f"failed ({len(bad)})")
            ax.plot(*start, "b*", ms=12)
            row = summary[algo][world + suffix]
            seeds = "" if len(g) == 1 else f"\n{len(g)} seeds: " + " / ".join(f"{x:.1%}" for x in row["per_seed"])
            ax.set(title=f"{algo} ({label}): {row['mean']:.1%} of {len(res)}{seeds}")
            ax.legend(loc="upper right", fontsize=7)
    fig.tight_layout()
    f7 = out / "figure7_targets.png"
    fig.savefig(f7, dpi=120)
    plt.close(fig)
    return f7


if __name__ == "__main__":  # python -m services.trainer.global_train RUN_DIR... OUT_DIR
    if len(sys.argv) < 3:
        print("usage: python -m services.trainer.global_train RUN_DIR... OUT_DIR", file=sys.stderr)
        raise SystemExit(2)
    for p in plot_runs([Path(a) for a in sys.argv[1:-1]], Path(sys.argv[-1])):
        print(p)
