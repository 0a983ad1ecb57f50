"""agv teleop's core (bindings, limits, dead man), its key decoder, and the sim's command mux."""

from __future__ import annotations

import pytest

from services.sim.mux import CommandMux
from services.teleop.core import QUIT, KeyDecoder, TeleopConfig, TeleopCore, TeleopLimits


def test_bindings_are_teleop_twist_keyboards_within_the_robots_limits():
    core = TeleopCore()  # speed 0.25 m/s, turn 0.5 rad/s: half the limits
    assert core.key("i", 0.0).__dict__ == {"v": 0.25, "w": 0.0, "reason": "key"}
    assert (core.key("u", 0.0).v, core.key("u", 0.0).w) == (0.25, 0.5)
    assert (core.key("o", 0.0).v, core.key("o", 0.0).w) == (0.25, -0.5)
    assert (core.key("j", 0.0).v, core.key("j", 0.0).w) == (0.0, 0.5)
    assert (core.key("l", 0.0).v, core.key("l", 0.0).w) == (0.0, -0.5)
    # backward keys: the vehicle drives forward only (v_min 0), so they turn or stop
    assert (core.key(",", 0.0).v, core.key(",", 0.0).w) == (0.0, 0.0)
    assert (core.key(".", 0.0).v, core.key(".", 0.0).w) == (0.0, 0.5)
    assert (core.key("m", 0.0).v, core.key("m", 0.0).w) == (0.0, -0.5)
    assert (core.key("up", 0.0).v, core.key("left", 0.0).w) == (0.25, 0.5)
    for stop in ("k", " "):
        core.key("i", 0.0)
        assert (core.key(stop, 0.0).v, core.key(stop, 0.0).w) == (0.0, 0.0)
    assert core.key("?", 0.0) is None  # not bound: nothing sent
    back = TeleopCore(TeleopConfig(TeleopLimits(v_min=-0.2)))
    assert back.key(",", 0.0).v == pytest.approx(-0.2)  # a robot that reverses: clipped to its v_min


def test_speed_keys_scale_and_stop_at_the_limits():
    core = TeleopCore()
    core.key("u", 0.0)
    c = core.key("q", 0.0)  # x1.1 both, the motion stays
    assert (c.v, c.w) == pytest.approx((0.275, 0.55))
    c = core.key("x", 0.0)  # speed only x0.9
    assert (c.v, c.w) == pytest.approx((0.2475, 0.55))
    for _ in range(50):
        c = core.key("q", 0.0)
    assert (c.v, c.w) == (0.5, 1.0)  # never beyond v_max, w_max
    for _ in range(3):
        c = core.key("c", 0.0)
    assert c.w == pytest.approx(0.729)


def test_dead_man_repeats_while_keys_come_then_one_zero_and_silence():
    core = TeleopCore(TeleopConfig(timeout=0.5, period=0.1))
    assert core.tick(0.0) is None  # nothing before a key
    core.key("i", 1.0)
    assert core.tick(1.05) is None  # within the period
    r = core.tick(1.1)
    assert (r.v, r.reason) == (0.25, "repeat")
    assert core.tick(1.2).reason == "repeat"
    core.key("i", 1.25)  # another key: the dead man starts again
    assert core.tick(1.7).reason == "repeat"  # 0.45 s after it: still driving
    z = core.tick(1.75)
    assert (z.v, z.w, z.reason) == (0.0, 0.0, "timeout")
    assert [core.tick(t) for t in (1.8, 2.0, 5.0)] == [None, None, None]
    c = core.key("j", 6.0)  # the next key drives again, from a stop
    assert (c.v, c.w) == (0.0, 0.5)
    assert core.next_due(6.0) == pytest.approx(0.1)


def test_key_decoder_reads_chars_arrows_and_split_sequences():
    d = KeyDecoder()
    assert d.feed(b"iJ k") == ["i", "j", " ", "k"]
    assert d.feed(b"\x1b[A\x1b[B\x1bOC\x1b[D") == ["up", "down", "right", "left"]
    assert d.feed(b"\x1b[") == []  # the rest comes in the next read
    assert d.feed(b"Ai") == ["up", "i"]
    assert d.feed(b"\x1bxi") == ["x", "i"]  # a lone ESC is dropped
    assert d.feed(b"\x03") == [QUIT] and d.feed(b"\x04") == [QUIT]
    assert d.feed(b"\xff,") == [","]


def test_bad_limits_and_timeouts_are_refused():
    with pytest.raises(ValueError, match="v-max"):
        TeleopLimits(v_max=0.0)
    with pytest.raises(ValueError, match="timeout"):
        TeleopConfig(timeout=0.0)
    with pytest.raises(ValueError, match="finite"):
        TeleopLimits(w_max=float("nan"))


def test_mux_teleop_takes_over_and_hands_back_after_the_hold():
    mux = CommandMux(hold=0.5)
    assert mux.offer("r0", "pid", 0.3, 0.0, 0.0)  # no teleop: the controller drives
    assert mux.offer("r0", "teleop", 0.0, 0.5, 1.0)
    assert not mux.offer("r0", "pid", 0.3, 0.0, 1.2)  # held by teleop: dropped
    assert mux.offer("r1", "pid", 0.3, 0.0, 1.2)  # another robot is not
    assert mux.select("r0", (0.3, 0.0), 1.4) == (0.0, 0.5)  # lockstep: the teleop command steps
    assert mux.overridden == 2
    assert mux.offer("r0", "pid", 0.3, 0.0, 1.51)  # 0.5 s after the last teleop Twist: handed back
    assert mux.select("r0", (0.3, 0.0), 1.6) == (0.3, 0.0)
    assert not mux.active("r0", 1.6)
    with pytest.raises(ValueError):
        CommandMux(hold=0.0)
