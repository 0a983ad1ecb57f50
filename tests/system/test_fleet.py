"""A fleet as real processes: `agv up --robots r0,r1` (one sim with both robots, a planner and a
controller each) plus two `agv goal` commands, one per robot, reach both goals; before that each
robot's lidar returns the other robot (the beam toward it reads about the distance to it, where the
wall behind is metres further). Also: `agv up --world site.yaml` (a map_server map) reaches a goal,
and --robots / --weights mistakes are one line and exit 2."""

from __future__ import annotations

import math
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from common.keys import Keys
from common.messages import LaserScan, Odometry
from common.transport import QoS, Subscriber, ZenohOptions, open_session
from tests.conftest import child_env

AGV = [sys.executable, "-m", "services.cli"]
PLANNER, CONTROLLER = "astar", "pid"  # the plumbing; the learned pair is judged by agv eval
RADIUS = 0.2

# an open 8 x 8 m room, the robots 2.2 m apart, each in the other's 180-degree field of view
FLEET_WORLD = """name = "fleet"
bounds = [-4.0, -4.0, 4.0, 4.0]
perimeter = true
start = [-1.0, -0.5, 0.0]
starts = [[1.0, 0.5, 3.14159]]
[[box]]
center = [0.0, 2.5]
size = [1.0, 0.4]
"""
GOALS = {"r0": (-2.5, -2.8), "r1": (2.6, 2.8)}


class Up:
    def __init__(self, rendezvous, ns, *args):
        self.env = child_env(rendezvous)
        self.ns = ns
        self.proc = subprocess.Popen([*AGV, "up", "--planner", PLANNER, "--controller", CONTROLLER, "--ns", ns, *args],
                                     env=self.env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        self.lines: list[str] = []
        threading.Thread(target=self._pump, daemon=True).start()

    def _pump(self):
        for line in self.proc.stdout:
            self.lines.append(line)

    def tail(self):
        return "".join(self.lines[-40:])

    def goal(self, robot, x, y, timeout=150):
        return subprocess.Popen([*AGV, "goal", str(x), str(y), "--robot", robot, "--wait", "--timeout", str(timeout),
                                 "--ns", self.ns], env=self.env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                text=True)

    def close(self):
        self.proc.send_signal(signal.SIGINT)
        try:
            self.proc.wait(30)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()


class Latest:
    """The newest message of each subscribed key."""

    def __init__(self, session):
        self.session = session
        self.latest: dict[str, object] = {}
        self.subs = []

    def watch(self, key, msg_type):
        self.subs.append(Subscriber(self.session, key, msg_type, lambda m, k: self.latest.__setitem__(k, m), QoS.SENSOR))

    def wait(self, keys, timeout):
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if all(k in self.latest for k in keys):
                return True
            time.sleep(0.1)
        return False

    def close(self):
        for s in self.subs:
            s.close()


def beam_toward(scan: LaserScan, me: Odometry, other: Odometry) -> tuple[float, float]:
    """(range the beams toward ``other`` read, the distance to its surface)."""
    bearing = math.atan2(other.y - me.y, other.x - me.x) - me.theta
    bearing = math.atan2(math.sin(bearing), math.cos(bearing))
    assert scan.angle_min <= bearing <= scan.angle_max, "the other robot is outside the field of view"
    i = int(round((bearing - scan.angle_min) / scan.angle_increment))
    near = np.asarray(scan.ranges[max(i - 2, 0):i + 3], np.float64)
    near = near[np.isfinite(near)]
    return float(np.median(near)), math.hypot(other.x - me.x, other.y - me.y) - RADIUS


@pytest.fixture
def up_factory(rendezvous, ns):
    made = []

    def make(*args):
        u = Up(rendezvous, ns, *args)
        made.append(u)
        return u

    yield make
    for u in made:
        if u.proc.poll() is None:
            u.close()


def test_fleet_up_two_goals_reached_and_each_robot_in_the_others_scan(tmp_path, rendezvous, ns, up_factory):
    world = tmp_path / "fleet.toml"
    world.write_text(FLEET_WORLD)
    up = up_factory("--world", str(world), "--robots", "r0,r1", "--rtf", "2")
    session = open_session(ZenohOptions(connect=(rendezvous,)))  # joins the embedded router
    watch = Latest(session)
    keys = {r: Keys(ns, r) for r in ("r0", "r1")}
    try:
        for k in keys.values():
            watch.watch(k.odom, Odometry)
            watch.watch(k.laser_scan, LaserScan)
        wanted = [k.odom for k in keys.values()] + [k.laser_scan for k in keys.values()]
        assert watch.wait(wanted, 90), "no odometry and scans of both robots; log:\n" + up.tail()
        for name in ("planner-r0", "controller-r0", "planner-r1", "controller-r1"):
            assert any(f"started {name}" in line for line in up.lines), up.tail()
        time.sleep(1.0)
        for me, other in (("r0", "r1"), ("r1", "r0")):
            scan = watch.latest[keys[me].laser_scan]
            got, expect = beam_toward(scan, watch.latest[keys[me].odom], watch.latest[keys[other].odom])
            assert got == pytest.approx(expect, abs=0.1), f"{me} does not see {other}"
            assert expect == pytest.approx(math.hypot(2.0, 1.0) - RADIUS, abs=0.05)  # they have not moved
        # both goals at once, one agv goal per robot
        goals = {r: up.goal(r, *GOALS[r]) for r in GOALS}
        for r, g in goals.items():
            out, err = g.communicate(timeout=200)
            assert g.returncode == 0 and "reached" in out, f"{r}: {out}{err}\nlog:\n{up.tail()}"
        for r, (gx, gy) in GOALS.items():
            o = watch.latest[keys[r].odom]
            assert math.hypot(o.x - gx, o.y - gy) < 0.4, r
    finally:
        watch.close()
        session.close()
        up.close()
    assert up.proc.returncode == 0, up.tail()


def write_map(tmp_path) -> str:
    """A 5 x 4 m map_server map at 0.05 m: walls round it, a block in the middle (x 2.25..2.75,
    y 1.75..3.5: image rows 10-44 from the top) with a gap too narrow above it, start given."""
    img = np.full((80, 100), 254, np.uint8)
    img[:2], img[-2:], img[:, :2], img[:, -2:] = 0, 0, 0, 0
    img[10:45, 45:55] = 0
    (tmp_path / "site.pgm").write_bytes(b"P5\n100 80\n255\n" + img.tobytes())
    y = tmp_path / "site.yaml"
    y.write_text("image: site.pgm\nresolution: 0.05\norigin: [0.0, 0.0, 0.0]\nnegate: 0\n"
                 "occupied_thresh: 0.65\nfree_thresh: 0.196\nstart: [0.8, 2.5, 0.0]\n")
    return str(y)


def test_up_on_a_map_server_map_reaches_a_goal_behind_its_block(tmp_path, rendezvous, ns, up_factory):
    up = up_factory("--world", write_map(tmp_path), "--rtf", "2")
    session = open_session(ZenohOptions(connect=(rendezvous,)))
    watch = Latest(session)
    k = Keys(ns)
    try:
        watch.watch(k.odom, Odometry)
        assert watch.wait([k.odom], 90), up.tail()
        o = watch.latest[k.odom]
        assert (o.x, o.y) == pytest.approx((0.8, 2.5), abs=0.05)  # the YAML's start
        g = up.goal("r0", 4.2, 2.5)  # straight across is the block: the planner goes round below it
        out, err = g.communicate(timeout=200)
        assert g.returncode == 0 and "reached" in out, f"{out}{err}\nlog:\n{up.tail()}"
    finally:
        watch.close()
        session.close()
        up.close()


@pytest.mark.parametrize("args,needle", [
    (["--robots", "r0,r0"], "twice"),
    (["--robots", "r0,bad name"], "--robots"),
    (["--weights", "banana=x.safetensors"], "planner=FILE or controller=FILE"),
    (["--weights", "controller=/no/such.safetensors", "--controller", "oddpg"], "no such file"),
    (["--weights", "planner=x", "--planner", "astar"], "astar has no weights"),
    (["--weights", "controller=services/global_planner/weights/sac.safetensors", "--controller", "oddpg"],
     "sac planner weights"),
    (["--world", "missing.yaml"], "not found"),
])
def test_fleet_and_weights_mistakes_are_one_line_and_exit_2(args, needle):
    r = subprocess.run([*AGV, "up", *args], capture_output=True, text=True, timeout=60)
    lines = [ln for ln in r.stderr.strip().splitlines() if not ln.startswith("pybullet build time")]
    assert r.returncode == 2 and len(lines) == 1 and needle in lines[0], r.stderr


def test_stack_specs_start_one_sim_and_a_planner_and_controller_per_robot_with_their_weights():
    from services.stack.cli import stack_specs

    specs = stack_specs("arena", "sac", "oddpg", "agv", ("r0", "r1"), 0, "realtime", 1.0, [], None,
                        weights={"planner": "/w/p.safetensors", "controller": "/w/c.safetensors"})
    by = {s.name: s.argv for s in specs}
    assert list(by) == ["sim", "planner-r0", "controller-r0", "planner-r1", "controller-r1"]
    sim = by["sim"]
    assert sim[sim.index("--robots") + 1] == "r0,r1"
    for r in ("r0", "r1"):
        for part, w in (("planner", "/w/p.safetensors"), ("controller", "/w/c.safetensors")):
            argv = by[f"{part}-{r}"]
            assert argv[argv.index("--robot") + 1] == r and argv[argv.index("--weights") + 1] == w
    one = {s.name: s.argv for s in stack_specs("arena", "astar", "pid", "agv", "r0", 0, "realtime", 1.0, [], None)}
    assert list(one) == ["sim", "planner", "controller"] and "--weights" not in one["planner"]
