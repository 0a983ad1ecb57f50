"""The sim node over real zenoh sessions on loopback: map, reset, cmd_vel, watchdog, lockstep."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from common.messages import LaserScan, OccupancyGrid, Odometry, ResetRequest, Twist
from common.transport import Publisher, QoS, QueryError, Subscriber, ZenohOptions, open_session, request
from services.sim.node import SimNode, SimNodeConfig


class Running:
    """A SimNode on its own thread (the loop) while the test talks to it over zenoh."""

    def __init__(self, world, robots, cfg, ns):
        self.node = SimNode(world, robots, cfg, ZenohOptions(), ns)
        self.thread = threading.Thread(target=self.node.run, daemon=True)
        self.thread.start()

    def stop(self):
        self.node.node.stop_event.set()
        self.thread.join(5)
        self.node.close()


@pytest.fixture
def client(rendezvous):
    s = open_session(ZenohOptions(listen=(rendezvous,)))
    yield s
    s.close()


def collect(session, key, msg_type):
    box, cond = [], threading.Condition()

    def on(m, _k):
        with cond:
            box.append(m)
            cond.notify_all()

    sub = Subscriber(session, key, msg_type, on, QoS.COMMAND)
    return sub, box, cond


def wait_for(cond, pred, timeout=5.0):
    end = time.monotonic() + timeout
    with cond:
        while not pred():
            left = end - time.monotonic()
            if left <= 0:
                return False
            cond.wait(left)
    return True


def test_map_is_latched_and_reset_replies_odom_and_scan(client, keys, ns):
    sim = Running("map8x4", ["r0"], SimNodeConfig(clock="realtime", rtf=2.0), ns)
    try:
        time.sleep(0.5)  # the map was published before this subscriber existed
        box, ev = [], threading.Event()
        sub = Subscriber(client, keys.map, OccupancyGrid, lambda m, k: (box.append(m), ev.set()), fetch_latest=True)
        assert ev.wait(5.0)
        m = box[0]
        assert (m.width, m.height, m.resolution, m.origin_x, m.origin_y) == (160, 80, 0.05, -1.0, -2.0)
        assert m.data.dtype == np.int8 and (m.data == 100).any()
        sub.close()
        reply = request(client, keys.sim_reset, ResetRequest(seed=3, start=np.array([0.5, 1.0, 1.0], np.float32)))
        odom, scan = reply
        assert isinstance(odom, Odometry) and isinstance(scan, LaserScan)
        assert odom.stamp == 0.0 and (odom.x, odom.y) == pytest.approx((0.5, 1.0)) and scan.ranges.shape == (360,)
        assert request(client, keys.sim_reset)[0].stamp == 0.0  # an empty payload resets too
        with pytest.raises(QueryError, match="inside an obstacle"):
            request(client, keys.sim_reset, ResetRequest(start=np.array([1.5, 0.0], np.float32)))
        with pytest.raises(QueryError):
            request(client, keys.sim_reset, b"\x01garbage")
    finally:
        sim.stop()


def test_cmd_vel_drives_and_watchdog_stops(client, keys, ns):
    sim = Running("empty", ["r0"], SimNodeConfig(clock="realtime", rtf=4.0), ns)
    try:
        sub, odoms, cond = collect(client, keys.odom, Odometry)
        assert wait_for(cond, lambda: len(odoms) > 2)
        pub = Publisher(client, keys.cmd_vel, Twist)
        client.put(keys.cmd_vel, b"not msgpack")  # malformed: counted and dropped, the node goes on
        pub.put(Twist(stamp=0.0, v=0.5, w=0.0))
        assert wait_for(cond, lambda: odoms[-1].v > 0.0)
        t_start = next(m.stamp for m in odoms if m.v > 0)
        # no further command: 0.25 s of sim time later the robot is told to stop and brakes to 0
        assert wait_for(cond, lambda: odoms[-1].v == 0.0 and odoms[-1].x > 0.0, timeout=10.0)
        moving = [m for m in odoms if m.v > 0]
        assert moving[-1].stamp - t_start == pytest.approx(0.25, abs=0.11)  # 0.25 s drive + braking (0.1 s)
        assert max(m.v for m in odoms) == pytest.approx(0.25, abs=0.06)
        assert sim.node.runner.watchdog_stops["r0"] == 1
        assert sim.node.node.stats.get(keys.cmd_vel).rejected == 1
        sub.close()
    finally:
        sim.stop()


def test_lockstep_pairs_commands_with_scan_seq(client, keys, ns):
    sim = Running("empty", ["r0"], SimNodeConfig(clock="lockstep", announce_period=0.3), ns)
    try:
        sub, scans, cond = collect(client, keys.laser_scan, LaserScan)
        assert wait_for(cond, lambda: len(scans) > 0)  # re-announced while it waits
        seq = scans[-1].seq
        t0 = scans[-1].stamp
        pub = Publisher(client, keys.cmd_vel, Twist)
        pub.put(Twist(stamp=0.0, v=0.5, w=0.0, seq=seq + 5))  # answers no scan: ignored
        pub.put(Twist(stamp=0.0, v=0.5, w=0.0))  # a realtime command (seq -1): ignored
        time.sleep(0.5)
        with cond:
            assert all(s.seq == seq and s.stamp == t0 for s in scans)  # only re-announcements
        assert sim.node.stale_cmds == 2
        for k in range(5):
            pub.put(Twist(stamp=0.0, v=0.5, w=0.0, seq=seq + k))
            assert wait_for(cond, lambda: scans[-1].seq == seq + k + 1)  # noqa: B023 (called at once)
        assert scans[-1].stamp == pytest.approx(t0 + 0.5) and sim.node.core.state().x > 0.0
        sub.close()
    finally:
        sim.stop()


def test_several_robots_each_in_their_own_key_space(client, ns):
    from common.keys import Keys
    sim = Running("warehouse", ["r0", "r1"], SimNodeConfig(clock="realtime", rtf=4.0), ns)
    try:
        k0, k1 = Keys(ns, "r0"), Keys(ns, "r1")
        s0, o0, c0 = collect(client, k0.odom, Odometry)
        s1, o1, c1 = collect(client, k1.odom, Odometry)
        Publisher(client, k1.cmd_vel, Twist).put(Twist(stamp=0.0, v=0.5, w=0.0))
        assert wait_for(c1, lambda: o1 and o1[-1].x > -4.99)  # one command: 0.25 s of driving
        assert wait_for(c0, lambda: len(o0) > 3)
        assert all(m.x == -5.0 and m.y == 0.0 for m in o0) and o1[-1].y == -1.5
        reply = request(client, k1.sim_reset, ResetRequest())
        assert reply[0].x == -5.0 and reply[0].y == -1.5
        s0.close()
        s1.close()
    finally:
        sim.stop()


def test_lockstep_with_two_robots_waits_for_both(client, ns):
    from common.keys import Keys
    sim = Running("warehouse", ["r0", "r1"], SimNodeConfig(clock="lockstep", announce_period=0.2), ns)
    try:
        k0, k1 = Keys(ns, "r0"), Keys(ns, "r1")
        s0, sc0, c0 = collect(client, k0.laser_scan, LaserScan)
        s1, sc1, c1 = collect(client, k1.laser_scan, LaserScan)
        assert wait_for(c0, lambda: sc0) and wait_for(c1, lambda: sc1)
        seq0, seq1 = sc0[-1].seq, sc1[-1].seq
        p0, p1 = Publisher(client, k0.cmd_vel, Twist), Publisher(client, k1.cmd_vel, Twist)
        p0.put(Twist(stamp=0.0, v=0.5, w=0.0, seq=seq0))
        time.sleep(0.5)
        assert sim.node.core.t == 0.0  # r1 has not answered: no step
        p1.put(Twist(stamp=0.0, v=0.2, w=0.0, seq=seq1))
        assert wait_for(c0, lambda: sc0[-1].seq == seq0 + 1) and wait_for(c1, lambda: sc1[-1].seq == seq1 + 1)
        assert sim.node.core.t == pytest.approx(0.1)
        assert sim.node.core.state("r0").v == pytest.approx(0.1) and sim.node.core.state("r1").v == pytest.approx(0.1)
        s0.close()
        s1.close()
    finally:
        sim.stop()
