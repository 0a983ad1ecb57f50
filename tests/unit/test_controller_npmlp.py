"""The run-time numpy forward passes (npmlp.py) equal torch's within 1e-5, follow in-place weight
loads, and choose what the torch Q-filter chooses; the follower's cached beam geometry gives the
safety cap's figures exactly."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from common.messages import LaserScan
from common.rl.ddpg import DDPG, DDPGConfig
from common.rl.dqn import DQN
from services.local_controller.core import default_weights, make_controller
from services.local_controller.follower import FollowerConfig, WaypointFollower
from services.local_controller.npmlp import NumpyDDPG, NumpyDQN
from services.local_controller.oddpg import ODDPGController
from services.local_controller.pid import PIDController

TOL = 1e-5


@pytest.fixture(autouse=True)
def _one_torch_thread():
    # torch's reference passes at batch one: a thread team per call costs milliseconds on a busy machine
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def _obs(rng: np.random.Generator, n: int = 64) -> np.ndarray:
    obs = rng.random((n, 124)).astype(np.float32)
    obs[:, -4:] = rng.uniform(-3.0, 3.0, (n, 4))  # v, w and the target: not only in [0, 1]
    return obs


def _agents() -> list[tuple[str, DDPG]]:
    out = [(name, DDPG.load(default_weights(name))) for name in ("oddpg", "ddpg", "oddpg_gen")
           if default_weights(name).is_file()]
    out.append(("twin", DDPG(124, 2, [0.0, -1.0], [0.5, 1.0], DDPGConfig(hidden=(32, 16), twin_critic=True))))
    return out


@pytest.mark.parametrize("name,agent", _agents(), ids=lambda x: x if isinstance(x, str) else "")
def test_numpy_actor_and_critic_equal_torch(name, agent):
    rng = np.random.default_rng(0)
    fast = NumpyDDPG(agent)
    obs = _obs(rng, 24)
    act = rng.uniform([-0.2, -1.5], [0.7, 1.5], (len(obs), 2)).astype(np.float32)  # beyond the limits too
    for o, a in zip(obs, act, strict=True):  # a batch of one, as at run time
        assert np.abs(fast.act(o) - agent.act(o)).max() <= TOL
        assert abs(float(fast.q(o, a)) - float(agent.q(o, a))) <= TOL * max(1.0, abs(float(agent.q(o, a))))
        pair = fast.q_pair(o, a, act[0])
        ref = agent.q(np.stack([o, o]), np.stack([a, act[0]]))
        assert np.abs(pair - ref).max() <= TOL * max(1.0, float(np.abs(ref).max()))
    assert np.abs(fast.act(obs) - agent.act(obs)).max() <= TOL  # and a batch
    assert fast.act(obs[0]).dtype == np.float32 and fast.act(obs[0]).shape == (2,)


def test_numpy_forward_follows_weights_loaded_in_place():
    a = DDPG(124, 2, [0.0, -1.0], [0.5, 1.0], DDPGConfig(hidden=(16, 16), seed=1))
    b = DDPG(124, 2, [0.0, -1.0], [0.5, 1.0], DDPGConfig(hidden=(16, 16), seed=2))
    fast = NumpyDDPG(a)
    o = _obs(np.random.default_rng(1), 1)[0]
    before = fast.act(o)
    a.load_state_tensors(b.state_tensors())  # what a trainer's actor does with each broadcast
    assert np.abs(fast.act(o) - b.act(o)).max() <= TOL and np.abs(fast.act(o) - before).max() > 1e-4
    c = DDPG(124, 2, [0.0, -1.0], [0.5, 1.0], DDPGConfig(hidden=(16, 16), seed=3))
    a.actor = c.actor  # a module replaced outright is read again
    assert np.abs(fast.act(o) - c.act(o)).max() <= TOL


def test_numpy_dqn_equals_torch():
    path = default_weights("dqn")
    agent = DQN.load(path) if path.is_file() else DQN(124, 15)
    fast = NumpyDQN(agent)
    for o in _obs(np.random.default_rng(2), 32):
        ref = agent.q_values(o)
        assert np.abs(fast.q_values(o) - ref).max() <= TOL * max(1.0, float(np.abs(ref).max()))
        if np.sort(ref)[-1] - np.sort(ref)[-2] > 1e-4:  # no near-tie: the same greedy action
            assert fast.act(o) == agent.act(o)


def test_oddpg_run_time_choice_is_the_torch_q_filters():
    ctrl = ODDPGController.from_file(default_weights("oddpg"))
    rng = np.random.default_rng(3)
    agree = 0
    for o in _obs(rng, 100):
        a_pid = rng.uniform([0.0, -1.0], [0.5, 1.0]).astype(np.float32)
        fast, used = ctrl.choose(o, ctrl.policy.act(o), a_pid, fast=True)
        ref, ref_used = ctrl.choose(o, ctrl.agent.act(o), a_pid)
        q = ctrl.agent.q(np.stack([o, o]), np.stack([ctrl.agent.act(o), a_pid]))
        if abs(float(q[0] - q[1]) - ctrl.cfg.q_margin) < 1e-4:
            continue  # a tie within float32 rounding may go either way
        assert used == ref_used and np.abs(fast - ref).max() <= TOL
        agree += 1
    assert agree > 80


def _reference_caps(f: WaypointFollower, scan: LaserScan, ranges: np.ndarray) -> tuple[float, float]:
    """The front stop's and the braking cap's figures as computed before the beam cache."""
    ang = scan.angle_min + scan.angle_increment * np.arange(ranges.shape[0])
    front = ranges[(np.abs(ang) <= math.pi / 3) & np.isfinite(ranges)]
    front_min = float(front.min()) if front.size else math.inf
    ok = np.isfinite(ranges)
    x, y = ranges[ok] * np.cos(ang[ok]), ranges[ok] * np.sin(ang[ok])
    reach = f.cfg.robot_radius + 0.02
    ahead = (x > 0) & (np.abs(y) < reach)
    if not ahead.any():
        return front_min, math.inf
    travel = x[ahead] - np.sqrt(reach * reach - y[ahead] ** 2)
    return front_min, math.sqrt(2.0 * f.cfg.decel * max(float(travel.min()) - f.cfg.brake_margin, 0.0))


@pytest.mark.parametrize("amin,ainc,n", [(-math.pi / 2 + math.pi / 720, math.pi / 360, 360),
                                         (-math.pi / 2, math.pi / 360, 360),   # a beam at exactly 0 rad
                                         (math.pi, -2 * math.pi / 90, 90)])    # reversed, all round
def test_cached_beam_geometry_and_the_open_space_shortcut_give_the_same_caps(amin, ainc, n):
    f = WaypointFollower(PIDController(), FollowerConfig())
    rng = np.random.default_rng(4)
    with np.errstate(all="raise"):  # and no warning from an inf or NaN range
        for i in range(300):
            near = (0.1, 0.3, 0.5, 0.8)[i % 4]  # from cluttered to open (the shortcut's case)
            r = rng.uniform(near, 6.0, n).astype(np.float32)
            for value, share in ((np.inf, 0.2), (np.nan, 0.05), (-np.inf, 0.02), (-1.0, 0.02 * (i % 2))):
                r[rng.random(n) < share * rng.random()] = value
            s = LaserScan(stamp=0.0, seq=0, angle_min=amin, angle_max=amin + (n - 1) * ainc, angle_increment=ainc,
                          range_min=0.0, range_max=10.0, ranges=r)
            front, braking = _reference_caps(f, s, r)
            assert (f._front_min(s, r), f._braking_speed(s, r)) == (front, braking)
            for v in (-0.1, 0.0, 0.1, 0.3, 0.5, 0.9, math.inf, math.nan):
                ref = 0.0 if front < f.cfg.safety_min else min(v, braking)
                got = f._safety_cap(s, r, v)
                assert got == ref or (math.isnan(got) and math.isnan(ref))


def test_every_learned_controller_still_loads_and_acts():
    rng = np.random.default_rng(5)
    from services.local_controller.core import ControlInput

    for name in ("oddpg", "oddpg-actor", "ddpg", "dqn"):
        c = make_controller(name)
        v, w = c.act(ControlInput.from_obs(_obs(rng, 1)[0]))
        assert 0.0 <= v <= 0.5 and -1.0 <= w <= 1.0
