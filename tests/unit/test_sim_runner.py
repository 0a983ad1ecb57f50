"""SimRunner: the node's schedule without zenoh (rates, watchdog, lockstep)."""

from __future__ import annotations

import pytest

from common.messages import LaserScan, Odometry
from services.sim.core import ClockConfig, SimCore, SimRunner
from services.sim.scripted import script


@pytest.fixture
def runner():
    core = SimCore("empty")
    yield SimRunner(core)
    core.close()


def test_rates_odom_20hz_scan_10hz(runner):
    out = runner.reset(seed=0)
    assert [type(m) for _, m in out] == [Odometry, LaserScan] and out[1][1].seq == 0
    msgs = [m for _ in range(10) for _, m in runner.tick()]
    odom = [m.stamp for m in msgs if isinstance(m, Odometry)]
    scans = [(m.stamp, m.seq) for m in msgs if isinstance(m, LaserScan)]
    assert odom == pytest.approx([0.05 * k for k in range(1, 11)])
    assert scans == [(pytest.approx(0.1 * k), k) for k in range(1, 6)]
    assert odom[-1] == 0.5  # integer-nanosecond clock: no drift in the stamps


def test_watchdog_stops_the_robot_after_a_quarter_second_of_sim_time(runner):
    runner.reset(seed=0)
    runner.command("r0", 0.5, 0.0)
    st = runner.core.state()
    for k in range(1, 6):  # 0.25 s: the command is still valid in every one of these ticks
        runner.tick()
        assert st.cmd_v == 0.5, k
    runner.tick()  # now 0.25 s without a command: the target becomes 0 and the robot brakes
    assert st.cmd_v == 0.0 and st.braking and runner.watchdog_stops["r0"] == 1
    for _ in range(20):
        runner.tick()
    assert st.v == 0.0 and st.x > 0.02
    # a fresh command restarts it, and renewing it in time keeps it going
    for _ in range(30):
        runner.command("r0", 0.3, 0.0)
        runner.tick()
        runner.tick()
    assert st.v == pytest.approx(0.3) and runner.watchdog_stops["r0"] == 1


def test_watchdog_is_configurable():
    core = SimCore("empty")
    r = SimRunner(core, ClockConfig(watchdog=0.2))
    r.reset(seed=0)
    r.command("r0", 0.5, 0.5)
    for _ in range(4):  # it drives for exactly 0.2 s of sim time
        r.tick()
    assert core.state().cmd_v == 0.5
    r.tick()
    assert core.state().cmd_v == 0.0
    core.close()
    with pytest.raises(ValueError):
        _ = ClockConfig(odom_rate=20.0, scan_rate=7.0).ticks_per_scan


def test_lockstep_is_one_control_period_and_deterministic():
    def run(seed):
        core = SimCore("arena_dynamic", seed=seed)
        r = SimRunner(core)
        out = r.reset(seed=seed)
        for i in range(30):
            step = r.lockstep({"r0": script(i)})
            assert [type(m) for _, m in step] == [Odometry, Odometry, LaserScan]
            assert step[-1][1].seq == i + 1
            out += step
        core.close()
        return out

    a, b = run(4), run(4)
    assert [m for _, m in a] == [m for _, m in b]
    assert [m for _, m in a if isinstance(m, LaserScan)] != [m for _, m in run(5) if isinstance(m, LaserScan)]
