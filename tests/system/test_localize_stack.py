"""`agv up --map site.yaml --localize`: the whole stack as real processes on a built map, driving
on `agv localize`'s pose while the sim's odometry drifts; the goal is reached in the true world."""

import math
import signal
import subprocess
import sys
import threading
import time

from common.keys import Keys
from common.messages import Odometry, PoseEstimate
from common.transport import QoS, Subscriber, ZenohOptions, open_session
from tests.conftest import child_env
from tests.unit.test_stack_localize import _saved_raster

AGV = [sys.executable, "-m", "services.cli"]


def test_up_on_a_map_file_with_localisation_reaches_the_goal_in_the_true_world(tmp_path, rendezvous, ns):
    site = _saved_raster("arena", tmp_path / "site.yaml")
    env = child_env(rendezvous)
    up = subprocess.Popen(AGV + ["up", "--world", "arena", "--planner", "astar", "--controller", "pid", "--rtf", "4",
                                 "--ns", ns, "--map", site, "--localize", "--initial-pose", "0", "0", "0",
                                 "--odom-noise", "0.04,2"],
                          env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    lines: list[str] = []
    threading.Thread(target=lambda: lines.extend(up.stdout), daemon=True).start()
    s = open_session(ZenohOptions(connect=(rendezvous,)))
    k = Keys(ns)
    truth: list[Odometry] = []
    odoms: list[Odometry] = []
    poses: list[PoseEstimate] = []
    subs = [Subscriber(s, k.ground_truth, Odometry, lambda m, _k: truth.append(m), QoS.SENSOR),
            Subscriber(s, k.odom, Odometry, lambda m, _k: odoms.append(m), QoS.SENSOR),
            Subscriber(s, k.pose, PoseEstimate, lambda m, _k: poses.append(m), QoS.SENSOR)]
    try:
        end = time.monotonic() + 60
        while time.monotonic() < end and not (poses and truth):
            time.sleep(0.1)
        assert poses and truth, "no pose or ground truth; log:\n" + "".join(lines[-30:])
        g = subprocess.run(AGV + ["goal", "2.0", "-1.5", "--wait", "--timeout", "90", "--ns", ns], env=env,
                           capture_output=True, text=True, timeout=120)
        assert g.returncode == 0 and "reached" in g.stdout, g.stdout + g.stderr + "".join(lines[-30:])
        gt, od = truth[-1], odoms[-1]
        assert math.hypot(gt.x - 2.0, gt.y + 1.5) < 0.4  # reached in the world, not only in the odometry
        assert math.hypot(od.x - gt.x, od.y - gt.y) > 0.01  # while the odometry drifted
        assert any("started localizer" in x for x in lines)
    finally:
        for sub in subs:
            sub.close()
        s.close()
        up.send_signal(signal.SIGINT)
        try:
            up.wait(20)
        except subprocess.TimeoutExpired:
            up.kill()
            up.wait()
