"""The shipped ODDPG weights: present, small, loadable by name, and acting within the robot limits."""

from __future__ import annotations

import numpy as np

from common.rl.io import read_metadata
from services.local_controller.core import ControlInput, default_weights, make_controller


def test_shipped_oddpg_weights_load_and_act():
    path = default_weights("oddpg")
    assert path.is_file() and path.stat().st_size < 1_000_000
    assert (path.parent / "MODEL_CARD_oddpg.md").is_file()
    meta = read_metadata(path)
    assert meta["algo"] == "oddpg" and meta["obs_dim"] == 124
    ctrl = make_controller("oddpg")
    obs = np.ones(124, np.float32)
    obs[-4:] = [0.0, 0.0, 3.0, 0.5]
    v, w = ctrl.act(ControlInput.from_obs(obs))
    assert 0.0 <= v <= 0.5 and -1.0 <= w <= 1.0
    assert v > 0.05  # open space, target ahead: it drives


def test_every_shipped_weights_file_is_small_has_a_card_and_loads():
    weights = sorted(default_weights("oddpg").parent.glob("*.safetensors"))
    assert {"oddpg.safetensors", "oddpg_movers.safetensors", "oddpg_nobc.safetensors"} <= {p.name for p in weights}
    for path in weights:
        assert path.stat().st_size < 1_000_000, path
        assert (path.parent / f"MODEL_CARD_{path.stem}.md").is_file(), path
        algo = read_metadata(path)["algo"]
        ctrl = make_controller(algo, path)
        v, w = ctrl.act(ControlInput.from_obs(np.ones(124, np.float32)))
        assert 0.0 <= v <= 0.5 and -1.0 <= w <= 1.0, path
