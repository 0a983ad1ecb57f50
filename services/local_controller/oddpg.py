"""ODDPG: DDPG assisted by a PID controller (PAPER.md, "Local obstacle avoidance", Figure 2).

The paper says that the replay holds experience from both the learned policy and a PID controller,
that the PID action is often chosen early in training and that the learned policy later surpasses
it; it does not say how the choice is made. What this module does:

1. Acting (training and run time). For a state s the candidates are the actor's action
   a_pi = mu(s) (+ Gaussian noise while training) and the PID tracker's action a_pid (heading error
   -> w, distance -> v, toward the target in the vehicle frame). The critic picks: the actor's
   action is executed only when Q(s, a_pi) > Q(s, a_pid) + ``q_margin``, else the PID's (a
   Q-filter). So the guide is used where the learned value does not clearly prefer the actor, and
   the actor takes over wherever it has become better. The margin is there because the actor is
   trained to maximise this very critic, so Q(s, a_pi) is biased upward (the overestimation DDPG is
   known for); a small margin keeps noise-level differences from handing control to the actor.
2. A decaying floor on PID use (training only). Early on the critic knows nothing, so its choice
   is noise; with probability p(t) the PID action is executed regardless of Q, p falling linearly
   from ``floor_start`` to ``floor_end`` over ``floor_decay_steps`` environment steps. This fills
   the replay with goal-reaching PID experience first (the sparse r_goal becomes visible to the
   critic at once), then hands control over to the Q-filter.
3. Whatever was executed enters the one replay buffer as an ordinary transition, so the critic
   learns the value of both behaviours and the actor learns off-policy from both.
4. The update is DDPG's (Table 1 hyperparameters). Optionally (``bc_weight > 0``, off by default)
   a behaviour-cloning term ||mu(s) - a_pid(s)||^2 is added on the replayed states where
   Q(s, a_pid) > Q(s, mu(s)) (Nair et al. 2018); a_pid(s) is recomputed from the stored state
   itself (the memoryless P law, :func:`pid_from_obs`), so nothing beyond (s, a, r, s', done)
   needs to be stored or sent. It is off by default because it hurt: our PID drives straight at
   obstacles (61% success alone in open8x8), the critic cannot tell it apart from the actor on
   many states, and the term kept pulling the actor back toward it. With ``bc_weight = 1`` the
   best checkpoint reached 80% and training success fell to ~60-70% once the floor was gone; with
   0, under the same command and seed, it held 94-100% (session 3, the model card). The PID's
   help is the experience it puts in the replay, not imitation.

Plain DDPG (the paper's ablation) is the same code with p(t) = 0, no Q-filter and no BC term.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from common.rl.ddpg import DDPG, DDPGConfig, config_from_meta
from common.rl.io import load_weights, save_weights, weights_to_bytes
from common.rl.networks import pin_one_thread
from common.rl.replay import Batch
from services.local_controller.core import ControlInput, clip_command
from services.local_controller.npmlp import NumpyDDPG
from services.local_controller.pid import PIDConfig, PIDTracker, pid_from_obs


@dataclass(frozen=True)
class ODDPGConfig:
    ddpg: DDPGConfig = field(default_factory=DDPGConfig)  # bc_weight 0: see 4. above
    pid: PIDConfig = field(default_factory=PIDConfig)
    floor_start: float = 1.0       # P(execute PID regardless of Q) at step 0
    floor_end: float = 0.0         # ... after floor_decay_steps
    floor_decay_steps: int = 30000
    q_filter: bool = True          # choose PID vs actor by the critic (training and run time)
    q_margin: float = 0.0          # the actor must beat the PID by this much Q (reward units) to act
    guide_noise: bool = True       # training: exploration noise on executed PID actions too

    def floor(self, step: int) -> float:
        f = min(1.0, step / max(1, self.floor_decay_steps))
        return self.floor_start + f * (self.floor_end - self.floor_start)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> ODDPGConfig:
        dd = dict(d)
        ddpg = config_from_meta(DDPGConfig, {"config": dd.pop("ddpg", {})})
        pid = PIDConfig(**dd.pop("pid", {}))
        names = {f.name for f in dataclasses.fields(cls)}
        return cls(ddpg=ddpg, pid=pid, **{k: v for k, v in dd.items() if k in names})


class ODDPG:
    """The learner-side update rule: DDPG (+ optional Q-filtered behaviour cloning toward the PID)."""

    algo = "oddpg"

    def __init__(self, obs_dim: int, act_dim: int, act_low, act_high, cfg: ODDPGConfig = ODDPGConfig()) -> None:
        self.cfg = cfg
        self.ddpg = DDPG(obs_dim, act_dim, act_low, act_high, cfg.ddpg)

    def guide(self, obs: torch.Tensor) -> torch.Tensor:
        return torch.from_numpy(pid_from_obs(obs.numpy(), self.cfg.pid))

    def update(self, batch: Batch) -> dict[str, float]:
        guide = self.guide(batch.obs) if self.cfg.ddpg.bc_weight > 0 else None
        return self.ddpg.update(batch, guide)

    def extra(self) -> dict[str, Any]:
        return {**self.ddpg.meta(), "oddpg": self.cfg.to_dict()}

    def load_state_tensors(self, tensors: dict[str, torch.Tensor]) -> None:
        self.ddpg.load_state_tensors(tensors)

    def to_bytes(self) -> bytes:
        return weights_to_bytes(self.ddpg.state_tensors(False), self.algo, self.cfg.ddpg, self.extra())

    def save(self, path: str | Path, extra: dict[str, Any] | None = None) -> None:
        save_weights(path, self.ddpg.state_tensors(False), self.algo, self.cfg.ddpg,
                     {**self.extra(), **(extra or {})})


class ODDPGController:
    """Actor + critic + PID; executes the PID action where the critic rates it higher."""

    name = "oddpg"

    def __init__(self, agent: DDPG, cfg: ODDPGConfig = ODDPGConfig(), seed: int = 0) -> None:
        self.agent, self.cfg = agent, cfg
        # run-time decisions (explore=False) in numpy on the agent's own parameters; training's
        # exploring steps keep torch (services/local_controller/npmlp.py)
        self.policy = NumpyDDPG(agent)
        self.pid = PIDTracker(cfg.pid)
        self.rng = np.random.default_rng(seed)
        self.last_used_pid = False
        torch.set_num_threads(1)

    @classmethod
    def from_tensors(cls, tensors: dict[str, torch.Tensor], meta: dict[str, Any]) -> ODDPGController:
        cfg = ODDPGConfig.from_dict(meta["oddpg"]) if "oddpg" in meta else ODDPGConfig()
        return cls(DDPG.from_tensors(tensors, meta), cfg)

    @classmethod
    def from_file(cls, path: str | Path) -> ODDPGController:
        tensors, meta = load_weights(path)
        try:
            return cls.from_tensors(tensors, meta)
        except (KeyError, RuntimeError, TypeError) as e:
            raise ValueError(f"{path}: not oddpg/ddpg weights ({e})") from None

    def reset(self) -> None:
        self.pid.reset()
        self.agent.reset_noise()

    def choose(self, obs: np.ndarray, a_pi: np.ndarray, a_pid: np.ndarray,
               fast: bool = False) -> tuple[np.ndarray, bool]:
        """The Q-filter: (executed action, whether it is the PID's); ``fast``: the numpy critic."""
        if not self.cfg.q_filter:
            return a_pi, False
        if fast:
            q = self.policy.q_pair(obs, a_pi, a_pid)
        else:
            q = self.agent.q(np.stack([obs, obs]), np.stack([a_pi, a_pid]))
        return (a_pi, False) if q[0] > q[1] + self.cfg.q_margin else (a_pid, True)

    def act_obs(self, obs: np.ndarray, target: tuple[float, float], dt: float,
                explore: bool = False, step: int = 0) -> np.ndarray:
        """One decision from the state; ``explore`` adds noise and the decaying PID floor."""
        a_pid = np.asarray(self.pid.track(target[0], target[1], dt), np.float32)
        if not explore:
            a, self.last_used_pid = self.choose(obs, self.policy.act(obs), a_pid, fast=True)
            return a
        pin_one_thread()
        # one noise sample per step, on whichever action is executed (one OU process per episode)
        a_pid_n = self.agent.noisy(a_pid) if self.cfg.guide_noise else None
        if self.rng.random() < self.cfg.floor(step):
            self.last_used_pid = True
            return a_pid if a_pid_n is None else a_pid_n
        a_pi = self.agent.act(obs)
        noise = (a_pid_n - a_pid) if a_pid_n is not None else self.agent.noisy(a_pi) - a_pi
        a_pi_n = np.clip(a_pi + noise, self.agent.act_low, self.agent.act_high).astype(np.float32)
        a, self.last_used_pid = self.choose(obs, a_pi_n, a_pid)
        return a_pid_n if (self.last_used_pid and a_pid_n is not None) else a

    @property
    def last_source(self) -> str:
        """Who decided the latest action: the Q-filter (or the floor) chose the PID's, or the actor's."""
        return "pid" if self.last_used_pid else "actor"

    def act(self, inp: ControlInput) -> tuple[float, float]:
        a = self.act_obs(inp.obs, inp.target, inp.dt)
        return clip_command(float(a[0]), float(a[1]))
