"""Who acted: oddpg-actor is ODDPG's actor alone; every controller says who decided its command; the
follower marks what it changed; pid_share / override_share pooled over executed commands."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from common.rl.ddpg import DDPG, DDPGConfig
from services.local_controller.core import CommandTally, ControlInput, clip_command, make_controller
from services.local_controller.follower import FollowerConfig, WaypointFollower
from services.local_controller.oddpg import ODDPG, ODDPGConfig
from services.local_controller.pid import PIDController
from services.stack.metrics import EpisodeResult, summarize
from services.trainer.evaluate import EvalResult
from tests.unit.test_controller_follower import Kinematic, path, scan

LEFT, RIGHT = (0.0, 2.0), (0.0, -2.0)  # targets in the vehicle frame: the PID turns w = +1 / -1


def _weights_whose_critic_prefers_turning_left(tmp_path) -> str:
    """ODDPG weights with a random actor and a critic Q(s, a) = 5 + a_w: the Q-filter hands control
    to the PID exactly when the PID turns left harder than the actor does."""
    torch.manual_seed(0)
    rule = ODDPG(124, 2, [0.0, -1.0], [0.5, 1.0], ODDPGConfig(ddpg=DDPGConfig(hidden=(8,))))
    with torch.no_grad():
        for p in rule.ddpg.critic.parameters():
            p.zero_()
        first, last = rule.ddpg.critic.net[0], rule.ddpg.critic.net[-1]
        first.weight[0, 125] = 1.0  # input 124 + 1: the action's w
        first.bias[0] = 5.0
        last.weight[0, 0] = 1.0
    p = tmp_path / "oddpg.safetensors"
    rule.save(p)
    return str(p)


def _inp(rng, target) -> ControlInput:
    obs = rng.random(124).astype(np.float32)
    obs[-2:] = target  # target_scale 1: ControlInput.from_obs reads the target from here
    return ControlInput.from_obs(obs)


def test_oddpg_actor_is_exactly_the_actor_of_the_same_weights_and_never_the_pid(tmp_path):
    w = _weights_whose_critic_prefers_turning_left(tmp_path)
    oddpg, alone = make_controller("oddpg", w), make_controller("oddpg-actor", w)
    actor = DDPG.load(w)
    rng = np.random.default_rng(1)
    for _ in range(10):
        inp = _inp(rng, LEFT)
        a = actor.act(inp.obs)
        cmd = alone.act(inp)
        # the controller's forward pass is numpy's (npmlp.py): torch's to float32 rounding, not bit for bit
        assert cmd == pytest.approx(clip_command(float(a[0]), float(a[1])), abs=1e-6)
        assert alone.last_source == "actor"
        # on the same state the full controller hands over to the PID (w = +1): the actor alone does not
        assert oddpg.act(inp)[1] == pytest.approx(1.0) and oddpg.last_source == "pid"
        assert abs(cmd[1] - 1.0) > 1e-3
    assert alone.name == "oddpg-actor" and make_controller("ddpg", w).name == "ddpg"


def test_oddpg_pid_share_by_hand(tmp_path):
    ctrl = make_controller("oddpg", _weights_whose_critic_prefers_turning_left(tmp_path))
    rng = np.random.default_rng(2)
    tally = CommandTally()
    sources = []
    for target in (LEFT, LEFT, RIGHT, LEFT):  # the PID turns left on 3 of 4: the critic takes it there
        ctrl.act(_inp(rng, target))
        sources.append(ctrl.last_source)
        tally.add(ctrl.last_source)
    assert sources == ["pid", "pid", "actor", "pid"]
    assert tally.commands == 4 and tally.pid_share == 0.75 and tally.override_share == 0.0


def test_every_controller_says_who_decided():
    rng = np.random.default_rng(3)
    for name, src in (("pid", "pid"), ("dwa", "planner"), ("ddpg", "actor"), ("dqn", "actor"),
                      ("oddpg-actor", "actor")):
        c = make_controller(name)
        c.act(_inp(rng, LEFT))
        assert c.last_source == src, name


def test_follower_twists_say_pid_override_or_follower_and_an_override_is_not_the_pids():
    f = WaypointFollower(PIDController(), FollowerConfig(risk_threshold=1000))
    robot = Kinematic()
    assert f.step(scan(0, 0.0), robot.odom()).twist.source == "follower"  # no path yet: the follower's stop
    f.set_path(path([[3.0, 0.0]]))
    clear = f.step(scan(1, 0.0), robot.odom()).twist
    assert clear.source == "pid" and clear.v > 0  # the PID's own command, unchanged
    near = np.full(360, 0.24, np.float32)  # under the safety minimum: the follower zeroes the PID's v
    stopped = f.step(scan(2, 0.0, near), robot.odom()).twist
    assert stopped.v == 0.0 and stopped.source == "override"
    tally = CommandTally()
    for tw in (clear, stopped):
        tally.add(tw.source)
    assert tally.pid_share == 0.5 and tally.override_share == 0.5


def _ep(commands: int, pid: float | None, override: float | None) -> EpisodeResult:
    return EpisodeResult("reached", 10.0, 3.0, 3.0, 0, 0.3, commands=commands, pid_share=pid, override_share=override)


def test_summarize_pools_the_shares_over_commands_not_episodes():
    # 10 commands at 50% PID and 30 at 0%: 5 of 40 commands (the mean of the episodes would be 25%);
    # an episode that executed nothing (no path at the start) weighs nothing
    s = summarize([_ep(10, 0.5, 0.1), _ep(30, 0.0, 0.2), _ep(0, None, None)])
    assert s["pid_share"] == pytest.approx(5 / 40) and s["override_share"] == pytest.approx(7 / 40)
    assert summarize([_ep(0, None, None)])["pid_share"] is None
    assert _ep(10, 0.5, 0.1).to_json()["pid_share"] == 0.5


def test_train_eval_summary_pools_pid_steps():
    res = EvalResult("oddpg", [{"outcome": "reached", "ret": 1.0, "steps": 10, "pid_steps": 5},
                               {"outcome": "timeout", "ret": 0.0, "steps": 30, "pid_steps": 0}])
    assert res.summary()["pid_share"] == pytest.approx(5 / 40)
    assert EvalResult("random", [{"outcome": "timeout", "ret": 0.0, "steps": 0}]).summary()["pid_share"] is None


@pytest.mark.parametrize("name, share", [("pid", 1.0), ("oddpg-actor", 0.0)])
def test_train_eval_counts_the_pid_in_the_env(name, share):
    from services.trainer.envs import make_env
    from services.trainer.evaluate import evaluate_named

    env = make_env("open8x8")
    try:
        res = evaluate_named(env, name, None, 1)
    finally:
        env.close()
    ep = res.episodes[0]
    assert ep["steps"] > 0 and ep["pid_steps"] == round(share * ep["steps"])
    assert res.summary()["pid_share"] == share and math.isfinite(res.summary()["mean_return"])


def test_distributed_tally_counts_each_executed_twist_once():
    from common.messages import Twist
    from services.stack.node import executed_tally

    tw = [Twist(0.0, 0.1, 0.0, 10, "pid"),
          Twist(0.1, 0.1, 0.0, 11, "actor"),
          Twist(0.1, 0.1, 0.0, 11, "actor"),      # a re-announced scan answered again: one command
          Twist(0.15, 0.0, 0.0, -1, ""),           # a watchdog stop answers no scan: not executed
          Twist(0.2, 0.0, 0.0, 12, "override"),
          Twist(0.3, 0.0, 0.0, 13, "follower")]    # answers the last scan (reached at 0.3): not executed
    t = executed_tally(tw, 0.0, 0.3)
    assert (t.commands, t.pid, t.override) == (3, 1, 1)
