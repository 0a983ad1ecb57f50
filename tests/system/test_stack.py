"""The whole stack as real processes: `agv up` + `agv goal --wait`, a replan round an obstacle the map
does not have, recovery after the controller is killed, and distributed eval == in-process eval."""

import os
import signal
import subprocess
import sys
import threading
import time

import pytest

from common.keys import Keys
from common.messages import Odometry, Replan
from common.transport import QoS, Subscriber, ZenohOptions, open_session
from tests.conftest import child_env

AGV = [sys.executable, "-m", "services.cli"]
# the classical pair keeps these tests about the plumbing; the learned pair is judged by agv eval
PLANNER, CONTROLLER = "astar", "pid"


class Stack:
    def __init__(self, rendezvous: str, ns: str, world: str, rtf: float = 4.0):
        self.env = child_env(rendezvous)
        self.ns = ns
        self.proc = subprocess.Popen(AGV + ["up", "--world", world, "--planner", PLANNER, "--controller", CONTROLLER,
                                            "--rtf", str(rtf), "--ns", ns], env=self.env, stdout=subprocess.PIPE,
                                     stderr=subprocess.STDOUT, text=True)
        self.lines: list[str] = []
        threading.Thread(target=self._pump, daemon=True).start()
        self.session = open_session(ZenohOptions(connect=(rendezvous,)))  # joins the embedded router
        self.odoms: list[Odometry] = []
        self.replans: list[Replan] = []
        k = Keys(ns)
        self.subs = [Subscriber(self.session, k.odom, Odometry, lambda m, _k: self.odoms.append(m), QoS.SENSOR),
                     Subscriber(self.session, k.replan, Replan, lambda m, _k: self.replans.append(m))]
        self.wait_for(lambda: any("path" in x for x in self.lines) or len(self.odoms) > 5, 60, "the sim")

    def _pump(self):
        for line in self.proc.stdout:
            self.lines.append(line)

    def wait_for(self, pred, timeout, what):
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if pred():
                return
            time.sleep(0.1)
        raise AssertionError(f"timed out waiting for {what}; log tail:\n" + "".join(self.lines[-30:]))

    def goal(self, x, y, timeout=90):
        return subprocess.Popen(AGV + ["goal", str(x), str(y), "--wait", "--timeout", str(timeout), "--ns", self.ns],
                                env=self.env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)

    def child_pid(self, name: str) -> int | None:
        for pid in os.listdir("/proc"):
            if not pid.isdigit():
                continue
            try:
                with open(f"/proc/{pid}/stat") as f:
                    ppid = int(f.read().rsplit(")", 1)[1].split()[1])
                with open(f"/proc/{pid}/cmdline") as f:
                    cmd = f.read().split("\0")
            except OSError:
                continue
            if ppid == self.proc.pid and name in cmd:
                return int(pid)
        return None

    def close(self):
        for s in self.subs:
            s.close()
        self.session.close()
        self.proc.send_signal(signal.SIGINT)
        try:
            self.proc.wait(20)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
        return self.proc.returncode


@pytest.fixture
def stack_factory(rendezvous, ns):
    made = []

    def make(world):
        s = Stack(rendezvous, ns, world)
        made.append(s)
        return s

    yield make
    for s in made:
        if s.proc.poll() is None:
            s.close()


def test_up_then_goal_wait_reaches_the_goal(stack_factory):
    stack = stack_factory("arena")
    g = stack.goal(-2.6, -2.0)
    out, err = g.communicate(timeout=120)
    assert g.returncode == 0, out + err + "".join(x for x in stack.lines if "received=" not in x)
    assert "reached" in out
    last = stack.odoms[-1]
    assert abs(last.x + 2.6) < 0.4 and abs(last.y + 2.0) < 0.4
    assert stack.close() == 0
    assert any("all services stopped" in x for x in stack.lines)


def test_goal_behind_an_obstacle_missing_from_the_map_is_reached_after_a_replan(stack_factory):
    stack = stack_factory("detour")  # a parked mover plugs the short gap; the map does not show it
    g = stack.goal(2.0, 0.0)
    out, err = g.communicate(timeout=150)
    assert g.returncode == 0, out + err + "".join(stack.lines[-40:])
    assert [r for r in stack.replans if r.reason == "blocked"], "no replan was requested"
    # it went round by the top gap (y > 1), not through the plugged middle one
    assert max(o.y for o in stack.odoms) > 1.0


def test_killed_controller_stops_robot_then_restarts_and_resumes(stack_factory):
    stack = stack_factory("arena")
    g = stack.goal(-2.6, -2.0, timeout=150)
    stack.wait_for(lambda: stack.odoms and stack.odoms[-1].v > 0.2, 60, "the robot to drive")
    pid = stack.child_pid("controller")
    assert pid is not None
    os.kill(pid, signal.SIGKILL)
    t_kill = stack.odoms[-1].stamp
    # the sim's watchdog stops the robot within 0.5 s of sim time (+ braking)
    stack.wait_for(lambda: stack.odoms[-1].stamp > t_kill + 1.5, 30, "sim time to pass")
    stopped = [o for o in stack.odoms if t_kill + 1.0 < o.stamp < t_kill + 1.5]
    assert stopped and max(abs(o.v) for o in stopped) < 0.05
    out, err = g.communicate(timeout=150)
    assert g.returncode == 0, out + err + "".join(stack.lines[-40:])
    assert any("restarting controller" in x for x in stack.lines)


def test_distributed_eval_equals_in_process(tmp_path, rendezvous):
    import json

    from services.stack.metrics import Scenarios, load_scenarios, save_scenarios
    from services.stack.scenarios import resolve_scenarios

    full = load_scenarios(resolve_scenarios("arena_dynamic"))
    small = tmp_path / "few.json"
    save_scenarios(Scenarios(full.world, 40.0, full.episodes[:4]), small)
    # the two runs side by side: the in-process one needs no bus, the distributed one is lockstep
    # (its result does not depend on how fast each process gets the CPU)
    runs = {}
    for mode in ("in", "dist"):
        args = ["eval", str(small), "--planner", "sac", "--controller", "oddpg", "--out", str(tmp_path / f"{mode}.json")]
        runs[mode] = subprocess.Popen(AGV + args + (["--distributed"] if mode == "dist" else []),
                                      env=child_env(rendezvous), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                                      text=True)
    outs = {}
    try:
        for mode, p in runs.items():
            _, err = p.communicate(timeout=300)
            assert p.returncode == 0, err[-3000:]
            outs[mode] = json.loads((tmp_path / f"{mode}.json").read_text())["episodes"]
    finally:
        for p in runs.values():
            if p.poll() is None:
                p.kill()
                p.wait()
    for a, b in zip(outs["in"], outs["dist"], strict=True):
        assert a["outcome"] == b["outcome"]
        assert a["time"] == pytest.approx(b["time"], abs=1e-6)
        assert a["path_length"] == pytest.approx(b["path_length"], abs=1e-6)
        assert a["replans"] == b["replans"]
        # who acted: the distributed driver tallies the Twists off the bus, the in-process runner the same
        # commands as it executes them
        assert a["commands"] == b["commands"] > 0
        assert a["pid_share"] == pytest.approx(b["pid_share"], abs=1e-12)
        assert a["override_share"] == pytest.approx(b["override_share"], abs=1e-12)
    assert any(e["pid_share"] > 0 for e in outs["in"])  # oddpg's Q-filter hands some commands to the PID
