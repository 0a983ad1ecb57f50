"""Exploration-point policies behind one small interface: the learned SAC, DDPG and DQN, and the
network-free :class:`DescentPolicy` (greedy on the distance-field features, the baseline that says
how much of the planning the field itself does).

A policy maps planning-env observations [N, obs_dim] to normalised displacements [N, 2] in
[-1, 1] (the env scales them by max_step). Weights are safetensors whose metadata carries the
planning env's config, so the run-time features are exactly the ones the policy was trained on.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from services.global_planner.env import PlanEnvConfig, directions

WEIGHTS_DIR = Path(__file__).parent / "weights"
DQN_DIRECTIONS = 8


def dqn_actions(n: int = DQN_DIRECTIONS) -> np.ndarray:
    """The DQN planner's discrete actions: full steps along n compass directions, normalised."""
    ang = 2.0 * np.pi * np.arange(n) / n
    return np.stack([np.cos(ang), np.sin(ang)], axis=1).astype(np.float32)


class PlanPolicy(Protocol):
    algo: str
    env_cfg: PlanEnvConfig

    def act(self, obs: np.ndarray, deterministic: bool = True) -> np.ndarray: ...


def numpy_layers(module: Any) -> list[tuple[str, Any]]:
    """A torch Sequential of Linear / ReLU / Tanh as numpy steps: planning one query at a time,
    numpy's matmuls cost microseconds where torch's per-call overhead costs a tenth of a ms."""
    from torch import nn

    steps: list[tuple[str, Any]] = []
    for m in module.modules():
        if isinstance(m, nn.Linear):
            steps.append(("linear", (m.weight.detach().numpy().T.astype(np.float64), m.bias.detach().numpy().astype(np.float64))))
        elif isinstance(m, nn.ReLU):
            steps.append(("relu", None))
        elif isinstance(m, nn.Tanh):
            steps.append(("tanh", None))
    return steps


def run_layers(steps: list[tuple[str, Any]], x: np.ndarray) -> np.ndarray:
    for kind, p in steps:
        if kind == "linear":
            x = x @ p[0] + p[1]
        elif kind == "relu":
            x = np.maximum(x, 0.0)
        else:
            x = np.tanh(x)
    return x


def env_config_from_meta(meta: dict[str, Any]) -> PlanEnvConfig:
    raw = meta.get("env") or {}
    names = {f.name for f in dataclasses.fields(PlanEnvConfig)}
    return PlanEnvConfig(**{k: v for k, v in raw.items() if k in names})


class SacPolicy:
    """SAC's actor at run time: tanh(mu) when deterministic, else tanh(mu + sigma * noise).

    ``frozen=True`` (planning) evaluates a numpy copy of the actor; training keeps using torch so
    it sees every update.
    """

    algo = "sac"

    def __init__(self, agent: Any, env_cfg: PlanEnvConfig, frozen: bool = False, seed: int = 0) -> None:
        self.agent, self.env_cfg = agent, env_cfg
        self.rng = np.random.default_rng(seed)
        self._np = None
        if frozen:
            a = agent.actor
            self._np = (numpy_layers(a.trunk), numpy_layers(a.mu), numpy_layers(a.log_std))

    def act(self, obs: np.ndarray, deterministic: bool = True) -> np.ndarray:
        if self._np is None:
            return self.agent.act(obs, deterministic=deterministic)
        from common.rl.sac import LOG_STD_MAX, LOG_STD_MIN

        trunk, mu_l, ls_l = self._np
        h = run_layers(trunk, np.asarray(obs, np.float64))
        mu = run_layers(mu_l, h)
        if deterministic:
            return np.tanh(mu).astype(np.float32)
        std = np.exp(np.clip(run_layers(ls_l, h), LOG_STD_MIN, LOG_STD_MAX))
        return np.tanh(mu + std * self.rng.standard_normal(mu.shape)).astype(np.float32)


class DdpgPolicy:
    algo = "ddpg"

    def __init__(self, agent: Any, env_cfg: PlanEnvConfig, frozen: bool = False, seed: int = 0) -> None:
        self.agent, self.env_cfg = agent, env_cfg
        self.rng = np.random.default_rng(seed)
        self._np = numpy_layers(agent.actor.net) if frozen else None

    def act(self, obs: np.ndarray, deterministic: bool = True) -> np.ndarray:
        if self._np is None:
            return self.agent.act(obs, noise=not deterministic)
        a = run_layers(self._np, np.asarray(obs, np.float64))  # the actor ends in tanh: [-1, 1]
        if not deterministic:  # the same Gaussian exploration noise as in training
            a = np.clip(a + self.rng.normal(0.0, self.agent.cfg.noise_std, a.shape), -1.0, 1.0)
        return a.astype(np.float32)


class DqnPolicy:
    algo = "dqn"

    def __init__(self, agent: Any, env_cfg: PlanEnvConfig, explore_eps: float = 0.2, frozen: bool = False) -> None:
        self.agent, self.env_cfg = agent, env_cfg
        self.table = dqn_actions(agent.n_actions)
        self.eps = explore_eps
        self.rng = np.random.default_rng(0)
        self._np = numpy_layers(agent.qnet) if frozen else None

    def act(self, obs: np.ndarray, deterministic: bool = True) -> np.ndarray:
        q = self.agent.q_values(obs) if self._np is None else run_layers(self._np, np.asarray(obs, np.float64))
        idx = q.argmax(-1)
        if not deterministic:
            flip = self.rng.random(idx.shape) < self.eps
            idx = np.where(flip, self.rng.integers(0, len(self.table), idx.shape), idx)
        return self.table[idx]


@dataclass(frozen=True)
class DescentConfig:
    temperature: float = 0.1     # sampled rollouts (the retries): softmax over progress / temperature
    tie_break: float = 1e-3      # equal progress (the features clip at 1): the direction nearest the target's
    seed: int = 0


class DescentPolicy:
    """No network: a full ``max_step`` step along the one of the ``n_rays`` directions whose probe
    makes the most progress down the shortest-path distance, read from the observation's own
    progress features (PlanningMap.observe), so it sees exactly what the SAC policy sees of the
    field. Descending the cost-to-go is a shortest-path planner in itself; this is the baseline
    that measures what the network adds to it."""

    algo = "descent"

    def __init__(self, env_cfg: PlanEnvConfig = PlanEnvConfig(), cfg: DescentConfig = DescentConfig()) -> None:
        if env_cfg.state != "field":
            raise ValueError("descent needs the distance-field state (PlanEnvConfig.state='field')")
        self.env_cfg, self.cfg = env_cfg, cfg
        self.dirs = directions(env_cfg.n_rays).astype(np.float32)
        self.rng = np.random.default_rng(cfg.seed)

    def act(self, obs: np.ndarray, deterministic: bool = True) -> np.ndarray:
        k = self.env_cfg.n_rays
        prog = np.asarray(obs, np.float64)[:, 4 + k:4 + 2 * k]
        rel = np.asarray(obs, np.float64)[:, 0:2]
        toward = (rel @ self.dirs.T.astype(np.float64)) / np.maximum(np.linalg.norm(rel, axis=1, keepdims=True), 1e-9)
        score = prog + self.cfg.tie_break * toward
        if deterministic:
            i = score.argmax(axis=1)
        else:
            z = (score - score.max(axis=1, keepdims=True)) / self.cfg.temperature
            pr = np.exp(z)
            pr /= pr.sum(axis=1, keepdims=True)
            u = self.rng.random((len(pr), 1))
            i = np.minimum((pr.cumsum(axis=1) < u).sum(axis=1), k - 1)
        return self.dirs[i]


# the weights file each learned planner name loads, and the state its weights must have been
# trained with: "sac" and "sac-policy" share sac.safetensors; "sac-paper" has its own
WEIGHT_FILES = {"sac": "sac", "sac-paper": "sac_paper", "ddpg": "ddpg", "dqn": "dqn"}
STATE_OF = {"sac": "field", "sac-paper": "paper", "ddpg": "field", "dqn": "field"}


def default_weights(algo: str) -> Path:
    return WEIGHTS_DIR / f"{WEIGHT_FILES.get(algo, algo)}.safetensors"


def base_algo(algo: str) -> str:
    """The RL algorithm behind a learned planner's weights ("sac-paper" is SAC)."""
    return "sac" if algo == "sac-paper" else algo


def load_policy(algo: str, weights: str | Path | None = None) -> PlanPolicy:
    """Load a trained policy ("sac", "sac-paper", "ddpg", "dqn"); raises ValueError (one line,
    naming the file) if it cannot, or if the file was trained with the other state."""
    from common.rl.io import load_weights

    path = Path(weights) if weights else default_weights(algo)
    tensors, meta = load_weights(path)
    found, base = meta.get("algo"), base_algo(algo)
    if found != base:
        raise ValueError(f"{path}: holds {found!r} weights, not {base!r}")
    env_cfg = env_config_from_meta(meta)
    want = STATE_OF.get(algo, "field")
    if env_cfg.state != want:
        other = "sac-paper" if env_cfg.state == "paper" else "sac"
        raise ValueError(f"{path}: trained with the {env_cfg.state!r} state, which is planner {other!r}, not {algo!r}")
    policy = _build(base, tensors, meta, env_cfg, path)
    policy.costmap = meta.get("costmap")  # the inflation it was trained with (None: not recorded)
    return policy


def _build(algo: str, tensors: dict, meta: dict[str, Any], env_cfg: PlanEnvConfig, path: Path) -> PlanPolicy:
    try:
        if algo == "sac":
            from common.rl.sac import SAC

            return SacPolicy(SAC.from_tensors(tensors, meta), env_cfg, frozen=True)
        if algo == "ddpg":
            from common.rl.ddpg import DDPG

            return DdpgPolicy(DDPG.from_tensors(tensors, meta), env_cfg, frozen=True)
        if algo == "dqn":
            from common.rl.dqn import DQN

            return DqnPolicy(DQN.from_tensors(tensors, meta), env_cfg, frozen=True)
    except (KeyError, RuntimeError, TypeError) as e:
        raise ValueError(f"{path}: not usable {algo} weights ({e})") from None
    raise ValueError(f"unknown learned planner {algo!r}")
