"""The sim's command mux over real zenoh in lockstep: a controller answers every scan (spin right),
teleop Twists (spin left) replace its answers while they come, and 0.5 s of wall time after the last
one the controller's answers drive again; the sim keeps stepping on the controller's answers."""

from __future__ import annotations

import threading
import time

import pytest

from common.messages import LaserScan, Odometry, Twist
from common.transport import Publisher, QoS, Subscriber, ZenohOptions, open_session
from services.sim.node import SimNode, SimNodeConfig


def test_lockstep_teleop_replaces_the_controllers_answers_then_hands_back(rendezvous, keys, ns):
    client = open_session(ZenohOptions(listen=(rendezvous,)))
    sim = SimNode("open8x8", ("r0",), SimNodeConfig(clock="lockstep"), ZenohOptions(), ns)
    threading.Thread(target=sim.run, daemon=True).start()
    pub = Publisher(client, keys.cmd_vel, Twist, QoS.EXPERIENCE)
    odoms: list[tuple[float, Odometry]] = []
    answered = [0]

    def on_scan(scan: LaserScan, _k):  # the controller: one answer per scan (a worker thread, not zenoh's)
        pub.put(Twist(stamp=scan.stamp, v=0.0, w=-0.8, seq=scan.seq, source="pid"))
        answered[0] += 1

    subs = [Subscriber(client, keys.laser_scan, LaserScan, on_scan, QoS.EXPERIENCE),
            Subscriber(client, keys.odom, Odometry, lambda m, _k: odoms.append((time.monotonic(), m)), QoS.EXPERIENCE)]
    tele = Publisher(client, keys.cmd_vel, Twist, QoS.COMMAND)

    def mean_w(t0, t1):
        ws = [m.w for t, m in list(odoms) if t0 <= t <= t1]
        assert ws, "no odometry in the window"
        return sum(ws) / len(ws)

    try:
        end = time.monotonic() + 30
        while not (odoms and odoms[-1][1].w < -0.7) and time.monotonic() < end:
            time.sleep(0.05)
        assert odoms and odoms[-1][1].w < -0.7  # the controller drives
        t_on = time.monotonic()
        while time.monotonic() < t_on + 2.0:  # teleop, 10 Hz, seq -1 as agv teleop sends
            tele.put(Twist(stamp=0.0, v=0.0, w=0.5, seq=-1, source="teleop"))
            time.sleep(0.1)
        t_off = time.monotonic()
        assert mean_w(t_on + 1.0, t_off) == pytest.approx(0.5, abs=0.1)
        steps = answered[0]
        time.sleep(2.0)
        assert mean_w(t_off + 1.2, t_off + 2.0) == pytest.approx(-0.8, abs=0.1)  # handed back
        assert answered[0] > steps and sim.mux.overridden > 0
        assert sim.stale_cmds == 0  # teleop Twists are not counted as stale answers
    finally:
        sim.node.stop_event.set()
        time.sleep(0.3)
        for s in subs:
            s.close()
        sim.close()
        client.close()
