"""The local controller's training algorithms by name: each gives an update rule and a policy.

``LOCAL_ALGOS[name](obs_dim, act_low, act_high, seed, total_steps, **options)`` -> :class:`AlgoParts`.
The learner keeps the update rule, the actor keeps the policy; in one process they are two objects that
only exchange ``PolicyWeights``, exactly as over zenoh.

``options`` name fields of the algorithm's config dataclasses (``DDPGConfig``; for oddpg also
``ODDPGConfig``'s own; ``DQNConfig``) plus ``start_steps`` (ddpg's uniform-random start). The configs are
built from exactly what is given: an option left out is the config's own default (Table 1's values
among them), so no default is written here. An unknown option is a TypeError (a typo never falls back
silently). `agv train local` passes the recipe (``services.trainer.recipe``); the distributed trainer
and actors pass what their commands say.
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

# a schedule not given (ODDPG's PID floor decay, DQN's epsilon decay) spans this fraction of the run's
# total_steps: the distributed commands' --total-steps sizes them so (services/trainer/dist_cli.py)
SCHEDULE_FRAC = 0.3


@dataclass
class AlgoParts:
    rule: Any                 # UpdateRule: update(batch) -> losses, to_bytes()
    policy: Any               # actor.Policy
    act_dim: int              # width of the stored action
    save: Callable[[Path, dict[str, Any]], None]  # shipped-weights writer
    config: dict[str, Any]
    n_step: int = 1           # the returns the rule bootstraps for: the actor must emit the same


def _fields(cls: type, exclude: tuple[str, ...] = ()) -> set[str]:
    return {f.name for f in dataclasses.fields(cls)} - set(exclude)


def _build(cls: type, kw: dict[str, Any], names: set[str], **fixed: Any) -> Any:
    """``cls`` from the options in ``kw`` that are its fields (lists -> tuples), over its defaults."""
    given = {k: tuple(v) if isinstance(v, list) else v for k, v in kw.items() if k in names}
    return cls(**{**given, **fixed})


def _check(algo: str, kw: dict[str, Any], known: set[str]) -> None:
    unknown = sorted(set(kw) - known)
    if unknown:
        raise TypeError(f"{algo}: unknown option(s) {', '.join(unknown)} (known: {', '.join(sorted(known))})")


_DDPG_OPTS = _fields(DDPGConfig, exclude=("seed",))
_ODDPG_OPTS = _fields(ODDPGConfig, exclude=("ddpg", "pid"))
_DQN_OPTS = _fields(DQNConfig, exclude=("seed",))


def _oddpg(obs_dim: int, low, high, seed: int, total_steps: int, **kw: Any) -> AlgoParts:
    _check("oddpg", kw, _DDPG_OPTS | _ODDPG_OPTS)
    ddpg_cfg = _build(DDPGConfig, kw, _DDPG_OPTS, seed=seed)
    if "floor_decay_steps" not in kw:
        kw = {**kw, "floor_decay_steps": max(1, int(total_steps * SCHEDULE_FRAC))}
    cfg = _build(ODDPGConfig, kw, _ODDPG_OPTS, ddpg=ddpg_cfg)
    rule = ODDPG(obs_dim, 2, low, high, cfg)
    actor_side = DDPG(obs_dim, 2, low, high, ddpg_cfg)
    actor_side.load_state_tensors(rule.ddpg.state_tensors())
    policy = ODDPGPolicy(ODDPGController(actor_side, cfg, seed=seed + 1))
    return AlgoParts(rule, policy, 2, lambda p, extra: rule.save(p, extra), dataclasses.asdict(cfg),
                     ddpg_cfg.n_step)


def _ddpg(obs_dim: int, low, high, seed: int, total_steps: int, **kw: Any) -> AlgoParts:
    _check("ddpg", kw, _DDPG_OPTS | {"start_steps"})
    cfg = _build(DDPGConfig, kw, _DDPG_OPTS, seed=seed)
    rule = DDPG(obs_dim, 2, low, high, cfg)
    actor_side = DDPG(obs_dim, 2, low, high, cfg)
    actor_side.load_state_tensors(rule.state_tensors())
    policy = DDPGPolicy(actor_side, **{k: kw[k] for k in ("start_steps",) if k in kw})
    return AlgoParts(rule, policy, 2, lambda p, extra: rule.save(p, extra=extra), dataclasses.asdict(cfg),
                     cfg.n_step)


def _dqn(obs_dim: int, low, high, seed: int, total_steps: int, **kw: Any) -> AlgoParts:
    _check("dqn", kw, _DQN_OPTS)
    if "eps_decay_steps" not in kw:
        kw = {**kw, "eps_decay_steps": max(1, int(total_steps * SCHEDULE_FRAC))}
    cfg = _build(DQNConfig, kw, _DQN_OPTS, seed=seed)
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
