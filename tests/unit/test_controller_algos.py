"""DWA avoids what it sees; ODDPG's Q-filter and PID floor; the registry by name."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from common.rl.ddpg import DDPG, DDPGConfig
from services.local_controller.core import CONTROLLERS, ControlInput, make_controller
from services.local_controller.dwa import DWAController
from services.local_controller.oddpg import ODDPG, ODDPGConfig, ODDPGController

AMIN, AINC = -math.pi / 2 + math.pi / 720, math.pi / 360


def _inp(target, ranges=None, v=0.3, w=0.0):
    obs = np.ones(124, np.float32)
    obs[-4:] = [v, w, *target]
    r = np.full(360, np.inf, np.float32) if ranges is None else ranges
    return ControlInput.from_obs(obs, ranges=r, angle_min=AMIN, angle_increment=AINC)


def test_dwa_goes_straight_when_clear_and_turns_away_from_a_wall_ahead():
    dwa = DWAController()
    v, w = dwa.act(_inp((3.0, 0.0)))
    assert v > 0.3 and abs(w) < 0.3
    r = np.full(360, np.inf, np.float32)
    ang = AMIN + AINC * np.arange(360)
    ahead = np.abs(ang) < 0.6
    r[ahead] = 0.5 / np.cos(ang[ahead])  # a wall 0.5 m ahead, across the path
    v2, w2 = dwa.act(_inp((3.0, 0.0), r))
    assert abs(w2) > 0.3 and v2 < v


def test_dwa_respects_the_dynamic_window():
    dwa = DWAController()
    v, w = dwa.act(_inp((0.0, 3.0), v=0.0, w=0.0))  # target to the left, at rest
    assert v <= dwa.cfg.a_v * 0.1 + 1e-9 and abs(w) <= dwa.cfg.a_w * 0.1 + 1e-9


def _controller_preferring(pid_better: bool) -> ODDPGController:
    agent = DDPG(124, 2, [0.0, -1.0], [0.5, 1.0], DDPGConfig(hidden=(8,)))
    with torch.no_grad():  # a critic whose Q is +-(w action): prefers turning left (or right)
        for p in agent.critic.parameters():
            p.zero_()
        first, last = agent.critic.net[0], agent.critic.net[-1]
        first.weight[0, 125] = 1.0 if pid_better else -1.0
        first.bias[0] = 5.0
        last.weight[0, 0] = 1.0
        for p in agent.actor.parameters():  # the actor always says (v, w) = (0.25, 0)
            p.zero_()
    return ODDPGController(agent, ODDPGConfig())


def test_q_filter_executes_the_action_the_critic_rates_higher():
    obs = np.zeros(124, np.float32)
    obs[-2:] = [0.0, 2.0]  # target to the left: the PID turns left (w = +1)
    c = _controller_preferring(pid_better=True)
    a = c.act_obs(obs, (0.0, 2.0), 0.1)
    assert c.last_used_pid and a[1] > 0.5
    c = _controller_preferring(pid_better=False)
    a = c.act_obs(obs, (0.0, 2.0), 0.1)
    assert not c.last_used_pid and abs(a[1]) < 1e-6


def test_pid_floor_decays():
    cfg = ODDPGConfig(floor_start=1.0, floor_end=0.0, floor_decay_steps=100)
    assert cfg.floor(0) == 1.0 and cfg.floor(50) == 0.5 and cfg.floor(1000) == 0.0
    c = _controller_preferring(pid_better=False)
    c.cfg = cfg
    obs = np.zeros(124, np.float32)
    obs[-2:] = [0.0, 2.0]
    used = [(c.act_obs(obs, (0.0, 2.0), 0.1, explore=True, step=0), c.last_used_pid)[1] for _ in range(20)]
    assert all(used)  # floor 1: always the PID during the first steps
    used = [(c.act_obs(obs, (0.0, 2.0), 0.1, explore=True, step=500), c.last_used_pid)[1] for _ in range(20)]
    assert not any(used)  # floor 0 and a critic preferring the actor


def test_oddpg_weights_round_trip_into_the_controller(tmp_path):
    rule = ODDPG(124, 2, [0.0, -1.0], [0.5, 1.0], ODDPGConfig(floor_decay_steps=123))
    with torch.no_grad():  # a saturated actor: its tanh output sits at -1 or +1, the limits' ends
        rule.ddpg.actor.net[-2].weight.mul_(1000.0)
    path = tmp_path / "oddpg.safetensors"
    rule.save(path, {"step": 5})
    ctrl = make_controller("oddpg", path)
    assert ctrl.cfg == rule.cfg
    obs = np.random.default_rng(0).random((64, 124)).astype(np.float32)
    np.testing.assert_array_equal(ctrl.agent.act(obs), rule.ddpg.act(obs))
    raw = rule.ddpg.act(obs)  # the actor's own output (tanh scaled to the limits), before clip_command
    np.testing.assert_allclose(raw.min(0), [0.0, -1.0], atol=1e-5)  # it reaches the limits ...
    np.testing.assert_allclose(raw.max(0), [0.5, 1.0], atol=1e-5)
    assert np.all(raw >= [-1e-6, -1.0 - 1e-6]) and np.all(raw <= [0.5 + 1e-6, 1.0 + 1e-6])  # ... and no further
    for name in ("ddpg", "oddpg-actor"):  # the same file drives the actor alone: its command is the raw output
        c = make_controller(name, path)
        assert c.act(ControlInput.from_obs(obs[0])) == (float(raw[0, 0]), float(raw[0, 1]))


def test_registry_names_and_errors(tmp_path):
    assert set(CONTROLLERS) == {"oddpg", "oddpg-actor", "ddpg", "pid", "dwa", "dqn"}
    assert make_controller("pid").name == "pid" and make_controller("dwa").name == "dwa"
    with pytest.raises(ValueError, match="unknown controller"):
        make_controller("nope")
    bad = tmp_path / "bad.safetensors"
    bad.write_bytes(b"not weights")
    with pytest.raises(ValueError, match="bad.safetensors"):
        make_controller("ddpg", bad)
