"""The sim node's ground_truth key over real zenoh on loopback: published only with odometry noise
on, one true Odometry per odometry tick with the same stamps as the (drifting) odom."""

from __future__ import annotations

import threading
import time

from common.messages import LaserScan, Odometry, Twist
from common.transport import Publisher, QoS, Subscriber, ZenohOptions, open_session
from services.sim.core import OdomNoiseConfig
from services.sim.node import SimNode, SimNodeConfig


def start(ns: str, odom_noise: OdomNoiseConfig) -> tuple[SimNode, threading.Thread]:
    node = SimNode("empty", ["r0"], SimNodeConfig(clock="lockstep", announce_period=0.3), ZenohOptions(), ns,
                   odom_noise=odom_noise)
    thread = threading.Thread(target=node.run, daemon=True)
    thread.start()
    return node, thread


def stop(node: SimNode, thread: threading.Thread) -> None:
    node.node.stop_event.set()
    thread.join(5)
    node.close()


def listen(session, key, msg_type):
    box, cond = [], threading.Condition()

    def on(m, _k):
        with cond:
            box.append(m)
            cond.notify_all()

    return Subscriber(session, key, msg_type, on, QoS.COMMAND), box, cond


def drive(session, keys, scans, cond, steps: int) -> None:
    """Answer each scan with a forward command (lockstep), for a number of steps."""
    pub = Publisher(session, keys.cmd_vel, Twist)
    end = time.monotonic() + 20
    with cond:
        while not scans and time.monotonic() < end:
            cond.wait(0.1)
    seq = scans[-1].seq
    for k in range(steps):
        pub.put(Twist(stamp=0.0, v=0.4, w=0.0, seq=seq + k))
        with cond:
            while scans[-1].seq < seq + k + 1 and time.monotonic() < end:
                cond.wait(0.1)


def test_ground_truth_is_published_with_odometry_noise_only(rendezvous, keys, ns):
    client = open_session(ZenohOptions(listen=(rendezvous,)))
    try:
        node, thread = start(ns, OdomNoiseConfig(velocity_error=0.02, heading_drift=0.05))
        subs = [listen(client, k, t) for k, t in ((keys.odom, Odometry), (keys.ground_truth, Odometry),
                                                  (keys.laser_scan, LaserScan))]
        (_, odoms, _), (_, truth, _), (_, scans, scond) = subs
        try:
            drive(client, keys, scans, scond, 20)
            time.sleep(0.3)
        finally:
            stop(node, thread)
        assert len(truth) >= 40 and len(odoms) >= 40
        by_stamp = {m.stamp: m for m in truth}
        common = [o for o in odoms if o.stamp in by_stamp and o.stamp > 0.5]
        assert len(common) >= 20
        last = common[-1]
        true = by_stamp[last.stamp]
        assert true.x > 0.6 and abs(true.y) < 1e-9 and true.theta == 0.0  # the true pose drove straight
        assert last.theta != 0.0 and (last.x, last.y) != (true.x, true.y)  # the odometry drifted
        for s in subs:
            s[0].close()

        sub, truth, _ = listen(client, keys.ground_truth, Odometry)  # off: nothing on ground_truth
        sub2, odoms, _ = listen(client, keys.odom, Odometry)
        sub3, scans, scond = listen(client, keys.laser_scan, LaserScan)
        node, thread = start(ns, OdomNoiseConfig())
        try:
            drive(client, keys, scans, scond, 5)
            time.sleep(0.3)
        finally:
            stop(node, thread)
        assert len(odoms) >= 10 and not truth
        for s in (sub, sub2, sub3):
            s.close()
    finally:
        client.close()
