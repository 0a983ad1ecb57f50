"""The sim node against hostile resets and a controller that dies (issue 16, deliverables 2 and 5).

- a reset whose start or goal lies outside the world is counted as rejected and answered with an
  error; the sim goes on and a sane reset still works;
- a cmd_vel at absurd speeds (1e308, beyond 100x the robot's limits) or with an absurd stamp is counted
  as rejected and dropped: the robot does not move, and a sane command still drives it;
- a real process drives the robot at full speed and is SIGKILLed: the odometry shows the robot at
  rest (v = 0, w = 0) within 0.5 s of sim time after the last command it sent.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest

from common.messages import Odometry, ResetRequest, Twist
from common.transport import Publisher, QueryError, request
from services.sim.node import SimNodeConfig
from tests.conftest import child_env
from tests.node.test_sim_node import Running, client, collect, wait_for  # noqa: F401 (the fixture)


def _wait_until_it_answers_resets(client, keys, timeout: float = 30.0) -> None:  # noqa: F811
    """A query sent before the sim's queryable is declared gets no reply at all (not an error): on a
    loaded machine the sim can take seconds to come up, so wait for a sane reset to be answered."""
    end = time.monotonic() + timeout
    while not request(client, keys.sim_reset, ResetRequest(seed=0), timeout=1.0):
        assert time.monotonic() < end, "the sim never answered a reset"


def test_resets_outside_the_world_are_counted_and_refused(client, keys, ns):  # noqa: F811
    sim = Running("empty", ["r0"], SimNodeConfig(clock="realtime", rtf=2.0), ns)
    try:
        _wait_until_it_answers_resets(client, keys)
        for req in (ResetRequest(goal=np.array([1e18, 0.0], np.float32)),
                    ResetRequest(start=np.array([3e38, 0.0, 0.0], np.float32)),
                    ResetRequest(start=np.array([0.0, -1e9], np.float32))):
            with pytest.raises(QueryError, match="outside the map"):
                request(client, keys.sim_reset, req)
        assert sim.node.node.stats.get(keys.sim_reset).rejected == 3
        odom = request(client, keys.sim_reset, ResetRequest(seed=1, goal=np.array([1.0, 1.0], np.float32)))[0]
        assert isinstance(odom, Odometry) and odom.stamp == 0.0
        assert sim.node.core.robots["r0"].goal == (1.0, 1.0)
        assert sim.thread.is_alive() and sim.node.node.loop_errors == 0
    finally:
        sim.stop()



def test_hostile_twists_are_counted_dropped_and_a_sane_one_still_drives(client, keys, ns):  # noqa: F811
    sim = Running("empty", ["r0"], SimNodeConfig(clock="realtime", rtf=2.0), ns)
    try:
        sub, odoms, cond = collect(client, keys.odom, Odometry)
        assert wait_for(cond, lambda: len(odoms) > 2)
        pub = Publisher(client, keys.cmd_vel, Twist)
        assert pub.wait_matched(10.0)
        evil = [Twist(stamp=1.0, v=1e308, w=0.0), Twist(stamp=1.0, v=-1e308, w=0.0), Twist(stamp=1.0, v=0.0, w=1e308),
                Twist(stamp=1.0, v=3e38, w=-3e38), Twist(stamp=1e300, v=0.3, w=0.0)]
        for tw in evil:
            pub.put(tw)
        stats = sim.node.node.stats.get(keys.cmd_vel)
        assert wait_for(cond, lambda: stats.rejected >= len(evil), timeout=30.0), (stats.received, stats.rejected)
        n = len(odoms)
        assert wait_for(cond, lambda: len(odoms) > n + 5)  # a few ticks later
        assert stats.rejected == len(evil)
        assert all(m.v == 0.0 and m.w == 0.0 and (m.x, m.y) == (odoms[0].x, odoms[0].y) for m in odoms), \
            "a hostile command moved the robot"
        pub.put(Twist(stamp=1.0, v=0.5, w=0.0))
        assert wait_for(cond, lambda: odoms[-1].v > 0.0)
        assert sim.thread.is_alive() and sim.node.node.loop_errors == 0
        sub.close()
    finally:
        sim.stop()

DRIVER = textwrap.dedent("""
    import sys, time
    from common.keys import Keys
    from common.messages import Twist
    from common.transport import Publisher, ZenohOptions, open_session
    s = open_session(ZenohOptions(connect=(sys.argv[1],)))
    pub = Publisher(s, Keys(sys.argv[2], "r0").cmd_vel, Twist)
    print("up", flush=True)
    while True:  # a controller at full speed, turning, until it is killed
        pub.put(Twist(stamp=0.0, v=0.5, w=0.5, seq=-1))
        time.sleep(0.05)
""")


def test_robot_is_at_rest_within_half_a_second_of_sim_time_after_its_driver_is_killed(client, keys, ns,  # noqa: F811
                                                                                       rendezvous):
    sim = Running("empty", ["r0"], SimNodeConfig(clock="realtime", rtf=1.0), ns)
    proc = subprocess.Popen([sys.executable, "-c", DRIVER, rendezvous, ns], env=child_env(rendezvous),
                            stdout=subprocess.PIPE, text=True, start_new_session=True)
    try:
        sub, odoms, cond = collect(client, keys.odom, Odometry)
        assert proc.stdout.readline().strip() == "up"
        # full speed (0.5 m/s, 0.5 rad/s) for a while
        assert wait_for(cond, lambda: odoms and odoms[-1].v >= 0.5 - 1e-9 and odoms[-1].w >= 0.5 - 1e-9,
                        timeout=20.0)
        time.sleep(0.3)
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(5)
        assert wait_for(cond, lambda: odoms[-1].v == 0.0 and odoms[-1].w == 0.0, timeout=10.0)
        t_cmd = sim.node.runner.last_cmd_t["r0"]  # sim time the last command was applied
        rest = next(m for m in odoms if m.stamp > t_cmd and m.v == 0.0 and m.w == 0.0)
        at_cmd = min((m for m in odoms if m.stamp >= t_cmd), key=lambda m: m.stamp)
        # applied at most one tick (0.05 s) after it was sent: 0.45 s after applying is 0.5 s after sending
        assert rest.stamp - t_cmd <= 0.45 + 1e-6, (rest.stamp, t_cmd)
        assert np.hypot(rest.x - at_cmd.x, rest.y - at_cmd.y) < 0.2  # 0.26 m before
        assert sim.node.runner.watchdog_stops["r0"] == 1
        sub.close()
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
        sim.stop()
