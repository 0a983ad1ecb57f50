"""DDPG (Lillicrap et al. 2016), generic over observation and action sizes.

Deterministic actor mu(s) with tanh output scaled to [act_low, act_high], critic Q(s, a), target
copies of both updated softly (tau), Gaussian exploration noise. Defaults are the paper's Table 1:
discount 0.99, actor and critic learning rate 0.001, soft update 0.001, replay 20000.

Actions are stored and passed in environment units; the networks see them normalised to [-1, 1]
(so one noise scale and one critic input range fit every action space).

``update(batch, guide=None)`` does one critic and one actor step and returns its losses. When a
``guide`` action per sample is given (ODDPG's PID action, the planner's A* step) and
``cfg.bc_weight > 0``, the actor loss gains a behaviour-cloning term toward the guide on exactly the
samples where the critic rates the guide above the actor's own action (Nair et al. 2018's Q-filter),
so the guide helps only where it is believed better and never caps the learned policy. With that
term the Q part of the actor loss is divided by mean |Q| of the batch (as in TD3+BC, Fujimoto and Gu
2021) so that ``bc_weight`` has the same meaning whatever the reward scale.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from common.rl.io import load_weights, prefixed, save_weights, unprefixed, weights_to_bytes
from common.rl.networks import mlp, soft_update
from common.rl.replay import Batch


@dataclass(frozen=True)
class DDPGConfig:
    gamma: float = 0.99          # Table 1
    actor_lr: float = 1e-3       # Table 1
    critic_lr: float = 1e-3      # Table 1
    tau: float = 0.001           # Table 1
    buffer_size: int = 20000     # Table 1
    # not in Table 1 (generic defaults; `agv train local` sets its own: services/trainer/recipe.py)
    batch_size: int = 256
    hidden: tuple[int, ...] = (256, 256)
    noise_std: float = 0.2       # exploration noise, in normalised action units ([-1, 1])
    noise: str = "gaussian"      # or "ou": Ornstein-Uhlenbeck, the original DDPG's correlated noise
    ou_theta: float = 0.15       # OU mean reversion per step (Lillicrap et al.)
    bc_weight: float = 0.0       # weight of the Q-filtered behaviour-cloning term (0 = plain DDPG)
    grad_clip: float = 10.0      # max grad norm (0 = off); keeps early critic blow-ups bounded
    twin_critic: bool = False    # off = the paper's DDPG; on = TD3's clipped double Q (min of two critics)
    n_step: int = 1              # transitions carry n-step returns: bootstrap with gamma ** n_step
    seed: int = 0


class Actor(nn.Module):
    def __init__(self, obs_dim: int, act_dim: int, hidden: tuple[int, ...]) -> None:
        super().__init__()
        self.net = mlp([obs_dim, *hidden, act_dim], out_activation=nn.Tanh)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:  # normalised action in [-1, 1]
        return self.net(obs)


class Critic(nn.Module):
    def __init__(self, obs_dim: int, act_dim: int, hidden: tuple[int, ...]) -> None:
        super().__init__()
        self.net = mlp([obs_dim + act_dim, *hidden, 1])

    def forward(self, obs: torch.Tensor, act_n: torch.Tensor) -> torch.Tensor:
        return self.net(torch.cat([obs, act_n], dim=-1)).squeeze(-1)


def _copy(module: nn.Module) -> nn.Module:
    import copy

    target = copy.deepcopy(module)
    for p in target.parameters():
        p.requires_grad_(False)
    return target


class DDPG:
    algo = "ddpg"

    def __init__(self, obs_dim: int, act_dim: int, act_low, act_high,
                 cfg: DDPGConfig = DDPGConfig()) -> None:
        self.cfg = cfg
        self.obs_dim, self.act_dim = int(obs_dim), int(act_dim)
        self.act_low = np.asarray(act_low, np.float32).reshape(act_dim)
        self.act_high = np.asarray(act_high, np.float32).reshape(act_dim)
        self._mid = torch.from_numpy((self.act_high + self.act_low) / 2)
        self._half = torch.from_numpy((self.act_high - self.act_low) / 2)
        torch.manual_seed(cfg.seed)
        self.rng = np.random.default_rng(cfg.seed)
        self.actor = Actor(obs_dim, act_dim, cfg.hidden)
        self.critic = Critic(obs_dim, act_dim, cfg.hidden)
        self.actor_target = _copy(self.actor)
        self.critic_target = _copy(self.critic)
        self.critic2 = Critic(obs_dim, act_dim, cfg.hidden) if cfg.twin_critic else None
        self.critic2_target = _copy(self.critic2) if self.critic2 is not None else None
        self.actor_opt = torch.optim.Adam(self.actor.parameters(), lr=cfg.actor_lr)
        params = list(self.critic.parameters()) + (list(self.critic2.parameters()) if self.critic2 else [])
        self.critic_opt = torch.optim.Adam(params, lr=cfg.critic_lr)
        self.updates = 0
        self._ou: np.ndarray | None = None

    # ---- action scaling ---------------------------------------------------------------------
    def normalise(self, act: torch.Tensor) -> torch.Tensor:
        return ((act - self._mid) / self._half).clamp(-1.0, 1.0)

    def denormalise(self, act_n: torch.Tensor) -> torch.Tensor:
        return act_n * self._half + self._mid

    # ---- acting -----------------------------------------------------------------------------
    @torch.no_grad()
    def act(self, obs: np.ndarray, noise: bool = False) -> np.ndarray:
        """The actor's action for one observation (or a batch), in environment units."""
        o = torch.as_tensor(np.asarray(obs, np.float32))
        a_n = self.actor(o).numpy()
        if noise and self.cfg.noise_std > 0:
            a_n = np.clip(a_n + self.sample_noise(a_n.shape), -1.0, 1.0)
        return (a_n * self._half.numpy() + self._mid.numpy()).astype(np.float32)

    def sample_noise(self, shape: tuple[int, ...]) -> np.ndarray:
        """The next exploration noise sample (normalised units): i.i.d. Gaussian, or an OU process."""
        c = self.cfg
        if c.noise != "ou":
            return self.rng.normal(0.0, c.noise_std, shape)
        if self._ou is None or self._ou.shape != tuple(shape):
            self._ou = np.zeros(shape)
        self._ou += -c.ou_theta * self._ou + self.rng.normal(0.0, c.noise_std, shape)
        return self._ou.copy()

    def reset_noise(self) -> None:
        """A new episode: the OU process starts again from zero."""
        self._ou = None

    def noisy(self, act: np.ndarray) -> np.ndarray:
        """An action in environment units plus one noise sample, clipped to the limits."""
        n = self.sample_noise(np.shape(act)) * self._half.numpy()
        return np.clip(np.asarray(act) + n, self.act_low, self.act_high).astype(np.float32)

    @torch.no_grad()
    def q(self, obs: np.ndarray, act: np.ndarray) -> np.ndarray:
        """Q(s, a) with a in environment units; scalar in, scalar out; batch in, batch out."""
        o = torch.as_tensor(np.asarray(obs, np.float32))
        a = torch.as_tensor(np.asarray(act, np.float32))
        return self._q(o, self.normalise(a)).numpy()

    def _q(self, obs: torch.Tensor, act_n: torch.Tensor, target: bool = False) -> torch.Tensor:
        """Q of normalised actions; with twin critics the smaller of the two (clipped double Q)."""
        c1, c2 = (self.critic_target, self.critic2_target) if target else (self.critic, self.critic2)
        q = c1(obs, act_n)
        return q if c2 is None else torch.minimum(q, c2(obs, act_n))

    # ---- learning ---------------------------------------------------------------------------
    def update(self, batch: Batch, guide: torch.Tensor | None = None) -> dict[str, float]:
        """One critic step then one actor step on ``batch``; returns the losses."""
        cfg = self.cfg
        act_n = self.normalise(batch.act)
        with torch.no_grad():
            next_q = self._q(batch.next_obs, self.actor_target(batch.next_obs), target=True)
            # bootstrap unless the episode truly terminated (truncation still bootstraps)
            y = batch.rew + cfg.gamma ** cfg.n_step * (1.0 - batch.terminated) * next_q
        q = self.critic(batch.obs, act_n)
        critic_loss = torch.nn.functional.mse_loss(q, y)
        if self.critic2 is not None:
            critic_loss = critic_loss + torch.nn.functional.mse_loss(self.critic2(batch.obs, act_n), y)
        self.critic_opt.zero_grad(set_to_none=True)
        critic_loss.backward()
        if cfg.grad_clip > 0:
            nn.utils.clip_grad_norm_(self.critic_opt.param_groups[0]["params"], cfg.grad_clip)
        self.critic_opt.step()

        pi = self.actor(batch.obs)
        q_pi = self.critic(batch.obs, pi)
        actor_loss = -q_pi.mean()
        out = {"critic_loss": critic_loss.item(), "q_mean": q.detach().mean().item()}
        if guide is not None and cfg.bc_weight > 0:
            guide_n = self.normalise(guide)
            with torch.no_grad():
                better = (self._q(batch.obs, guide_n) > self._q(batch.obs, pi)).float()  # the Q-filter
            bc = (((pi - guide_n) ** 2).sum(-1) * better).sum() / better.sum().clamp(min=1.0)
            # scale the Q term to O(1) (as TD3+BC does) so bc_weight means the same at any reward scale
            actor_loss = actor_loss / q_pi.detach().abs().mean().clamp(min=1e-3) + cfg.bc_weight * bc
            out["bc_loss"] = bc.item()
            out["bc_share"] = float(better.mean())
        self.actor_opt.zero_grad(set_to_none=True)
        actor_loss.backward()
        if cfg.grad_clip > 0:
            nn.utils.clip_grad_norm_(self.actor.parameters(), cfg.grad_clip)
        self.actor_opt.step()

        soft_update(self.critic_target, self.critic, cfg.tau)
        if self.critic2 is not None:
            soft_update(self.critic2_target, self.critic2, cfg.tau)
        soft_update(self.actor_target, self.actor, cfg.tau)
        self.updates += 1
        out["actor_loss"] = actor_loss.item()
        return out

    # ---- weights ----------------------------------------------------------------------------
    def state_tensors(self, targets: bool = True) -> dict[str, torch.Tensor]:
        t = {**prefixed("actor", self.actor.state_dict()), **prefixed("critic", self.critic.state_dict())}
        if self.critic2 is not None:
            t.update(prefixed("critic2", self.critic2.state_dict()))
        if targets:
            t.update(prefixed("actor_target", self.actor_target.state_dict()))
            t.update(prefixed("critic_target", self.critic_target.state_dict()))
            if self.critic2 is not None:
                t.update(prefixed("critic2_target", self.critic2_target.state_dict()))
        return t

    def load_state_tensors(self, tensors: dict[str, torch.Tensor]) -> None:
        self.actor.load_state_dict(unprefixed("actor", tensors))
        self.critic.load_state_dict(unprefixed("critic", tensors))
        at, ct = unprefixed("actor_target", tensors), unprefixed("critic_target", tensors)
        self.actor_target.load_state_dict(at or self.actor.state_dict())
        self.critic_target.load_state_dict(ct or self.critic.state_dict())
        if self.critic2 is not None:
            self.critic2.load_state_dict(unprefixed("critic2", tensors))
            self.critic2_target.load_state_dict(unprefixed("critic2_target", tensors) or self.critic2.state_dict())

    def meta(self) -> dict[str, Any]:
        return {"obs_dim": self.obs_dim, "act_dim": self.act_dim,
                "act_low": self.act_low.tolist(), "act_high": self.act_high.tolist()}

    def save(self, path: str | Path, targets: bool = False, extra: dict[str, Any] | None = None) -> None:
        save_weights(path, self.state_tensors(targets), self.algo, self.cfg, {**self.meta(), **(extra or {})})

    def to_bytes(self, extra: dict[str, Any] | None = None) -> bytes:
        return weights_to_bytes(self.state_tensors(False), self.algo, self.cfg, {**self.meta(), **(extra or {})})

    @classmethod
    def from_tensors(cls, tensors: dict[str, torch.Tensor], meta: dict[str, Any]) -> DDPG:
        cfg = config_from_meta(DDPGConfig, meta)
        agent = cls(meta["obs_dim"], meta["act_dim"], meta["act_low"], meta["act_high"], cfg)
        agent.load_state_tensors(tensors)
        return agent

    @classmethod
    def load(cls, path: str | Path) -> DDPG:
        tensors, meta = load_weights(path)
        try:
            return cls.from_tensors(tensors, meta)
        except (KeyError, RuntimeError, TypeError) as e:
            raise ValueError(f"{path}: not {cls.algo} weights ({e})") from None


def config_from_meta(cls: type, meta: dict[str, Any]) -> Any:
    """Rebuild a config dataclass from saved metadata (unknown keys ignored, lists -> tuples)."""
    import dataclasses

    raw = meta.get("config") or {}
    names = {f.name for f in dataclasses.fields(cls)}
    kw = {k: (tuple(v) if isinstance(v, list) else v) for k, v in raw.items() if k in names}
    return cls(**kw)
