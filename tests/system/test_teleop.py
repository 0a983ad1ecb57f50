"""`agv teleop` as a process: keystrokes from a pipe and from a pseudo-terminal, the Twists it
publishes over real zenoh (values, limits, source), the dead man's zero and silence, and the sim
taking the robot from a controller and handing it back (services/sim/mux.py)."""

from __future__ import annotations

import os
import subprocess
import sys
import threading
import time

import pytest

from common.messages import Odometry, Twist
from common.transport import Publisher, QoS, Subscriber, ZenohOptions, open_session
from tests.conftest import child_env

AGV = [sys.executable, "-m", "services.cli"]


class Recorder:
    """Every message of a key with its wall arrival time."""

    def __init__(self, session, key, msg_type, qos=QoS.COMMAND):
        self.items: list[tuple[float, object]] = []
        self.cond = threading.Condition()
        self.sub = Subscriber(session, key, msg_type, self._on, qos)

    def _on(self, msg, _key):
        with self.cond:
            self.items.append((time.monotonic(), msg))
            self.cond.notify_all()

    def wait(self, pred, timeout):
        end = time.monotonic() + timeout
        with self.cond:
            while True:
                hit = [m for t, m in self.items if pred(m)]
                if hit:
                    return hit[0]
                left = end - time.monotonic()
                if left <= 0:
                    return None
                self.cond.wait(left)

    def since(self, t0):
        with self.cond:
            return [(t, m) for t, m in self.items if t >= t0]


@pytest.fixture
def client(rendezvous):
    s = open_session(ZenohOptions(listen=(rendezvous,)))
    yield s
    s.close()


def teleop(rendezvous, ns, *args, stdin=subprocess.PIPE):
    return subprocess.Popen([*AGV, "teleop", "--ns", ns, "--log-level", "WARNING", *args], env=child_env(rendezvous),
                            stdin=stdin, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)


def send(proc, keys: bytes):
    proc.stdin.write(keys)
    proc.stdin.flush()


def test_piped_keys_give_limited_teleop_twists_and_the_dead_man_stops(client, rendezvous, ns, keys):
    cmds = Recorder(client, keys.cmd_vel, Twist)
    proc = teleop(rendezvous, ns, "--timeout", "0.5", "--v-max", "0.4")
    try:
        time.sleep(3.0)  # the process starts and meets the session (teleop waits 2 s for a subscriber)
        send(proc, b"i")
        tw = cmds.wait(lambda m: m.v > 0, 30)
        assert tw is not None, proc.stderr.read1().decode() if proc.poll() is not None else "no Twist"
        assert (tw.v, tw.w, tw.seq, tw.source) == (0.2, 0.0, -1, "teleop")  # half of --v-max 0.4
        t_key = time.monotonic()
        for _ in range(6):  # keys every 0.25 s: the command goes on, repeated about every 0.1 s
            time.sleep(0.25)
            send(proc, b"u")
        driving = [m for _, m in cmds.since(t_key)]
        assert len(driving) >= 8 and all(m.source == "teleop" for m in driving)
        assert (driving[-1].v, driving[-1].w) == pytest.approx((0.2, 0.5))
        send(proc, b"q" * 40)  # speed up past the limits: clipped to --v-max and --w-max
        assert cmds.wait(lambda m: m.v == pytest.approx(0.4) and m.w == pytest.approx(1.0), 5) is not None
        t_last = time.monotonic()  # the last key: the dead man's timeout counts from here
        zero = cmds.wait(lambda m: m.v == 0.0 and m.w == 0.0, 5)
        assert zero is not None and zero.source == "teleop"
        t_zero = next(t for t, m in cmds.since(t_last) if m.v == 0.0 and m.w == 0.0)
        assert 0.35 <= t_zero - t_last <= 1.5  # about --timeout after the last key (a loaded machine is late)
        time.sleep(1.5)
        assert cmds.since(t_zero + 0.05) == []  # then silence
        assert all(m.v <= 0.4 + 1e-9 and abs(m.w) <= 1.0 + 1e-9 for _, m in cmds.items)
        send(proc, b"k")  # a stop key sends a zero too
        assert cmds.wait(lambda m: m.v == 0.0, 5) is not None
        proc.stdin.close()  # end of input: it waits for the dead man, then exits 0
        assert proc.wait(20) == 0
        assert b"Twists sent" in proc.stderr.read()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        cmds.sub.close()


def test_a_terminal_is_read_in_raw_mode_arrows_drive_and_ctrl_c_stops(client, rendezvous, ns, keys):
    import pty
    import termios

    cmds = Recorder(client, keys.cmd_vel, Twist)
    master, slave = pty.openpty()
    before = termios.tcgetattr(slave)
    proc = teleop(rendezvous, ns, "--timeout", "5", stdin=slave)
    try:
        banner = b""
        while b"Ctrl-C quits" not in banner and proc.poll() is None:  # its help, printed once it runs
            banner += proc.stderr.read1(4096)
        time.sleep(2.5)  # it waits up to 2 s for the subscriber of cmd_vel
        os.write(master, b"\x1b[A")  # the up arrow, no newline: raw mode reads it at once
        tw = cmds.wait(lambda m: m.v > 0, 30)
        assert tw is not None and (tw.v, tw.w, tw.source) == (0.25, 0.0, "teleop")
        os.write(master, b"\x1b[D")  # left: turn in place
        assert cmds.wait(lambda m: m.v == 0.0 and m.w == 0.5, 5) is not None
        t_quit = time.monotonic()
        os.write(master, b"\x03")  # Ctrl-C while driving: one zero Twist, exit 0
        assert proc.wait(20) == 0
        assert any(m.v == 0.0 and m.w == 0.0 for _, m in cmds.since(t_quit - 0.05)) or \
            cmds.wait(lambda m: m.v == 0.0 and m.w == 0.0, 3) is not None
        assert termios.tcgetattr(slave)[3] == before[3]  # the terminal's modes are restored
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        os.close(master)
        os.close(slave)
        cmds.sub.close()


def test_teleop_takes_the_robot_from_the_controller_and_hands_it_back(client, rendezvous, ns, keys):
    """A controller's Twists (source pid: spin right at 0.8 rad/s, 10 Hz) drive a realtime sim; teleop's
    'j' (spin left at 0.5 rad/s) takes over while its keys come; --timeout after the last key it stops
    the robot, and 0.5 s later (the sim's hold) the controller's commands drive again."""
    from services.sim.node import SimNode, SimNodeConfig

    sim = SimNode("open8x8", ("r0",), SimNodeConfig(clock="realtime"), ZenohOptions(), ns)
    threading.Thread(target=sim.run, daemon=True).start()
    odom = Recorder(client, keys.odom, Odometry, QoS.SENSOR)
    pub = Publisher(client, keys.cmd_vel, Twist, QoS.COMMAND)
    stop = threading.Event()

    def controller():
        while not stop.is_set():
            pub.put(Twist(stamp=0.0, v=0.0, w=-0.8, seq=-1, source="pid"))
            stop.wait(0.1)

    threading.Thread(target=controller, daemon=True).start()
    proc = teleop(rendezvous, ns, "--timeout", "0.5")

    def w_now(t0, t1):
        ws = [m.w for t, m in odom.since(t0) if t <= t1]
        return sum(ws) / len(ws) if ws else None

    try:
        assert odom.wait(lambda m: m.w < -0.7, 30) is not None  # the controller drives
        time.sleep(2.0)
        t_on = time.monotonic()
        for _ in range(12):  # 3 s of keys
            send(proc, b"j")
            time.sleep(0.25)
        t_off = time.monotonic()
        assert w_now(t_on + 1.5, t_off) == pytest.approx(0.5, abs=0.1)  # teleop holds the robot
        time.sleep(3.0)
        assert w_now(t_off + 2.0, t_off + 3.0) == pytest.approx(-0.8, abs=0.1)  # handed back
        assert sim.mux.overridden > 10  # the controller's commands in the meantime were dropped
        proc.stdin.close()
        assert proc.wait(20) == 0
    finally:
        stop.set()
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        sim.node.stop_event.set()
        time.sleep(0.3)
        sim.close()
        odom.sub.close()
        pub.close()
