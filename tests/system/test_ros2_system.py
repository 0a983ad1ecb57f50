"""ROS 2 drives the stack: a lockstep sim, planner, controller and `agv ros2` as real processes; the test
is the ROS 2 side, speaking only CDR on rmw_zenoh's keys (encoded by mcap-ros2-support, not by the
bridge's rosbags): teleop Twists on /cmd_vel step the lockstep sim and move the robot, then a
PoseStamped on /goal_pose is planned and driven to, watched on /odom."""

from __future__ import annotations

import math
import subprocess
import sys
import threading
import time

from mcap_ros2._dynamic import generate_dynamic, serialize_dynamic

from common import messages as m
from common import rmw_zenoh as rz
from common.transport import QoS, Subscriber, ZenohOptions, open_session
from services.ros2 import core
from tests.conftest import child_env

AGV = [sys.executable, "-m", "services.cli"]
DOMAIN = 5
GOAL = (-2.4, 0.3)  # open8x8: behind the start, free floor


def ros_key(topic: core.Topic) -> str:
    return rz.topic_keyexpr(DOMAIN, f"/{topic.name}", topic.ros_type, core.type_hash(topic.ros_type))


class Procs:
    def __init__(self, env):
        self.env, self.procs, self.lines = env, {}, {}

    def start(self, name, *args):
        p = subprocess.Popen(AGV + list(args), env=self.env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                             text=True)
        self.procs[name], self.lines[name] = p, []
        threading.Thread(target=lambda: [self.lines[name].append(x) for x in p.stderr], daemon=True).start()

    def tail(self) -> str:
        return "\n".join(f"--- {n} (rc {p.poll()}):\n" + "".join(self.lines[n][-12:]) for n, p in self.procs.items())

    def stop(self):
        for p in self.procs.values():
            if p.poll() is None:
                p.terminate()
        for p in self.procs.values():
            try:
                p.wait(15)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()


def wait_for(pred, timeout, what, procs):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if pred():
            return
        time.sleep(0.05)
    raise AssertionError(f"timed out waiting for {what}\n{procs.tail()}")


def test_cmd_vel_and_goal_pose_over_ros2_drive_a_lockstep_sim_to_the_goal(rendezvous, keys):
    session = open_session(ZenohOptions(listen=(rendezvous,)))  # the rendezvous every process joins
    procs = Procs(child_env(rendezvous))
    ns = ["--ns", keys.ns]
    odom_dec = generate_dynamic(core.ODOM.ros_type, core.msgdef(core.ODOM.ros_type))[core.ODOM.ros_type]
    twist_enc = serialize_dynamic(core.CMD_VEL.ros_type, core.msgdef(core.CMD_VEL.ros_type))[core.CMD_VEL.ros_type]
    pose_enc = serialize_dynamic(core.GOAL_POSE.ros_type,
                                 core.msgdef(core.GOAL_POSE.ros_type))[core.GOAL_POSE.ros_type]
    odoms: list[tuple[float, float, float]] = []  # (stamp, x, y) from the ROS 2 /odom
    statuses: list[m.NavStatus] = []
    # raw samples on a subscriber thread of its own (nothing runs in zenoh's callback)
    odom_sub = Subscriber(session, ros_key(core.ODOM), None, lambda b, _k: odoms.append(_xy(odom_dec, b)), QoS.SENSOR,
                          raw=True)
    status_sub = Subscriber(session, keys.nav_status, m.NavStatus, lambda s, _k: statuses.append(s), QoS.COMMAND)
    cmd_pub = session.declare_publisher(ros_key(core.CMD_VEL))
    goal_pub = session.declare_publisher(ros_key(core.GOAL_POSE))
    try:
        procs.start("sim", "sim", "--world", "open8x8", "--clock", "lockstep", *ns)
        procs.start("ros2", "ros2", "--domain-id", str(DOMAIN), *ns)
        # the planner and the controller: the controller holds lockstep scans while it has no path,
        # so until a goal only the teleop Twists step the sim
        procs.start("planner", "planner", "--algo", "astar", *ns)
        procs.start("controller", "controller", "--algo", "pid", "--lockstep", *ns)
        wait_for(lambda: odoms, 120, "the first /odom over ROS 2", procs)
        alive = f"{keys.ns}/alive/**"
        wait_for(lambda: {str(r.ok.key_expr).split("/")[2] for r in session.liveliness().get(alive, timeout=1.0)
                          if r.ok} >= {"sim", "ros2", "global_planner", "local_controller"}, 120, "every service",
                 procs)
        wait_for(lambda: cmd_pub.matching_status.matching and goal_pub.matching_status.matching, 30,
                 "the bridge's /cmd_vel and /goal_pose subscriptions", procs)

        # teleop: forward at 0.4 m/s (linear.x) until the robot has moved 0.5 m
        attachment = rz.encode_attachment(1, time.time_ns(), bytes(16))
        forward = twist_enc({"linear": {"x": 0.4, "y": 0.0, "z": 0.0}, "angular": {"x": 0.0, "y": 0.0, "z": 0.0}})
        start_t, start_x = odoms[-1][0], odoms[-1][1]
        end = time.monotonic() + 90
        while odoms[-1][1] < start_x + 0.5:
            assert time.monotonic() < end, "teleop did not move the robot\n" + procs.tail()
            cmd_pub.put(forward, attachment=attachment)
            time.sleep(0.02)
        assert odoms[-1][0] > start_t  # sim time went on: the lockstep sim stepped on the bridged Twists
        assert abs(odoms[-1][2]) < 0.05  # straight ahead: angular.z was 0

        # the goal, as rviz's "2D Goal Pose" sends it
        pose = {"header": {"stamp": {"sec": 1_700_000_000, "nanosec": 0}, "frame_id": "map"},
                "pose": {"position": {"x": GOAL[0], "y": GOAL[1], "z": 0.0},
                         "orientation": {"x": 0.0, "y": 0.0, "z": 1.0, "w": 0.0}}}
        goal_pub.put(pose_enc(pose), attachment=attachment)
        wait_for(lambda: any(s.state in ("reached", "failed") and s.goal_id.startswith("ros2-") for s in statuses),
                 240, "the goal from /goal_pose to be reached", procs)
        final = [s for s in statuses if s.state in ("reached", "failed")][-1]
        assert (final.goal_id, final.state) == ("ros2-1", "reached"), procs.tail()
        time.sleep(0.3)
        _, x, y = odoms[-1]
        assert math.hypot(x - GOAL[0], y - GOAL[1]) < 0.4, (x, y)
    finally:
        status_sub.close()
        odom_sub.close()
        procs.stop()
        session.close()
    assert all(p.returncode in (0, -15) for p in procs.procs.values()), procs.tail()


def _xy(decode, payload: bytes) -> tuple[float, float, float]:
    o = decode(payload)
    return o.header.stamp.sec + o.header.stamp.nanosec * 1e-9, o.pose.pose.position.x, o.pose.pose.position.y
