"""Actor-side policies for the local controller's algorithms (the :class:`actor.Policy` protocol)."""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from common.messages import PolicyWeights
from common.observation import ObservationConfig
from common.rl.ddpg import DDPG
from common.rl.dqn import DQN
from common.rl.io import weights_from_bytes
from services.local_controller.oddpg import ODDPGController
from services.local_controller.pid import PIDTracker


class _Counting:
    algo = ""
    version = 0

    def __init__(self) -> None:
        self._n = 0
        self._guide = 0

    def pop_stats(self) -> dict[str, float]:
        share = self._guide / self._n if self._n else 0.0
        self._n = self._guide = 0
        return {"guide_share": share}


class ODDPGPolicy(_Counting):
    """Actor + critic + PID: the decaying PID floor and the Q-filter pick each executed action."""

    algo = "oddpg"

    def __init__(self, ctrl: ODDPGController, dt: float = 0.1, obs_cfg: ObservationConfig = ObservationConfig()) -> None:
        super().__init__()
        self.ctrl, self.dt, self.scale = ctrl, dt, obs_cfg.target_scale
        torch.set_num_threads(1)

    def reset(self) -> None:
        self.ctrl.reset()

    def act(self, obs: np.ndarray, explore: bool, step: int) -> tuple[np.ndarray, np.ndarray]:
        target = (float(obs[-2]) * self.scale, float(obs[-1]) * self.scale)
        a = self.ctrl.act_obs(obs, target, self.dt, explore=explore, step=step)
        used = self.ctrl.last_used_pid
        self._n += 1
        self._guide += int(used)
        return a, a

    def load(self, weights: PolicyWeights) -> None:
        tensors, _ = weights_from_bytes(weights.blob)
        self.ctrl.agent.load_state_tensors(tensors)
        self.version = weights.version


class DDPGPolicy(_Counting):
    """Plain DDPG: uniform random actions for the first ``start_steps``, then actor + Gaussian noise."""

    algo = "ddpg"

    def __init__(self, agent: DDPG, start_steps: int = 1000) -> None:
        super().__init__()
        self.agent, self.start_steps = agent, start_steps
        torch.set_num_threads(1)

    def reset(self) -> None:
        self.agent.reset_noise()

    def act(self, obs: np.ndarray, explore: bool, step: int) -> tuple[np.ndarray, np.ndarray]:
        self._n += 1
        if explore and step < self.start_steps:
            a = self.agent.rng.uniform(self.agent.act_low, self.agent.act_high).astype(np.float32)
        else:
            a = self.agent.act(obs, noise=explore)
        return a, a

    def load(self, weights: PolicyWeights) -> None:
        tensors, _ = weights_from_bytes(weights.blob)
        self.agent.load_state_tensors(tensors)
        self.version = weights.version


class DQNPolicy(_Counting):
    """Epsilon-greedy DQN over a (v, w) grid; the replay stores the index."""

    algo = "dqn"

    def __init__(self, agent: DQN, grid: np.ndarray) -> None:
        super().__init__()
        self.agent, self.grid = agent, np.asarray(grid, np.float32)
        torch.set_num_threads(1)

    def reset(self) -> None:
        pass

    def act(self, obs: np.ndarray, explore: bool, step: int) -> tuple[np.ndarray, np.ndarray]:
        self._n += 1
        i = self.agent.act(obs, explore=explore)
        return self.grid[i].copy(), np.array([i], np.float32)

    def load(self, weights: PolicyWeights) -> None:
        tensors, _ = weights_from_bytes(weights.blob)
        self.agent.load_state_tensors(tensors)
        self.version = weights.version


# ------------------------------------------------------------------------ N robots, one forward per step
#
# `agv train local --envs N`: the actor holds N robots and asks for their N actions at once
# (:class:`actor.BatchPolicy`). Each robot keeps what a single-robot policy keeps per episode (the PID
# tracker's integral and last error, the OU noise process), so an episode's exploration does not depend
# on the other robots' episodes; the networks run once per step on the whole batch.


class _RobotNoise:
    """One exploration-noise process per robot (normalised action units), drawn from the agent's rng."""

    def __init__(self, agent: DDPG, n: int) -> None:
        self.agent = agent
        self.state = np.zeros((n, agent.act_dim))

    def reset(self, robot: int) -> None:
        self.state[robot] = 0.0

    def sample(self) -> np.ndarray:
        """[n, act_dim]: i.i.d. Gaussian, or each robot's OU process one step on (DDPG.sample_noise's law)."""
        c, shape = self.agent.cfg, self.state.shape
        if c.noise != "ou":
            return self.agent.rng.normal(0.0, c.noise_std, shape)
        self.state += -c.ou_theta * self.state + self.agent.rng.normal(0.0, c.noise_std, shape)
        return self.state.copy()

    def env_units(self) -> np.ndarray:
        return self.sample() * self.agent._half.numpy()


class _BatchCounting(_Counting):
    def _count(self, guided: np.ndarray) -> None:
        self._n += len(guided)
        self._guide += int(guided.sum())


class BatchODDPGPolicy(_BatchCounting):
    """ODDPG for N robots: the same choice as :meth:`ODDPGController.act_obs` per robot (the decaying PID
    floor, one noise sample on whichever action runs, the Q-filter), with one actor forward and one critic
    forward of 2N rows per step, and a PID tracker and a noise process per robot."""

    algo = "oddpg"

    def __init__(self, ctrl: ODDPGController, n: int, dt: float = 0.1,
                 obs_cfg: ObservationConfig = ObservationConfig()) -> None:
        super().__init__()
        self.ctrl, self.dt, self.scale = ctrl, dt, obs_cfg.target_scale
        self.pids = [PIDTracker(ctrl.cfg.pid) for _ in range(n)]
        self.noise = _RobotNoise(ctrl.agent, n)
        torch.set_num_threads(1)

    def reset(self, robot: int) -> None:
        self.pids[robot].reset()
        self.noise.reset(robot)

    def act(self, obs: np.ndarray, explore: bool, step: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        agent, cfg = self.ctrl.agent, self.ctrl.cfg
        t = obs[:, -2:].astype(np.float64) * self.scale
        a_pid = np.array([p.track(float(x), float(y), self.dt) for p, (x, y) in zip(self.pids, t)], np.float32)
        a_pi = agent.act(obs)
        floor = np.zeros(len(obs), bool)
        a_pid_run = a_pid
        if explore:
            noise = self.noise.env_units()
            floor = self.ctrl.rng.random(len(obs)) < cfg.floor(step)
            if cfg.guide_noise:  # the executed PID action carries the noise, and the actor's the same sample
                a_pid_run = np.clip(a_pid + noise, agent.act_low, agent.act_high).astype(np.float32)
                noise = a_pid_run - a_pid
            a_pi = np.clip(a_pi + noise, agent.act_low, agent.act_high).astype(np.float32)
        use_pid = floor.copy()
        if cfg.q_filter:
            q = agent.q(np.concatenate([obs, obs]), np.concatenate([a_pi, a_pid])).reshape(-1)
            use_pid |= ~(q[:len(obs)] > q[len(obs):] + cfg.q_margin)
        a = np.where(use_pid[:, None], a_pid_run, a_pi).astype(np.float32)
        self._count(use_pid)
        return a, a, use_pid

    def load(self, weights: PolicyWeights) -> None:
        ODDPGPolicy.load(self, weights)  # type: ignore[arg-type]


class BatchDDPGPolicy(_BatchCounting):
    """Plain DDPG for N robots: uniform random actions for the first ``start_steps`` env steps, then the
    actor (one forward) plus each robot's own noise process."""

    algo = "ddpg"

    def __init__(self, agent: DDPG, n: int, start_steps: int = 1000) -> None:
        super().__init__()
        self.agent, self.start_steps = agent, start_steps
        self.noise = _RobotNoise(agent, n)
        torch.set_num_threads(1)

    def reset(self, robot: int) -> None:
        self.noise.reset(robot)

    def act(self, obs: np.ndarray, explore: bool, step: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        ag, n = self.agent, len(obs)
        self._n += n
        if explore and step < self.start_steps:
            a = ag.rng.uniform(ag.act_low, ag.act_high, (n, ag.act_dim)).astype(np.float32)
        else:
            a = ag.act(obs)
            if explore and ag.cfg.noise_std > 0:
                lo, hi = ag.act_low, ag.act_high
                a = np.clip(a + self.noise.env_units(), lo, hi).astype(np.float32)
        return a, a, np.zeros(n, bool)

    def load(self, weights: PolicyWeights) -> None:
        DDPGPolicy.load(self, weights)  # type: ignore[arg-type]


class BatchDQNPolicy(_BatchCounting):
    """Epsilon-greedy DQN for N robots: one Q forward for the batch, one epsilon draw per robot."""

    algo = "dqn"

    def __init__(self, agent: DQN, grid: np.ndarray, n: int) -> None:
        super().__init__()
        self.agent, self.grid = agent, np.asarray(grid, np.float32)
        torch.set_num_threads(1)

    def reset(self, robot: int) -> None:
        pass

    def act(self, obs: np.ndarray, explore: bool, step: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        ag, n = self.agent, len(obs)
        self._n += n
        idx = np.asarray(ag.q_values(obs)).reshape(n, -1).argmax(axis=1)
        if explore:
            eps = ag.epsilon
            ag.explore_steps += n
            rand = ag.rng.random(n) < eps
            idx = np.where(rand, ag.rng.integers(ag.n_actions, size=n), idx)
        return self.grid[idx].copy(), idx.astype(np.float32)[:, None], np.zeros(n, bool)

    def load(self, weights: PolicyWeights) -> None:
        DQNPolicy.load(self, weights)  # type: ignore[arg-type]


def batch_policy(policy: Any, n: int) -> Any:
    """The N-robot policy of a single-robot one (ODDPGPolicy, DDPGPolicy, DQNPolicy): the same networks
    (the same agent object, so weights it loads reach both), its own per-robot state."""
    if isinstance(policy, ODDPGPolicy):
        return BatchODDPGPolicy(policy.ctrl, n, policy.dt)
    if isinstance(policy, DDPGPolicy):
        return BatchDDPGPolicy(policy.agent, n, policy.start_steps)
    if isinstance(policy, DQNPolicy):
        return BatchDQNPolicy(policy.agent, policy.grid, n)
    raise TypeError(f"no batched form of {type(policy).__name__}")
