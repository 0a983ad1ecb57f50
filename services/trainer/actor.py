"""The actor half of training: an env plus a policy (plus its guide), producing wire messages.

An :class:`Actor` steps a gymnasium env with a :class:`Policy` and hands out what it saw as
``messages.ExperienceBatch`` (per-actor sequence numbers, so a learner can count losses) and
``messages.EpisodeSummary``. It never touches a replay or an optimiser; new weights come in as
``messages.PolicyWeights``.

With ``n_step > 1`` each transition carries the n-step return: (s_t, a_t, sum_k gamma^k r_{t+k},
s_{t+n}); the learner's rule bootstraps with gamma^n (DDPGConfig.n_step). At the end of an episode
the last transitions carry the shorter remaining sums; after a termination they are not bootstrapped
at all, after a truncation (time limit) they bootstrap with gamma^n although fewer steps remain (a
small, rare bias). n-step returns carry the collision penalty back n times faster per target-network
update, which matters with the paper's slow soft update (tau = 0.001). So the same class runs inside ``agv train local`` (the learner in the
same process) and inside ``agv actor`` (the messages published over zenoh).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from common.messages import EpisodeSummary, ExperienceBatch, PolicyWeights


class Policy(Protocol):
    """What an actor needs from an algorithm (ODDPG/DDPG/DQN here, SAC/DDPG/DQN + A* in the planner)."""

    algo: str
    version: int

    def reset(self) -> None:
        """A new episode starts (clear a guide's memory, e.g. the PID integral)."""

    def act(self, obs: np.ndarray, explore: bool, step: int) -> tuple[np.ndarray, np.ndarray]:
        """(action for the env, action as stored in the replay); ``step`` = actor's env steps so far."""

    def load(self, weights: PolicyWeights) -> None:
        """Take the learner's newest weights."""

    def pop_stats(self) -> dict[str, float]:
        """Counters since the last call, e.g. {"guide_share": 0.4}."""


@dataclass
class ActorOutput:
    batches: list[ExperienceBatch] = field(default_factory=list)
    episodes: list[EpisodeSummary] = field(default_factory=list)
    infos: list[dict[str, Any]] = field(default_factory=list)  # the final info of each episode


ResetOptions = Callable[[np.random.Generator], dict[str, Any] | None]


def outcome_of(terminated: bool, info: dict[str, Any]) -> str:
    out = info.get("outcome")
    if out in ("reached", "collision", "timeout", "no_path"):
        return out
    return "collision" if terminated else "timeout"


class Actor:
    def __init__(self, env: Any, policy: Policy, name: str = "a0", batch_size: int = 64, seed: int = 0,
                 reset_options: ResetOptions | None = None, n_step: int = 1, gamma: float = 0.99) -> None:
        self.env, self.policy, self.name = env, policy, name
        self.n_step, self.gamma = max(1, int(n_step)), float(gamma)
        self._window: list[tuple[np.ndarray, np.ndarray, float]] = []
        self.batch_size = int(batch_size)
        self.rng = np.random.default_rng(seed)
        self.reset_options = reset_options
        self.seq = 0
        self.steps = 0
        self.episode = 0
        self._obs: np.ndarray | None = None
        self._ret = 0.0
        self._len = 0
        self._buf: dict[str, list] = {k: [] for k in ("obs", "act", "rew", "next_obs", "term", "trunc")}

    def _reset(self) -> None:
        opts = self.reset_options(self.rng) if self.reset_options else None
        seed = int(self.rng.integers(2**31 - 1))
        self._obs, _ = self.env.reset(seed=seed, options=opts)
        self._ret, self._len = 0.0, 0
        self._window.clear()
        self.policy.reset()

    def run(self, n_steps: int, explore: bool = True) -> ActorOutput:
        """Step the env ``n_steps`` times; experience comes back in batches of ``batch_size``."""
        out = ActorOutput()
        for _ in range(n_steps):
            if self._obs is None:
                self._reset()
            obs = self._obs
            env_act, stored = self.policy.act(obs, explore, self.steps)
            next_obs, rew, term, trunc, info = self.env.step(env_act)
            self.steps += 1
            self._ret += float(rew)
            self._len += 1
            self._window.append((obs, stored, float(rew)))
            if term or trunc:
                while self._window:  # the episode's last transitions: shorter sums
                    self._emit(next_obs, bool(term), bool(trunc))
            elif len(self._window) >= self.n_step:
                self._emit(next_obs, False, False)
            if len(self._buf["rew"]) >= self.batch_size:
                out.batches.append(self._flush())
            self._obs = next_obs
            if term or trunc:
                out.episodes.append(EpisodeSummary(
                    actor=self.name, algo=self.policy.algo, episode=self.episode, ret=self._ret,
                    length=self._len, outcome=outcome_of(bool(term), info),
                    policy_version=self.policy.version))
                out.infos.append(dict(info))
                self.episode += 1
                self._obs = None
        if self._buf["rew"]:
            out.batches.append(self._flush())
        return out

    def _emit(self, next_obs: np.ndarray, term: bool, trunc: bool) -> None:
        """The oldest transition of the window, with its (up to) n-step discounted return."""
        ret = sum(r * self.gamma ** k for k, (_, _, r) in enumerate(self._window))
        obs, act, _ = self._window.pop(0)
        for k, v in zip(self._buf, (obs, act, ret, next_obs, term, trunc), strict=True):
            self._buf[k].append(v)

    def _flush(self) -> ExperienceBatch:
        b = self._buf
        msg = ExperienceBatch(
            actor=self.name, algo=self.policy.algo, seq=self.seq, policy_version=self.policy.version,
            obs=np.asarray(b["obs"], np.float32), act=np.asarray(b["act"], np.float32).reshape(len(b["rew"]), -1),
            rew=np.asarray(b["rew"], np.float32), next_obs=np.asarray(b["next_obs"], np.float32),
            terminated=np.asarray(b["term"], np.uint8), truncated=np.asarray(b["trunc"], np.uint8))
        self.seq += 1
        for v in b.values():
            v.clear()
        return msg


class BatchPolicy(Protocol):
    """A policy acting for N robots at once (``agv train local --envs N``): one call per vector step."""

    algo: str
    version: int

    def reset(self, robot: int) -> None:
        """Robot ``robot`` starts a new episode (its guide's and noise's memory only)."""

    def act(self, obs: np.ndarray, explore: bool, step: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """For obs [N, obs_dim]: (actions for the env [N, 2], actions as stored [N, k], whether the guide
        chose each [N] bool); ``step`` = the actor's env steps so far (all robots)."""

    def load(self, weights: PolicyWeights) -> None: ...

    def pop_stats(self) -> dict[str, float]: ...


class VectorEnvLike(Protocol):
    """What :class:`VectorActor` needs of N robots (services/trainer/vector.py wraps AgvNavVectorEnv)."""

    num_envs: int

    def reset_one(self, robot: int, seed: int, options: dict[str, Any] | None) -> np.ndarray: ...

    def step(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, list[dict]]: ...


class VectorActor:
    """N robots stepped together, each robot's episodes exactly as an :class:`Actor` of its own would run
    them: its own reset-seed stream (robot 0 the actor's ``seed``, robot i ``[seed, i]``), its own n-step
    window, return and length. One policy call per vector step for all N.

    Episode boundaries: a robot whose episode ended is reset (with its own seed and options) before the
    next vector step, so the env never autoresets it and no step ever links two episodes; the last
    transitions of the ended episode are emitted with its terminated/truncated flags.
    """

    def __init__(self, env: VectorEnvLike, policy: BatchPolicy, name: str = "a0", batch_size: int = 64,
                 seed: int = 0, reset_options: ResetOptions | None = None, n_step: int = 1,
                 gamma: float = 0.99) -> None:
        self.env, self.policy, self.name = env, policy, name
        self.n = int(env.num_envs)
        self.n_step, self.gamma = max(1, int(n_step)), float(gamma)
        self.batch_size = int(batch_size)
        self.rngs = [np.random.default_rng(seed if i == 0 else [seed, i]) for i in range(self.n)]
        self.reset_options = reset_options
        self.seq = self.steps = self.episode = 0
        self._obs: list[np.ndarray | None] = [None] * self.n
        self._windows: list[list[tuple[np.ndarray, np.ndarray, float]]] = [[] for _ in range(self.n)]
        self._ret = [0.0] * self.n
        self._len = [0] * self.n
        self._guided = [0] * self.n
        self._buf: dict[str, list] = {k: [] for k in ("obs", "act", "rew", "next_obs", "term", "trunc")}

    def _reset(self, i: int) -> None:
        opts = self.reset_options(self.rngs[i]) if self.reset_options else None
        seed = int(self.rngs[i].integers(2**31 - 1))
        self._obs[i] = self.env.reset_one(i, seed, opts)
        self._ret[i], self._len[i], self._guided[i] = 0.0, 0, 0
        self._windows[i].clear()
        self.policy.reset(i)

    def run(self, n_steps: int, explore: bool = True) -> ActorOutput:
        """Vector steps until ``n_steps`` env steps (all robots) have run; at least one vector step."""
        out = ActorOutput()
        target = self.steps + n_steps
        while True:
            for i in range(self.n):
                if self._obs[i] is None:
                    self._reset(i)
            obs = np.stack(self._obs)  # type: ignore[arg-type]
            env_act, stored, guided = self.policy.act(obs, explore, self.steps)
            next_obs, rew, term, trunc, infos = self.env.step(env_act)
            self.steps += self.n
            for i in range(self.n):
                self._record(i, obs[i], stored[i], bool(guided[i]), next_obs[i], float(rew[i]),
                             bool(term[i]), bool(trunc[i]), infos[i], out)
            if self.steps >= target:
                break
        if self._buf["rew"]:
            out.batches.append(self._flush())
        return out

    def _record(self, i: int, obs: np.ndarray, stored: np.ndarray, guided: bool, next_obs: np.ndarray,
                rew: float, term: bool, trunc: bool, info: dict[str, Any], out: ActorOutput) -> None:
        """Robot i's step: its n-step window, its episode's end."""
        w = self._windows[i]
        self._ret[i] += rew
        self._len[i] += 1
        self._guided[i] += guided
        w.append((obs, stored, rew))
        if term or trunc:
            while w:  # the episode's last transitions: shorter sums
                self._emit(w, next_obs, term, trunc)
        elif len(w) >= self.n_step:
            self._emit(w, next_obs, False, False)
        if len(self._buf["rew"]) >= self.batch_size:
            out.batches.append(self._flush())
        self._obs[i] = next_obs
        if term or trunc:
            out.episodes.append(EpisodeSummary(
                actor=self.name, algo=self.policy.algo, episode=self.episode, ret=self._ret[i],
                length=self._len[i], outcome=outcome_of(term, info), policy_version=self.policy.version))
            out.infos.append({**info, "robot": i, "guided_steps": self._guided[i]})
            self.episode += 1
            self._obs[i] = None

    def _emit(self, window: list, next_obs: np.ndarray, term: bool, trunc: bool) -> None:
        ret = sum(r * self.gamma ** k for k, (_, _, r) in enumerate(window))
        obs, act, _ = window.pop(0)
        for k, v in zip(self._buf, (obs, act, ret, next_obs, term, trunc), strict=True):
            self._buf[k].append(v)

    _flush = Actor._flush
