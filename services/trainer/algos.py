"""The local controller's training algorithms by name: each gives an update rule and a policy.

``LOCAL_ALGOS[name](obs_dim, act_low, act_high, seed, total_steps)`` -> :class:`AlgoParts`. The
learner keeps the update rule, the actor keeps the policy; in one process they are two objects that
only exchange ``PolicyWeights``, exactly as over zenoh.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from common.rl.ddpg import DDPG, DDPGConfig
from common.rl.dqn import DQN, DQNConfig
from common.rl.io import save_weights
from services.local_controller.learned import DQN_GRID
from services.local_controller.oddpg import ODDPG, ODDPGConfig, ODDPGController
from services.trainer.policies import DDPGPolicy, DQNPolicy, ODDPGPolicy


@dataclass
class AlgoParts:
    rule: Any                 # UpdateRule: update(batch) -> losses, to_bytes()
    policy: Any               # actor.Policy
    act_dim: int              # width of the stored action
    save: Callable[[Path, dict[str, Any]], None]  # shipped-weights writer
    config: dict[str, Any]


def _oddpg(obs_dim: int, low, high, seed: int, total_steps: int, **kw: Any) -> AlgoParts:
    ddpg_cfg = DDPGConfig(bc_weight=kw.get("bc_weight", 0.0), seed=seed, batch_size=kw.get("batch_size", 256),
                          hidden=tuple(kw.get("hidden", (256, 256))), twin_critic=kw.get("twin_critic", False),
                          n_step=kw.get("n_step", 1), noise=kw.get("noise", "gaussian"),
                          noise_std=kw.get("noise_std", 0.2))
    decay = kw.get("floor_decay_steps") or max(1, int(total_steps * kw.get("floor_decay_frac", 0.3)))
    cfg = ODDPGConfig(ddpg=ddpg_cfg, floor_start=kw.get("floor_start", 1.0), floor_decay_steps=decay,
                      floor_end=kw.get("floor_end", 0.0), q_margin=kw.get("q_margin", 0.0))
    rule = ODDPG(obs_dim, 2, low, high, cfg)
    actor_side = DDPG(obs_dim, 2, low, high, ddpg_cfg)
    actor_side.load_state_tensors(rule.ddpg.state_tensors())
    policy = ODDPGPolicy(ODDPGController(actor_side, cfg, seed=seed + 1))
    return AlgoParts(rule, policy, 2, lambda p, extra: rule.save(p, extra), dataclasses.asdict(cfg))


def _ddpg(obs_dim: int, low, high, seed: int, total_steps: int, **kw: Any) -> AlgoParts:
    cfg = DDPGConfig(seed=seed, batch_size=kw.get("batch_size", 256), hidden=tuple(kw.get("hidden", (256, 256))),
                     twin_critic=kw.get("twin_critic", False), n_step=kw.get("n_step", 1),
                     noise=kw.get("noise", "gaussian"), noise_std=kw.get("noise_std", 0.2))
    rule = DDPG(obs_dim, 2, low, high, cfg)
    actor_side = DDPG(obs_dim, 2, low, high, cfg)
    actor_side.load_state_tensors(rule.state_tensors())
    policy = DDPGPolicy(actor_side, start_steps=kw.get("start_steps", 1000))
    return AlgoParts(rule, policy, 2, lambda p, extra: rule.save(p, extra=extra), dataclasses.asdict(cfg))


def _dqn(obs_dim: int, low, high, seed: int, total_steps: int, **kw: Any) -> AlgoParts:
    cfg = DQNConfig(seed=seed, batch_size=kw.get("batch_size", 256), hidden=tuple(kw.get("hidden", (256, 256))),
                    eps_decay_steps=max(1, int(total_steps * kw.get("eps_decay_frac", 0.3))))
    grid = DQN_GRID
    rule = DQN(obs_dim, len(grid), cfg)
    actor_side = DQN(obs_dim, len(grid), cfg)
    actor_side.load_state_tensors(rule.state_tensors())
    policy = DQNPolicy(actor_side, grid)

    def save(p: Path, extra: dict[str, Any]) -> None:
        save_weights(p, rule.state_tensors(False), "dqn", cfg,
                     {**rule.meta(), "grid": np.asarray(grid).tolist(), **extra})

    return AlgoParts(rule, policy, 1, save, dataclasses.asdict(cfg))


LOCAL_ALGOS: dict[str, Callable[..., AlgoParts]] = {"oddpg": _oddpg, "ddpg": _ddpg, "dqn": _dqn}

# which saved algorithms a run of each algorithm may start from (same networks)
INIT_FROM = {"oddpg": ("oddpg", "ddpg"), "ddpg": ("ddpg", "oddpg"), "dqn": ("dqn",)}


def read_init(path: Path, algo: str) -> dict[str, Any]:
    """The tensors of a weights file that may start an ``algo`` run (read before any env starts).

    Raises ValueError (one line) when the file is missing, unreadable or of an incompatible algorithm.
    """
    from common.rl.io import load_weights

    tensors, meta = load_weights(path)
    if meta.get("algo") not in INIT_FROM[algo]:
        raise ValueError(f"{path}: {meta.get('algo')!r} weights cannot start an {algo} run")
    return tensors


def load_init(parts: AlgoParts, tensors: dict[str, Any], path: Path) -> None:
    """Start the run's networks (and their targets) from ``tensors``; ValueError (one line) when their
    shapes differ (``--hidden`` must match the file's)."""
    try:
        parts.rule.load_state_tensors(tensors)
    except (RuntimeError, KeyError) as e:
        first = str(e).strip().splitlines()[0]
        raise ValueError(f"{path}: networks do not match this run's (--hidden?): {first}") from None


def init_from(parts: AlgoParts, algo: str, path: Path) -> None:
    """Fine-tuning: ``parts`` start from the weights in ``path`` (see read_init and load_init)."""
    load_init(parts, read_init(path, algo), path)
