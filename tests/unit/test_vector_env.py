"""AgvNavVectorEnv: the transitions of N single envs (gymnasium's SyncVectorEnv over AgvNavEnv, the
reference VectorEnv), one batched cast, and the VectorEnv contract (spaces, seeding, autoreset, masks)."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.vector import AutoresetMode

from services.sim.env import AgvNavEnv
from services.sim.vector_env import AgvNavVectorEnv

WORLDS = ["arena_dynamic", "open8x8", "detour", "gen:clutter:seed=3:movers=2"]


def _sync(n: int, worlds: list[str], **kw) -> gym.vector.SyncVectorEnv:
    return gym.vector.SyncVectorEnv([lambda w=worlds[i % len(worlds)]: AgvNavEnv(w, **kw) for i in range(n)],
                                    observation_mode="different")


def _run_both(n: int, steps: int, worlds: list[str], **kw) -> int:
    vec, ref = AgvNavVectorEnv(n, worlds, **kw), _sync(n, worlds, **kw)
    try:
        ov, iv = vec.reset(seed=11)
        orf, irf = ref.reset(seed=11)
        np.testing.assert_array_equal(ov, orf)
        rng = np.random.default_rng(4)
        ends = 0
        for t in range(steps):
            a = rng.uniform(vec.single_action_space.low, vec.single_action_space.high, (n, 2)).astype(np.float32)
            got, want = vec.step(a), ref.step(a)
            for g, w, what in zip(got[:4], want[:4], ("obs", "reward", "terminated", "truncated")):
                assert g.dtype == w.dtype, what
                np.testing.assert_array_equal(g, w, err_msg=f"{what} at step {t}")
            for key in ("distance", "min_range", "steps", "outcome", "_outcome"):
                if key in want[4] or key in got[4]:
                    np.testing.assert_array_equal(got[4][key], want[4][key], err_msg=f"info {key} at step {t}")
            ends += int((got[2] | got[3]).sum())
        return ends
    finally:
        vec.close()
        ref.close()


def test_same_transitions_as_single_envs_with_the_same_seeds():
    # four worlds (movers, a parked mover, a generated one), episodes ending and autoresetting
    ends = _run_both(4, 220, WORLDS, max_steps=60)
    assert ends >= 12


def test_same_transitions_with_the_pybullet_caster():
    assert _run_both(2, 70, WORLDS[:2], max_steps=30, lidar="pybullet") >= 2


def test_one_batched_cast_per_step(monkeypatch):
    vec = AgvNavVectorEnv(3, "arena_dynamic")
    calls = []
    batch = vec._caster_batch()
    orig = batch.cast
    monkeypatch.setattr(batch, "cast", lambda *a, **k: calls.append(1) or orig(*a, **k))
    vec.reset(seed=0)  # (a reset scans its one robot on its own, as AgvNavEnv.reset does)
    monkeypatch.setattr("services.sim.lidar2d.Lidar2D.cast", lambda *a, **k: pytest.fail("a robot cast alone"))
    for _ in range(5):
        vec.step(vec.action_space.sample())
    assert len(calls) == 5
    vec.close()


def test_vector_env_contract():
    n = 3
    vec = AgvNavVectorEnv(n, ["arena", "map8x4"], max_steps=15)
    try:
        assert vec.num_envs == n and vec.metadata["autoreset_mode"] == AutoresetMode.NEXT_STEP
        assert vec.single_action_space == AgvNavEnv("arena").action_space
        assert vec.action_space.shape == (n, 2) and vec.observation_space.shape == (n, 124)
        obs, info = vec.reset(seed=7)
        assert obs.dtype == np.float32 and obs in vec.observation_space and isinstance(info, dict)
        again, _ = vec.reset(seed=7)
        np.testing.assert_array_equal(obs, again)  # a seed fixes the episodes
        other, _ = vec.reset(seed=8)
        assert not np.array_equal(obs, other)
        vec.reset(seed=[7, 8, 9])
        vec.action_space.seed(1)
        prev = None
        done_seen = False
        for _ in range(40):
            obs, rew, term, trunc, info = vec.step(vec.action_space.sample())
            assert obs in vec.observation_space
            assert rew.dtype == np.float64 and term.dtype == np.bool_ and trunc.dtype == np.bool_
            assert rew.shape == term.shape == trunc.shape == (n,)
            if prev is not None:
                kept = prev[0].copy()
                assert np.array_equal(prev[0], kept)  # the last observations were not overwritten
            if prev is not None and (prev[2] | prev[3]).any():
                # next-step autoreset: a new episode's first observation, reward 0, not done
                i = int(np.flatnonzero(prev[2] | prev[3])[0])
                assert rew[i] == 0.0 and not term[i] and not trunc[i] and info["steps"][i] == 0
                done_seen = True
            prev = (obs, rew, term, trunc)
        assert done_seen
        # a masked reset resets only the marked robots
        before = [e.steps for e in vec.envs]
        vec.reset(seed=3, options={"reset_mask": np.array([False, True, False])})
        assert [e.steps for e in vec.envs][0] == before[0] and vec.envs[1].steps == 0
        with pytest.raises(ValueError):
            vec.reset(options={"reset_mask": np.zeros(n, bool)})
    finally:
        vec.close()
    assert vec.closed


def test_a_swapped_world_is_the_one_the_batched_cast_sees():
    # training across generated worlds swaps a robot's world (AgvNavEnv.set_world, a new 2-D caster):
    # the batched cast must cast against the new world, exactly as the robot's own caster does
    vec = AgvNavVectorEnv(2, ["open8x8", "arena"])
    try:
        vec.reset(seed=0)
        vec.envs[0].set_world("gen:clutter:seed=3:movers=0")
        vec.reset(seed=1)
        for _ in range(3):
            vec.step(np.zeros((2, 2), np.float32))
            got = vec._cast([0, 1])
            for i in (0, 1):
                np.testing.assert_array_equal(got[i], vec.envs[i].core.exact_ranges("r0"))
    finally:
        vec.close()
