"""The learned controllers' forward passes in numpy, for the batch of one a controller runs per scan.

torch costs about 90-180 us per forward of these small MLPs (124 -> 128 -> 128 -> 2) at batch one:
module dispatch, tensor wrapping, no_grad, and a thread team per OS thread (see
common.rl.networks.pin_one_thread). The same arithmetic in numpy takes about 10 us. The issue asks
0.1 ms for the learned part; the actor and the Q-filter's critic together were 0.3 ms with torch.

The arrays are views of the torch parameters (``Tensor.numpy()`` shares memory), so weights loaded
in place (``load_state_dict``, an optimiser step, a trainer's broadcast through
``load_state_tensors``) are seen at once; a module replaced outright is noticed and re-read.
Training keeps torch (gradients, batches); results equal torch's to float32 rounding (within 1e-5,
tests/unit/test_controller_npmlp.py), not bit for bit: the BLAS sums in another order.
"""

from __future__ import annotations

import numpy as np
from torch import nn

from common.rl.ddpg import DDPG
from common.rl.dqn import DQN


class NumpyMLP:
    """An ``nn.Sequential`` of Linear layers, each followed by at most one ReLU or Tanh
    (common.rl.networks.mlp), as numpy calls: per layer h = W h + b, then the activation in place.

    One observation (1-D) goes through ``W`` as torch stores it, (out, in) in C order: a
    matrix-vector product over contiguous rows (1.7 us for 128 x 128 here, against 3.1 us through the
    transposed view a row vector needs). A batch (2-D, one row per sample) takes the transposed view;
    :meth:`columns` takes one sample per column (the Q-filter's two)."""

    def __init__(self, seq: nn.Sequential) -> None:
        self.module = seq
        # (W, W.T, b, b as a column, activation): every array a view of the torch parameters (no
        # copy), so their in-place updates show here
        self.layers: list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ufunc | None]] = []
        for m in seq:
            if isinstance(m, nn.Linear):
                w, b = m.weight.detach().numpy(), m.bias.detach().numpy()
                self.layers.append((w, w.T, b, b[:, None], None))
            elif isinstance(m, (nn.ReLU, nn.Tanh)) and self.layers and self.layers[-1][4] is None:
                self.layers[-1] = self.layers[-1][:4] + (_relu if isinstance(m, nn.ReLU) else np.tanh,)
            else:
                raise TypeError(f"no numpy forward for {type(m).__name__} here")

    def __call__(self, x: np.ndarray) -> np.ndarray:
        h = x
        dot, relu, maximum = np.dot, _relu, np.maximum
        one = h.ndim == 1
        for w, wt, b, _, act in self.layers:
            h = dot(w, h) if one else dot(h, wt)  # a new array: the caller's x is never written
            h += b
            if act is relu:
                maximum(h, 0.0, out=h)  # _relu's call, without a Python frame per layer
            elif act is not None:
                act(h, out=h)
        return h

    def columns(self, x: np.ndarray) -> np.ndarray:
        """The forward pass of ``x`` (in, k): one sample per column, (out, k) back."""
        h = x
        dot, relu, maximum = np.dot, _relu, np.maximum
        for w, _, _, bc, act in self.layers:
            h = dot(w, h)
            h += bc
            if act is relu:
                maximum(h, 0.0, out=h)
            elif act is not None:
                act(h, out=h)
        return h


def _relu(h: np.ndarray, out: np.ndarray) -> np.ndarray:
    return np.maximum(h, 0.0, out=out)


class NumpyDDPG:
    """:meth:`DDPG.act` (no noise) and :meth:`DDPG.q` of a live agent, in numpy."""

    def __init__(self, agent: DDPG) -> None:
        self.agent = agent
        self._mid = agent._mid.numpy()
        self._half = agent._half.numpy()
        self._mid_col, self._half_col = self._mid[:, None], self._half[:, None]
        self._bind()

    def _bind(self) -> None:
        a = self.agent
        self._modules = (a.actor, a.critic, a.critic2)
        self.actor = NumpyMLP(a.actor.net)
        self.critic = NumpyMLP(a.critic.net)
        self.critic2 = NumpyMLP(a.critic2.net) if a.critic2 is not None else None

    def _fresh(self) -> None:
        a, (actor, critic, critic2) = self.agent, self._modules
        if a.actor is not actor or a.critic is not critic or a.critic2 is not critic2:
            self._bind()  # a module replaced outright (not loaded in place): read it again

    def act(self, obs: np.ndarray) -> np.ndarray:
        """The actor's action for one observation (or a batch), in environment units."""
        self._fresh()
        a = self.actor(np.asarray(obs, np.float32))
        a *= self._half  # float32 throughout, as DDPG.act's (a_n * half + mid).astype(float32)
        a += self._mid
        return a

    def q_pair(self, obs: np.ndarray, a1: np.ndarray, a2: np.ndarray) -> np.ndarray:
        """[Q(obs, a1), Q(obs, a2)]: :meth:`q` of the two (obs, a) the Q-filter compares, built in
        place as the two columns of one array (np.stack and np.concatenate were half the critic's
        time; a column each lets every layer run on the parameters as torch stores them)."""
        self._fresh()
        n = self.agent.obs_dim
        x = np.empty((n + self.agent.act_dim, 2), np.float32)
        x[:n] = obs[:, None]
        a_n = x[n:]
        a_n[:, 0] = a1
        a_n[:, 1] = a2
        np.subtract(a_n, self._mid_col, out=a_n)
        np.divide(a_n, self._half_col, out=a_n)
        np.maximum(a_n, -1.0, out=a_n)  # clamp(-1, 1), NaN kept
        np.minimum(a_n, 1.0, out=a_n)
        q = self.critic.columns(x)[0]
        return q if self.critic2 is None else np.minimum(q, self.critic2.columns(x)[0])

    def q(self, obs: np.ndarray, act: np.ndarray) -> np.ndarray:
        """Q(s, a) with a in environment units (the smaller of the twin critics when there are two)."""
        self._fresh()
        o = np.asarray(obs, np.float32)
        a_n = np.clip((np.asarray(act, np.float32) - self._mid) / self._half, -1.0, 1.0)
        x = np.concatenate([o, a_n], axis=-1)
        q = self.critic(x)[..., 0]
        return q if self.critic2 is None else np.minimum(q, self.critic2(x)[..., 0])


class NumpyDQN:
    """:meth:`DQN.q_values` and the greedy :meth:`DQN.act` of a live agent, in numpy."""

    def __init__(self, agent: DQN) -> None:
        self.agent = agent
        self.qnet = NumpyMLP(agent.qnet)

    def q_values(self, obs: np.ndarray) -> np.ndarray:
        if self.agent.qnet is not self.qnet.module:
            self.qnet = NumpyMLP(self.agent.qnet)
        return self.qnet(np.asarray(obs, np.float32))

    def act(self, obs: np.ndarray) -> int:
        return int(np.argmax(self.q_values(obs)))
