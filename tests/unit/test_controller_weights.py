"""The shipped weights: present, small, loadable by name, with a card, and networks whose own output
(before the controller's clip_command) is within the robot's limits."""

from __future__ import annotations

import numpy as np
import torch

from common.rl.ddpg import DDPG
from common.rl.io import read_metadata
from services.local_controller.core import V_LIMITS, W_LIMITS, ControlInput, default_weights, make_controller
from services.local_controller.oddpg import ODDPGController

LOW, HIGH = np.array([V_LIMITS[0], W_LIMITS[0]]), np.array([V_LIMITS[1], W_LIMITS[1]])


def _states(n: int = 512, seed: int = 0) -> np.ndarray:
    """States across the range the network can meet: laser bins in [0, 1] (walls touching to nothing
    within 10 m), v and w over the robot's limits, targets up to 12 m in any direction; plus the
    corners (all bins 0 or 1) that drive a network hardest."""
    rng = np.random.default_rng(seed)
    obs = rng.random((n, 124)).astype(np.float32)
    obs[:, -4] = rng.uniform(*V_LIMITS, n)
    obs[:, -3] = rng.uniform(*W_LIMITS, n)
    obs[:, -2:] = rng.uniform(-12.0, 12.0, (n, 2))
    obs[:8, :-4] = [[0.0], [1.0]] * 4
    return obs


def test_shipped_oddpg_weights_load_and_act():
    path = default_weights("oddpg")
    assert path.is_file() and path.stat().st_size < 1_000_000
    assert (path.parent / "MODEL_CARD_oddpg.md").is_file()
    meta = read_metadata(path)
    assert meta["algo"] == "oddpg" and meta["obs_dim"] == 124
    ctrl = make_controller("oddpg")
    ctrl.reset()
    obs = np.ones(124, np.float32)
    obs[-4:] = [0.0, 0.0, 3.0, 0.5]
    inp = ControlInput.from_obs(obs)
    raw = ctrl.act_obs(inp.obs, inp.target, inp.dt)  # the executed action, before clip_command
    assert np.all(raw >= LOW - 1e-6) and np.all(raw <= HIGH + 1e-6)
    ctrl.reset()  # the PID has memory: the same first step again
    assert ctrl.act(inp) == (float(raw[0]), float(raw[1]))  # so clip_command changed nothing
    assert raw[0] > 0.05  # open space, target ahead: it drives


def test_every_shipped_weights_file_is_small_has_a_card_and_its_network_stays_within_limits():
    weights = sorted(default_weights("oddpg").parent.glob("*.safetensors"))
    assert {"oddpg.safetensors", "oddpg_movers.safetensors", "oddpg_nobc.safetensors", "ddpg.safetensors",
            "dqn.safetensors"} <= {p.name for p in weights}
    obs = _states()
    for path in weights:
        assert path.stat().st_size < 1_000_000, path
        assert (path.parent / f"MODEL_CARD_{path.stem}.md").is_file(), path
        meta = read_metadata(path)
        algo = meta["algo"]
        make_controller(algo, path)  # loads by its registry name
        if algo == "dqn":
            grid = np.asarray(meta["grid"])  # the commands the argmax picks from
            assert np.all(grid >= LOW) and np.all(grid <= HIGH), path
            continue
        # the actor's tanh output is scaled to the file's act_low..act_high: those must be the robot's limits
        np.testing.assert_array_equal(meta["act_low"], LOW, err_msg=str(path))
        np.testing.assert_array_equal(meta["act_high"], HIGH, err_msg=str(path))
        agent = DDPG.load(path)
        with torch.no_grad():
            a_n = agent.actor(torch.from_numpy(obs)).numpy()
        assert np.all(np.abs(a_n) <= 1.0), path  # the network's own output, before any scaling
        raw = agent.act(obs)  # in robot units, before clip_command
        assert np.all(raw >= LOW - 1e-6) and np.all(raw <= HIGH + 1e-6), (path, raw.min(0), raw.max(0))
        if algo == "oddpg":  # the whole controller's choice (the actor's or the PID's), before clip_command
            ctrl = ODDPGController.from_file(path)
            for o in obs[:64]:
                inp = ControlInput.from_obs(o)
                a = ctrl.act_obs(inp.obs, inp.target, inp.dt)
                assert np.all(a >= LOW - 1e-6) and np.all(a <= HIGH + 1e-6), (path, a)
