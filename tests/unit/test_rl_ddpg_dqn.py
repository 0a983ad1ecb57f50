"""DDPG and DQN: updates learn on a fixed batch, weights round-trip through safetensors."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from common.rl.ddpg import DDPG, DDPGConfig
from common.rl.dqn import DQN, DQNConfig, grid_actions
from common.rl.io import weights_from_bytes
from common.rl.replay import ReplayBuffer

LOW, HIGH = [0.0, -1.0], [0.5, 1.0]


def _buffer(obs_dim=6, act_dim=2, n=512, seed=0, discrete=0):
    rng = np.random.default_rng(seed)
    buf = ReplayBuffer(obs_dim, act_dim, n, seed=seed)
    obs = rng.normal(size=(n, obs_dim)).astype(np.float32)
    if discrete:
        act = rng.integers(0, discrete, size=(n, 1)).astype(np.float32)
    else:
        act = rng.uniform(LOW, HIGH, size=(n, act_dim)).astype(np.float32)
    rew = (obs[:, 0] + act[:, 0]).astype(np.float32)
    term = (rng.random(n) < 0.1).astype(np.float32)
    buf.add_many(obs, act, rew, rng.normal(size=(n, obs_dim)).astype(np.float32), term, np.zeros(n))
    return buf


def test_ddpg_update_lowers_critic_loss_on_fixed_batch():
    torch.manual_seed(0)
    agent = DDPG(6, 2, LOW, HIGH, DDPGConfig(hidden=(32, 32), seed=1))
    batch = _buffer().sample(128)
    first = agent.update(batch)["critic_loss"]
    for _ in range(150):
        last = agent.update(batch)["critic_loss"]
    assert last < 0.5 * first


def test_ddpg_actions_within_limits_and_defaults_are_table1():
    cfg = DDPGConfig()
    assert (cfg.gamma, cfg.actor_lr, cfg.critic_lr, cfg.tau, cfg.buffer_size) == (0.99, 1e-3, 1e-3, 0.001, 20000)
    agent = DDPG(6, 2, LOW, HIGH, DDPGConfig(hidden=(16,), noise_std=5.0))
    obs = np.random.default_rng(0).normal(size=(200, 6)).astype(np.float32)
    a = agent.act(obs, noise=True)
    assert a.shape == (200, 2)
    assert np.all(a >= np.array(LOW) - 1e-6) and np.all(a <= np.array(HIGH) + 1e-6)
    assert agent.q(obs[0], a[0]).shape == ()


def test_ddpg_bc_term_reports_filter_share():
    """By hand: a critic with Q(s, a) = 5 + a_w (normalised), an actor that says a = 0, five guides. The
    Q-filter keeps the guides rated strictly above the actor (a_w > 0): 3 of 5, so bc_share = 0.6; the BC
    loss is the mean squared distance to those 3 guides (normalised units): (0.5^2 + 1^2 + 0.25^2) / 3."""
    agent = DDPG(6, 2, LOW, HIGH, DDPGConfig(hidden=(4,), bc_weight=1.0, critic_lr=0.0))  # the critic stays put
    with torch.no_grad():
        for p in [*agent.critic.parameters(), *agent.actor.parameters()]:
            p.zero_()
        first, last = agent.critic.net[0], agent.critic.net[-1]
        first.weight[0, 6 + 1] = 1.0  # input obs_dim + 1: the action's w
        first.bias[0] = 5.0           # keeps the ReLU unit on
        last.weight[0, 0] = 1.0
    # v = 0.25 is the middle of [0, 0.5]: normalised 0, as the actor's; w in [-1, 1] is already normalised
    guide = torch.tensor([[0.25, 0.5], [0.25, -0.5], [0.25, 1.0], [0.25, 0.0], [0.25, 0.25]])
    batch = _buffer().sample(5)
    out = agent.update(batch, guide=guide)
    assert out["bc_share"] == pytest.approx(0.6)  # ties (a_w = 0) do not pass: strictly better only
    assert out["bc_loss"] == pytest.approx((0.25 + 1.0 + 0.0625) / 3)


def test_ddpg_safetensors_round_trip(tmp_path):
    agent = DDPG(6, 2, LOW, HIGH, DDPGConfig(hidden=(16, 8), seed=3))
    agent.update(_buffer().sample(32))
    path = tmp_path / "w.safetensors"
    agent.save(path, extra={"note": "x"})
    back = DDPG.load(path)
    assert back.cfg == agent.cfg
    obs = np.ones(6, np.float32)
    np.testing.assert_array_equal(back.act(obs), agent.act(obs))
    np.testing.assert_array_equal(back.q(obs, [0.2, 0.1]), agent.q(obs, [0.2, 0.1]))
    tensors, meta = weights_from_bytes(agent.to_bytes())
    assert meta["algo"] == "ddpg" and meta["obs_dim"] == 6
    np.testing.assert_array_equal(DDPG.from_tensors(tensors, meta).act(obs), agent.act(obs))


def test_dqn_update_and_round_trip(tmp_path):
    acts = grid_actions([0.0, 0.25, 0.5], [-1.0, 0.0, 1.0])
    assert acts.shape == (9, 2)
    agent = DQN(6, 9, DQNConfig(hidden=(32,), seed=2))
    batch = _buffer(act_dim=1, discrete=9).sample(128)
    first = agent.update(batch)["q_loss"]
    for _ in range(150):
        last = agent.update(batch)["q_loss"]
    assert last < first
    obs = np.zeros(6, np.float32)
    assert 0 <= agent.act(obs, explore=True) < 9
    agent.save(tmp_path / "q.safetensors")
    back = DQN.load(tmp_path / "q.safetensors")
    np.testing.assert_array_equal(back.q_values(obs), agent.q_values(obs))


def test_dqn_epsilon_decays():
    agent = DQN(3, 4, DQNConfig(hidden=(8,), eps_decay_steps=10))
    assert agent.epsilon == 1.0
    for _ in range(20):
        agent.act(np.zeros(3, np.float32), explore=True)
    assert abs(agent.epsilon - 0.05) < 1e-9


def test_twin_critic_option_learns_and_round_trips(tmp_path):
    agent = DDPG(6, 2, LOW, HIGH, DDPGConfig(hidden=(32, 32), seed=1, twin_critic=True, bc_weight=1.0))
    batch = _buffer().sample(128)
    first = agent.update(batch, guide=batch.act)["critic_loss"]
    for _ in range(100):
        last = agent.update(batch, guide=batch.act)["critic_loss"]
    assert last < 0.5 * first
    agent.save(tmp_path / "t.safetensors")
    back = DDPG.load(tmp_path / "t.safetensors")
    obs = np.ones(6, np.float32)
    with torch.no_grad():
        q1 = agent.critic(torch.from_numpy(obs), agent.normalise(torch.tensor([0.2, 0.1])))
        q2 = agent.critic2(torch.from_numpy(obs), agent.normalise(torch.tensor([0.2, 0.1])))
    assert np.isclose(back.q(obs, [0.2, 0.1]), min(float(q1), float(q2)), atol=1e-6)
