"""The sim's watchdog over sim time (issue 16, deliverable 5): after the last command the robot is at
rest (odometry v = 0 and w = 0) within 0.5 s of sim time, whatever it was doing. Was 0.9 s / 0.26 m."""

from __future__ import annotations

import pytest

from common.messages import Odometry
from services.sim.core import ClockConfig, SimCore, SimRunner

# a command is applied at the first tick after it arrives: up to one tick (0.05 s) after it was sent
TICK = ClockConfig().tick
PROMISE = 0.5


@pytest.fixture
def runner():
    core = SimCore("empty")
    yield SimRunner(core)
    core.close()


def _silence(runner: SimRunner, seconds: float = 2.0) -> tuple[float, float]:
    """Tick with no command; return (sim s from the last command to the first odometry at rest, metres)."""
    t_cmd = runner.last_cmd_t["r0"]
    st = runner.core.state()
    x0, y0 = st.x, st.y
    rest = None
    for _ in range(int(round(seconds / TICK))):
        odom = [m for _, m in runner.tick() if isinstance(m, Odometry)][0]
        if rest is None and odom.v == 0.0 and odom.w == 0.0:
            rest = odom.stamp - t_cmd
        if rest is not None:
            assert odom.v == 0.0 and odom.w == 0.0  # and it stays at rest
    assert rest is not None
    return rest, ((st.x - x0) ** 2 + (st.y - y0) ** 2) ** 0.5


@pytest.mark.parametrize("v, w", [(0.5, 0.0), (0.5, 1.0), (0.0, -1.0), (0.3, 0.4)])
def test_at_rest_within_half_a_second_after_the_last_command(runner, v, w):
    runner.reset(seed=0)
    for _ in range(20):  # 1 s of commands at 20 Hz: full speed reached
        runner.command("r0", v, w)
        runner.tick()
    st = runner.core.state()
    assert st.v == pytest.approx(v) and st.w == pytest.approx(w)
    rest, moved = _silence(runner)
    assert rest + TICK <= PROMISE + 1e-9, rest  # counted from when it was sent, one tick earlier
    assert moved < 0.5 * 0.3  # 0.26 m before


def test_a_last_command_of_zero_at_full_speed_also_ends_at_rest_in_time(runner):
    """The drive's own deceleration (1 m/s^2) would need 0.5 s from v_max: the watchdog brakes too."""
    runner.reset(seed=0)
    for _ in range(20):
        runner.command("r0", 0.5, 1.0)
        runner.tick()
    runner.command("r0", 0.0, 0.0)
    rest, _ = _silence(runner)
    assert rest + TICK <= PROMISE + 1e-9, rest


def test_commands_in_time_are_never_braked(runner):
    """Commands every 0.2 s of sim time (two of the controller's 10 Hz answers lost): no stop."""
    runner.reset(seed=0)
    for _ in range(30):
        runner.command("r0", 0.4, 0.0)
        for _ in range(4):
            runner.tick()
    assert runner.watchdog_stops["r0"] == 0 and runner.core.state().v == pytest.approx(0.4)
