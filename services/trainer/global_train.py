"""Training of the global planner: SAC (the paper's), SAC with the paper's state (``sac-paper``),
DDPG and DQN, all A*-guided; and the evaluation behind Figure 7 and the planner table.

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
weights, with the planning env's config in the metadata), ``eval.json`` (per-target outcomes of the
planner as run and of the policy alone, on the training map and unseen worlds: :func:`evaluate_run`)
and the PNGs made by :func:`plot_runs` (Figures 7 and 8, and the planner table).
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
from services.global_planner.policies import DdpgPolicy, DqnPolicy, SacPolicy, base_algo, dqn_actions
from services.sim.worldgrid import world_grid  # noqa: F401  (re-exported: bench/planner.py, tests)
from services.trainer.plot import group_by_algo, pooled

# what `agv train global --algo` takes: the learned planners of the registry that have weights
ALGOS = ("sac", "sac-paper", "ddpg", "dqn")
# the evaluation worlds: map8x4 is trained on; the others are never seen in training or selection
EVAL_WORLDS = ("map8x4", "arena", "warehouse", "maze")


def env_config_for(algo: str) -> PlanEnvConfig:
    """The planning env (its state) an algorithm trains with: sac-paper sees the paper's state."""
    return PlanEnvConfig(state="paper") if algo == "sac-paper" else PlanEnvConfig()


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
    # the final evaluation (both modes, eval_targets each) on the training map and these (unseen) worlds;
    # `agv plan-figures` evaluates the unseen worlds of several runs in one process (A* references shared)
    eval_worlds: tuple[str, ...] = ()
    # SAC only. With Table 2's fixed alpha = 0.2 the entropy bonus (up to ~0.28 a point) rivals
    # the per-point reward (at most 0.8), so after ~40k steps the policy learned to dither until
    # the point limit (success fell from 95% to 65%); tuning alpha toward -act_dim keeps it at 99%.
    auto_alpha: bool = True
    select_every: int = 5_000    # quick check on the training map; the best weights are kept
    select_targets: int = 150    # random (start, goal) pairs: harder than from the origin only


def make_agent(algo: str, obs_dim: int, cfg: GlobalTrainConfig) -> Any:
    algo = base_algo(algo)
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
    return {"sac": SacPolicy, "ddpg": DdpgPolicy, "dqn": DqnPolicy}[base_algo(algo)](agent, env_cfg, frozen=frozen)


class PlanActor:
    """Vectorised planning env + policy + A* guide -> ExperienceBatch / EpisodeSummary messages."""

    def __init__(self, env: VecPlanEnv, algo: str, agent: Any, name: str = "g0") -> None:
        self.env, self.algo, self.agent, self.name = env, base_algo(algo), agent, name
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


_ASTAR_CACHE: dict[tuple, list[float]] = {}


def _astar_lengths(ctx, cfg, world: str, start: np.ndarray, targets: np.ndarray) -> list[float]:
    """A*'s (line-of-sight-thinned) path length to each target: the reference of "length / A*",
    computed once per world and target set in a process (every planner is compared on the same)."""
    from services.global_planner.core import AStarPlanner

    key = (world, cfg.robot_radius, cfg.margin, *start.tolist(), targets.tobytes()) if world else None
    if key is None or key not in _ASTAR_CACHE:
        astar = AStarPlanner(cfg)
        lengths = [astar.plan(ctx, start, g).length for g in targets]
        if key is None:
            return lengths
        _ASTAR_CACHE[key] = lengths
    return _ASTAR_CACHE[key]


def evaluate(planner, grid: GridMap, start, n: int = 500, seed: int = 12345, progress: bool = False,
             world: str = "") -> dict[str, Any]:
    """A planner as configured over n random reachable targets from ``start`` (the model card's
    evaluation). Per target: status, stage, length, A*'s length, whether the start sees it, and
    whether the path is collision-free. ``success_rate`` = status "ok" (the planner's own path:
    skip, policy or retry, never the A* fallback); ``stage_shares`` = the share of targets each
    stage produced (no_path counted apart); ``valid_rate`` = a collision-free path of any stage."""
    from services.global_planner.core import PlannerConfig, PlanningContext, segments_valid

    cfg = getattr(planner, "cfg", PlannerConfig())
    ctx = PlanningContext.from_grid(grid, cfg)
    targets = eval_targets(ctx.cm, start, n, seed)
    start = np.asarray(start, np.float64)
    ref = _astar_lengths(ctx, cfg, world, start, targets)
    rows, ratios, times, nontrivial_ok, nontrivial = [], [], [], 0, 0
    for g, ref_len in zip(targets, ref, strict=True):
        res = planner.plan(ctx, start, g)
        ok = res.status == "ok"
        valid = res.status != "no_path" and segments_valid(ctx, res.points.astype(np.float64))
        trivial = ctx.cm.line_of_sight(start, g)
        if not trivial:
            nontrivial += 1
            nontrivial_ok += ok
        if ok and math.isfinite(ref_len) and ref_len > 1e-6:
            ratios.append(res.length / ref_len)
        times.append(res.plan_ms)
        rows.append({"goal": [round(float(g[0]), 3), round(float(g[1]), 3)], "status": res.status,
                     "stage": "no_path" if res.status == "no_path" else res.stage,
                     "length": res.length if math.isfinite(res.length) else None, "astar_length": ref_len,
                     "line_of_sight": bool(trivial), "valid": bool(valid)})
    return {"planner": getattr(planner, "name", "?"), "targets": len(targets),
            "success_rate": float(np.mean([r["status"] == "ok" for r in rows])),
            "stage_shares": stage_shares([r["stage"] for r in rows]),
            "valid_rate": float(np.mean([r["valid"] for r in rows])),
            "success_rate_non_line_of_sight": nontrivial_ok / max(1, nontrivial), "non_line_of_sight_targets": nontrivial,
            "mean_length_ratio": float(np.mean(ratios)) if ratios else None,
            "median_plan_ms": float(np.median(times)), "results": rows}


def stage_shares(stages: list[str]) -> dict[str, float]:
    """The share of plans each stage produced ("no_path": none did), in the order of STAGES."""
    from services.global_planner.core import STAGES

    n = max(1, len(stages))
    keys = [k for k in (*STAGES, "no_path") if k in stages] + sorted(set(stages) - {*STAGES, "no_path"})
    return {k: round(stages.count(k) / n, 4) for k in keys}


def run_planners(algo: str, policy) -> dict[str, Any]:
    """The two ways a learned policy (or descent) is evaluated: ``""`` the planner as run (the
    registry's post-processing, fallback on, so the stages show where the path came from) and
    ``":policy_alone"`` (core.policy_alone: the policy's own points; for sac this is sac-policy)."""
    from services.global_planner.core import PlannerConfig, PolicyPlanner, policy_alone

    return {"": PolicyPlanner(policy, PlannerConfig(), algo),
            ":policy_alone": PolicyPlanner(policy, policy_alone(PlannerConfig()), algo)}


def evaluate_run(run: str | Path, worlds: tuple[str, ...] = EVAL_WORLDS, targets: int = 500,
                 weights: str | Path | None = None, only_missing: bool = False) -> dict[str, Any]:
    """Evaluate a run's weights (with the current planner code, identically for every algorithm)
    on ``worlds``, as run and alone, and write its eval.json; returns {key: summary} where key is
    "<world>" or "<world>:policy_alone". ``only_missing``: keep the evaluations eval.json already
    has for these worlds and target count."""
    from services.global_planner.policies import load_policy

    run = Path(run)
    rec = read_run(run)
    algo = rec["algo"]
    old = (rec["eval"] or {}).get("evals", {}) if only_missing else {}
    policy = load_policy(algo, weights or run / f"{algo}.safetensors")
    evals = dict(old)
    for w in worlds:
        g_w, s_w = world_grid(w)
        for suffix, planner in run_planners(algo, policy).items():
            key = w + suffix
            if key in old and old[key].get("targets") == targets and "stage_shares" in old[key]:
                continue
            evals[key] = evaluate(planner, g_w, s_w, targets, seed=12345, world=w)
    _, start = world_grid(rec["world"])
    (run / "eval.json").write_text(json.dumps({"algo": algo, "start": list(start), "evals": evals}))
    return {k: {kk: vv for kk, vv in v.items() if kk != "results"} for k, v in evals.items()}


def reevaluate(run: str | Path, worlds: tuple[str, ...] = ("map8x4",), targets: int = 500,
               weights: str | Path | None = None) -> dict[str, Any]:
    """:func:`evaluate_run` (kept under its old name for the model card's older commands)."""
    return evaluate_run(run, worlds, targets, weights)


def evaluate_baseline(name: str, worlds: tuple[str, ...] = EVAL_WORLDS, targets: int = 500) -> dict[str, Any]:
    """A planner without weights (descent, astar) on the same targets: {"algo", "evals"} as in a
    run's eval.json (descent also alone, its greedy rollout without post-processing)."""
    from services.global_planner.core import PlannerConfig, make_planner

    evals = {}
    for w in worlds:
        g_w, s_w = world_grid(w)
        if name == "descent":
            from services.global_planner.policies import DescentPolicy

            planners = run_planners("descent", DescentPolicy())
        else:
            planners = {"": make_planner(name, None, PlannerConfig())}
        for suffix, planner in planners.items():
            evals[w + suffix] = evaluate(planner, g_w, s_w, targets, seed=12345, world=w)
    return {"algo": name, "evals": evals}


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
    env_cfg = env_config_for(algo)
    grid, start = world_grid(cfg.world)
    pmap = PlanningMap(CostMap(grid, PlannerConfig().robot_radius, PlannerConfig().margin), env_cfg)
    env = VecPlanEnv(pmap, cfg.n_envs, start, seed=cfg.seed)
    agent = make_agent(algo, env_cfg.obs_dim, cfg)
    act_dim = 1 if algo == "dqn" else 2
    extra_meta = {"planner": algo} if algo != base_algo(algo) else {}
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
                         "wall_s": round(wall, 1), "selected_step": best[1]}, **extra_meta}
    if base_algo(algo) == "sac":
        agent.save(weights, actor_only=True, extra=extra)
    else:
        agent.save(weights, extra=extra)
    summary: dict[str, Any] = {"algo": algo, "world": cfg.world, "steps": cfg.steps, "seed": cfg.seed,
                               "wall_s": round(wall, 1), "weights": str(weights), "selected_step": best[1]}
    log.close()
    # the planner as run and the policy alone, from the saved file (what `agv planner` would load)
    evals = evaluate_run(out, (cfg.world, *cfg.eval_worlds), cfg.eval_targets)
    log = (out / "log.jsonl").open("a")
    for key, rec in evals.items():
        w, _, mode = key.partition(":")
        emit({"type": "eval", "world": w, "mode": mode or "planner", "step": done_steps, **rec})
        summary[key] = rec
    log.close()
    summary["figures"] = [str(p) for p in plot_runs([out], out)]  # this run alone; agv plan-figures compares runs
    _print_table(summary, [cfg.world, *cfg.eval_worlds])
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

    t = Table(title=f"global planner {summary['algo']}: own path (no A* fallback) and stage shares")
    for col in ("world", "mode", "targets", "success", "success (not in LOS)", "length / A*", "stages",
                "median plan ms"):
        t.add_column(col)
    for w in worlds:
        for suffix, mode in (("", "as run"), (":policy_alone", "policy alone")):
            s = summary.get(w + suffix)
            if s is None:
                continue
            ratio = s["mean_length_ratio"]
            t.add_row(w, mode, str(s["targets"]), f"{s['success_rate']:.3f}", f"{s['success_rate_non_line_of_sight']:.3f}",
                      f"{ratio:.3f}" if ratio else "-", " ".join(f"{k} {v:.2f}" for k, v in s["stage_shares"].items()),
                      f"{s['median_plan_ms']:.2f}")
    Console(stderr=True).print(t)


# ---------------------------------------------------------------------------- figures
def read_run(run: Path) -> dict[str, Any]:
    recs = [json.loads(x) for x in (run / "log.jsonl").read_text().splitlines() if x.strip()]
    cfg = next((r for r in recs if r["type"] == "config"), {})
    ev = json.loads((run / "eval.json").read_text()) if (run / "eval.json").exists() else None
    return {"algo": cfg.get("algo", run.name), "world": cfg.get("world", "map8x4"),
            "progress": [r for r in recs if r["type"] == "progress"], "eval": ev}


def _ok_share(res: list[dict[str, Any]]) -> float:
    return sum(r["status"] == "ok" for r in res) / max(1, len(res))


def figure7_summary(groups: dict[str, list[dict[str, Any]]]) -> dict[str, dict[str, Any]]:
    """Per algorithm and evaluation key ("<world>" as run, "<world>:policy_alone"): each seed's
    success (the planner's own path, no fallback), their mean, min and max (one seed of RL is an
    anecdote, so the order is read from the mean and the range, never a chosen seed)."""
    out: dict[str, dict[str, Any]] = {}
    for algo, runs in groups.items():
        rows: dict[str, Any] = {}
        for d in runs:
            if not d["eval"]:
                continue
            for key, ev in d["eval"]["evals"].items():
                res = ev["results"]
                rows.setdefault(key, {"per_seed": [], "targets": 0})
                rows[key]["per_seed"].append(round(_ok_share(res), 4))
                rows[key]["targets"] += len(res)
        for r in rows.values():
            r["mean"] = round(float(np.mean(r["per_seed"])), 4)
            r["min"], r["max"] = min(r["per_seed"]), max(r["per_seed"])
        out[algo] = rows
    return out


def row_name(algo: str, suffix: str) -> str:
    """The table's name for an evaluation: the registry's name where there is one (sac alone is
    sac-policy), else "<algo> (policy alone)"."""
    if not suffix:
        return algo
    return "sac-policy" if algo == "sac" else f"{algo} (policy alone)" if algo != "descent" else "descent (rollout alone)"


# the table's row order: the registry's names first, then the policy-alone rows of the baselines
ROW_ORDER = ("sac", "sac-policy", "descent", "descent (rollout alone)", "sac-paper", "sac-paper (policy alone)",
             "astar", "ddpg", "ddpg (policy alone)", "dqn", "dqn (policy alone)")


def planner_table(groups: dict[str, list[dict[str, Any]]], worlds: tuple[str, ...]) -> list[dict[str, Any]]:
    """One row per (planner name, world): over the seeds (runs of one algorithm; one "seed" for the
    network-free planners) the success mean / min / max, the non-line-of-sight success, the mean
    length / A*, the valid-path rate and the mean stage shares."""
    rows = []
    for algo, runs in groups.items():
        for suffix in ("", ":policy_alone"):
            for w in worlds:
                evs = [d["eval"]["evals"][w + suffix] for d in runs if d["eval"] and w + suffix in d["eval"]["evals"]]
                if not evs:
                    continue
                succ = [_ok_share(e["results"]) for e in evs]
                stages = [stage_shares([r.get("stage", "") for r in e["results"]]) for e in evs]
                keys = list(dict.fromkeys(k for st in stages for k in st))
                ratios = [e["mean_length_ratio"] for e in evs if e.get("mean_length_ratio")]
                rows.append({"planner": row_name(algo, suffix), "world": w, "seeds": len(evs),
                             "targets": evs[0]["targets"], "success_mean": round(float(np.mean(succ)), 4),
                             "success_min": round(min(succ), 4), "success_max": round(max(succ), 4),
                             "success_per_seed": [round(x, 4) for x in succ],
                             "success_non_los_mean": round(float(np.mean(
                                 [e["success_rate_non_line_of_sight"] for e in evs])), 4),
                             "valid_rate_mean": round(float(np.mean([e.get("valid_rate", float("nan")) for e in evs])), 4),
                             "length_ratio_mean": round(float(np.mean(ratios)), 4) if ratios else None,
                             "stage_shares_mean": {k: round(float(np.mean([st.get(k, 0.0) for st in stages])), 4)
                                                   for k in keys},
                             "median_plan_ms": round(float(np.median([e["median_plan_ms"] for e in evs])), 2)})
    order = {n: i for i, n in enumerate(ROW_ORDER)}
    return sorted(rows, key=lambda r: (worlds.index(r["world"]), order.get(r["planner"], len(order)), r["planner"]))


def table_markdown(rows: list[dict[str, Any]], trained_on: str = "map8x4") -> str:
    """The planner table as markdown: one table per world."""
    cols = ("skip", "policy", "retry", "fallback", "no_path")  # the order a plan tries them
    out = []
    for w in dict.fromkeys(r["world"] for r in rows):
        seen = "trained on" if w == trained_on else "unseen"
        mine = [x for x in rows if x["world"] == w]
        out += [f"### {w} ({seen}; {mine[0]['targets']} targets from the start)", "",
                "| planner | seeds | own path: mean [min-max] | not in LOS | length / A* | "
                + " | ".join(cols) + " | median ms |",
                "|---|---|---|---|---|" + "---|" * len(cols) + "---|"]
        for r in mine:
            st = r["stage_shares_mean"]
            rng = f" [{r['success_min']:.3f}-{r['success_max']:.3f}]" if r["seeds"] > 1 else ""
            ratio = f"{r['length_ratio_mean']:.3f}" if r["length_ratio_mean"] else "-"
            cells = " | ".join(f"{st.get(k, 0.0):.3f}" for k in cols)
            if r["planner"] == "astar":  # its own stage, "astar", is the whole of its "own path"
                cells = " | ".join("-" for _ in cols[:-1]) + f" | {st.get('no_path', 0.0):.3f}"
            out.append(f"| {r['planner']} | {r['seeds']} | {r['success_mean']:.3f}{rng} | {r['success_non_los_mean']:.3f} "
                       f"| {ratio} | {cells} | {r['median_plan_ms']:.1f} |")
        out.append("")
    return "\n".join(out)


def _band(ax, runs: list[dict[str, Any]], key: str, label: str) -> None:
    """Mean over the runs (seeds) of one algorithm, with the min-max band when there are several."""
    pooled(ax, [[(p["step"], p[key]) for p in d["progress"] if key in p] for d in runs], label)


def plot_runs(runs: list[Path], out: Path, baselines: list[dict[str, Any]] | None = None,
              worlds: tuple[str, ...] | None = None) -> list[Path]:
    """Figure 8 (reward and loss per algorithm over training) and Figure 7 (reached / failed
    targets on the training map per algorithm, the policy alone and as run) from run folders;
    several runs of one algorithm are taken as seeds (curves: mean and min-max band; targets:
    pooled). ``baselines`` (:func:`evaluate_baseline`) join Figure 7 and the table. Also writes
    ``figure7_summary.json`` and ``planner_table.{json,md}``. Returns the paths written."""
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
    world = next((g[0]["world"] for g in with_eval.values()), "map8x4")
    for b in baselines or []:
        with_eval.setdefault(b["algo"], []).append({"algo": b["algo"], "world": world, "progress": [], "eval": b})
    if with_eval:
        summary = figure7_summary(with_eval)
        (out / "figure7_summary.json").write_text(json.dumps(summary, indent=1))
        paths.append(_figure7({a: g for a, g in with_eval.items() if a != "astar"}, summary, out, plt))
        keys = [k for g in with_eval.values() for d in g for k in d["eval"]["evals"]]
        worlds = worlds or tuple(dict.fromkeys(k.partition(":")[0] for k in keys))
        rows = planner_table(with_eval, worlds)
        (out / "planner_table.json").write_text(json.dumps(rows, indent=1))
        (out / "planner_table.md").write_text(table_markdown(rows, world))
        paths += [out / "planner_table.json", out / "planner_table.md"]
    return paths


STAGE_COLOURS = {"skip": "tab:blue", "policy": "tab:green", "retry": "tab:orange", "fallback": "tab:red",
                 "no_path": "black"}


def _figure7(groups: dict[str, list[dict[str, Any]]], summary: dict[str, dict[str, Any]], out: Path, plt) -> Path:
    # row 1 (the paper's Figure 7): the policy alone (core.policy_alone: one deterministic rollout,
    # no skip, retries, shortcut or fallback); row 2: the planner as run, each target coloured by the
    # stage that produced its path
    runs = [d for g in groups.values() for d in g]
    rows = ([(":policy_alone", "policy alone")] if all(f"{d['world']}:policy_alone" in d["eval"]["evals"] for d in runs)
            else []) + [("", "as run")]
    fig, axes = plt.subplots(len(rows), len(groups), figsize=(5.5 * len(groups), 3.6 * len(rows)), squeeze=False)
    for i, (suffix, label) in enumerate(rows):
        for ax, (algo, g) in zip(axes[i], groups.items(), strict=True):
            world = g[0]["world"]
            grid, start = world_grid(world)
            xmin, ymin, xmax, ymax = grid.bounds
            ax.imshow(grid.data == 100, origin="lower", extent=(xmin, xmax, ymin, ymax), cmap="Greys")
            res = [r for d in g for r in d["eval"]["evals"][world + suffix]["results"]]
            if suffix:
                ok = np.array([r["goal"] for r in res if r["status"] == "ok"]).reshape(-1, 2)
                bad = np.array([r["goal"] for r in res if r["status"] != "ok"]).reshape(-1, 2)
                ax.scatter(ok[:, 0], ok[:, 1], s=6, c="tab:green", label=f"reached ({len(ok)})")
                ax.scatter(bad[:, 0], bad[:, 1], s=10, c="tab:red", marker="x", label=f"failed ({len(bad)})")
            else:
                for st, colour in STAGE_COLOURS.items():
                    pts = np.array([r["goal"] for r in res if r.get("stage", r["status"]) == st]).reshape(-1, 2)
                    if len(pts):
                        ax.scatter(pts[:, 0], pts[:, 1], s=6 if st != "fallback" else 10, c=colour,
                                   marker="x" if st in ("fallback", "no_path") else "o", label=f"{st} ({len(pts)})")
            ax.plot(*start, "b*", ms=12)
            row = summary[algo][world + suffix]
            seeds = "" if len(g) == 1 else (f"\n{len(g)} seeds: mean {row['mean']:.1%}, range "
                                            f"{row['min']:.1%}-{row['max']:.1%}")
            name = row_name(algo, suffix) if suffix else f"{algo} ({label})"
            ax.set(title=f"{name}: own path {row['mean']:.1%} of {len(res)}{seeds}")
            ax.legend(loc="upper right", fontsize=7)
    fig.tight_layout()
    f7 = out / "figure7_targets.png"
    fig.savefig(f7, dpi=120)
    plt.close(fig)
    return f7


def weights_run(path: Path, out: Path) -> Path:
    """A run folder for a weights file without one (the shipped files: their training logs are not
    kept): ``out/weights_<stem>`` with a copy of the file and a log holding only the config its
    metadata records, so it is evaluated like a run (no Figure 8 curve). A folder is returned as is."""
    if path.is_dir():
        return path
    import shutil

    from common.rl.io import read_metadata

    try:
        meta = read_metadata(path)
    except Exception as e:  # not a safetensors file (the reader's own error types)
        raise ValueError(f"{path}: not a weights file ({e})") from None
    algo = meta.get("planner") or meta.get("algo")
    if algo not in ALGOS:
        raise ValueError(f"{path}: holds {algo!r} weights, not a learned planner's ({', '.join(ALGOS)})")
    trained = meta.get("trained") or {}
    d = out / f"weights_{path.stem}"
    d.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(path, d / f"{algo}.safetensors")
    rec = {"type": "config", "algo": algo, "world": trained.get("world", "map8x4"), "seed": trained.get("seed"),
           "weights": str(path)}
    (d / "log.jsonl").write_text(json.dumps(rec) + "\n")
    return d


def plan_figures(runs: list[Path], out: Path, baselines: tuple[str, ...] = ("descent", "astar"),
                 worlds: tuple[str, ...] = EVAL_WORLDS, targets: int = 500, reevaluate: bool = False) -> list[Path]:
    """What `agv plan-figures` does: evaluate what is missing (each run's weights on ``worlds``, as
    run and alone; the network-free ``baselines`` on the same targets, kept in ``out``), then
    :func:`plot_runs`."""
    out.mkdir(parents=True, exist_ok=True)
    runs = [weights_run(Path(r), out) for r in runs]
    for r in runs:
        rec = read_run(Path(r))
        have = (rec["eval"] or {}).get("evals", {})
        need = [w + sfx for w in worlds for sfx in ("", ":policy_alone")]
        if reevaluate or any(k not in have or have[k].get("targets") != targets or "stage_shares" not in have[k]
                             for k in need):
            evaluate_run(r, worlds, targets, only_missing=not reevaluate)
    base = []
    for name in baselines:
        f = out / f"baseline_{name}.json"
        cached = json.loads(f.read_text()) if f.is_file() and not reevaluate else None
        if cached is None or cached.get("targets") != targets or any(w not in cached["evals"] for w in worlds):
            cached = {**evaluate_baseline(name, worlds, targets), "targets": targets}
            f.write_text(json.dumps(cached))
        base.append(cached)
    return plot_runs(runs, out, base, worlds)


if __name__ == "__main__":  # python -m services.trainer.global_train RUN_DIR... OUT_DIR
    if len(sys.argv) < 3:
        print("usage: python -m services.trainer.global_train RUN_DIR... OUT_DIR", file=sys.stderr)
        raise SystemExit(2)
    for p in plot_runs([Path(a) for a in sys.argv[1:-1]], Path(sys.argv[-1])):
        print(p)
