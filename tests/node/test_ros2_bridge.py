"""The ROS 2 bridge over real zenoh on loopback: what a ROS 2 machine running rmw_zenoh would see (the
topic keys, attachments and liveliness tokens) and what it can send (teleop, goals)."""

from __future__ import annotations

import time

import numpy as np
import pytest
import zenoh
from mcap_ros2._dynamic import generate_dynamic, serialize_dynamic

from common import codec
from common import messages as m
from common import rmw_zenoh as rz
from common.transport import QoS, Subscriber, ZenohOptions, open_session
from services.ros2 import core
from services.ros2.node import Ros2Bridge
from tests.conftest import wait


def decoder(ros_type):
    return generate_dynamic(ros_type, core.msgdef(ros_type))[ros_type]


def encoder(ros_type):
    return serialize_dynamic(ros_type, core.msgdef(ros_type))[ros_type]


@pytest.fixture
def net(rendezvous, keys):
    """The test's session at the rendezvous, and a bridge joined to it."""
    session = open_session(ZenohOptions(listen=(rendezvous,)))
    bridge = Ros2Bridge(ZenohOptions(connect=(rendezvous,)), keys, domain_id=7)
    yield session, bridge
    bridge.close()
    session.close()


def test_tokens_are_rmw_zenohs_and_list_every_topic(net):
    session, bridge = net
    zid = str(bridge.node.session.info.zid())
    wait(lambda: len(list(session.liveliness().get(rz.graph_keyexpr(7), timeout=2.0))) >= 9, what="the tokens")
    got = {str(r.ok.key_expr) for r in session.liveliness().get(rz.graph_keyexpr(7), timeout=2.0) if r.ok}
    assert got == set(bridge.tokens.values())
    infos = [rz.parse_token(t) for t in got]
    assert {i.zid for i in infos} == {zid} and {i.domain_id for i in infos} == {7}
    assert [(i.kind, i.node_name) for i in infos if i.kind == "NN"] == [("NN", "agv_bridge")]
    topics = {(i.topic, i.kind, i.dds_type, i.type_hash) for i in infos if i.kind != "NN"}
    assert topics == {(f"/{t.name}", "MP" if t.outbound else "MS", rz.dds_type_name(t.ros_type),
                       core.type_hash(t.ros_type)) for t in core.TOPICS}
    assert len({(i.node_id, i.entity_id) for i in infos}) == len(infos)  # ids unique in the session
    # a topic's samples travel on <domain>/<name>/<dds type>/<hash>
    assert bridge.ros_keys["scan"] == ("7/scan/sensor_msgs::msg::dds_::LaserScan_/"
                                       "RIHS01_64c191398013af96509d518dac71d5164f9382553fce5c1f8cca5be7924bd828")
    # no token leaks into the stack's own namespace wildcard (the admin space is hermetic)
    assert not [r for r in session.liveliness().get(f"{bridge.keys.ns}/**", timeout=1.0)
                if r.ok and str(r.ok.key_expr).startswith("@")]


def test_stack_messages_go_out_as_cdr_with_rmw_zenohs_attachment(net, keys):
    session, bridge = net
    subs = [session.declare_subscriber(bridge.ros_keys[t], zenoh.handlers.FifoChannel(100))
            for t in ("scan", "odom", "tf", "plan", "clock")]
    pubs = {k: session.declare_publisher(k) for k in (keys.laser_scan, keys.odom, keys.waypoints)}
    wait(lambda: all(p.matching_status.matching for p in pubs.values()), what="the bridge's subscribers")
    time.sleep(0.3)
    pubs[keys.laser_scan].put(codec.encode(m.LaserScan(1.5, 3, -1.5, 1.5, 0.75, 0.1, 10.0,
                                                       np.array([1, 2, np.inf, 4, 5], "<f4"))))
    pubs[keys.odom].put(codec.encode(m.Odometry(1.55, 0.5, 0.25, 0.1, 0.3, 0.05)))
    pubs[keys.waypoints].put(codec.encode(m.Path(1.6, "g", "astar", "ok", np.array([[0, 0], [1, 1]], "<f4"))))
    got = {}
    for sub in subs:
        s = sub.handler.recv()
        got[str(s.key_expr)] = s
    scan = got[bridge.ros_keys["scan"]]
    r = decoder("sensor_msgs/msg/LaserScan")(scan.payload.to_bytes())
    assert list(r.ranges) == [1, 2, np.inf, 4, 5] and r.header.frame_id == "base_link"
    att = rz.decode_attachment(scan.attachment.to_bytes())
    assert att.sequence_number == 1 and att.gid == rz.entity_gid(bridge.tokens["scan"])
    assert abs(att.source_timestamp_ns - time.time_ns()) < 30e9
    o = decoder("nav_msgs/msg/Odometry")(got[bridge.ros_keys["odom"]].payload.to_bytes())
    assert (o.pose.pose.position.x, o.pose.pose.position.y, o.twist.twist.linear.x) == (0.5, 0.25, 0.3)
    tf = decoder("tf2_msgs/msg/TFMessage")(got[bridge.ros_keys["tf"]].payload.to_bytes())
    assert [t.child_frame_id for t in tf.transforms] == ["odom", "base_link"]
    p = decoder("nav_msgs/msg/Path")(got[bridge.ros_keys["plan"]].payload.to_bytes())
    assert [(q.pose.position.x, q.pose.position.y) for q in p.poses] == [(0, 0), (1, 1)]
    c = decoder("rosgraph_msgs/msg/Clock")(got[bridge.ros_keys["clock"]].payload.to_bytes())
    assert c.clock.sec == 1 and c.clock.nanosec == 550_000_000
    for s in got.values():  # each publisher has its own GID, sequence numbers start at 1
        a = rz.decode_attachment(s.attachment.to_bytes())
        assert a.sequence_number == 1
    assert len({rz.decode_attachment(s.attachment.to_bytes()).gid for s in got.values()}) == len(got)
    for sub in subs:
        sub.undeclare()


def test_map_is_transient_local_for_a_late_ros_subscriber(net, keys):
    """rviz subscribes to /map TRANSIENT_LOCAL: rmw_zenoh's advanced subscriber queries the
    publisher's cache, so a map sent before it subscribed still arrives."""
    import zenoh.ext

    session, bridge = net
    pub = session.declare_publisher(keys.map)
    wait(lambda: pub.matching_status.matching, what="the bridge's map subscriber")
    grid = np.array([[0, 100], [-1, 0]], "<i1")
    pub.put(codec.encode(m.OccupancyGrid(0.0, 0.5, -1.0, -1.0, 2, 2, grid)))
    wait(lambda: bridge.core.sent.get("map", 0) == 1, what="the bridged map")
    late = zenoh.ext.declare_advanced_subscriber(
        session, bridge.ros_keys["map"], zenoh.handlers.FifoChannel(10),
        history=zenoh.ext.HistoryConfig(detect_late_publishers=True), subscriber_detection=True)
    s = late.handler.recv()
    g = decoder("nav_msgs/msg/OccupancyGrid")(s.payload.to_bytes())
    assert list(g.data) == [0, 100, -1, 0] and (g.info.width, g.info.height) == (2, 2)
    assert rz.decode_attachment(s.attachment.to_bytes()).gid == rz.entity_gid(bridge.tokens["map"])
    late.undeclare()


def test_teleop_and_goal_pose_come_in_and_malformed_samples_are_counted_and_dropped(net, keys):
    session, bridge = net
    twists: list[m.Twist] = []
    goals: list[m.Goal] = []
    subs = [Subscriber(session, keys.cmd_vel, m.Twist, lambda t, _k: twists.append(t), QoS.COMMAND),
            Subscriber(session, keys.goal, m.Goal, lambda g, _k: goals.append(g), QoS.COMMAND)]
    cmd = session.declare_publisher(bridge.ros_keys["cmd_vel"])
    goal = session.declare_publisher(bridge.ros_keys["goal_pose"])
    scan = session.declare_publisher(keys.laser_scan)
    wait(lambda: cmd.matching_status.matching and goal.matching_status.matching and scan.matching_status.matching,
         what="the bridge")
    time.sleep(0.3)
    scan.put(codec.encode(m.LaserScan(4.0, 17, -1.5, 1.5, 1.5, 0.1, 10.0, np.ones(3, "<f4"))))
    wait(lambda: bridge.core.last_seq == 17, what="the scan")
    att = rz.encode_attachment(1, time.time_ns(), bytes(16))
    cmd.put(b"\x00\x01\x00\x00 too short", attachment=att)  # malformed: counted, dropped
    cmd.put(b"", attachment=att)
    cmd.put(encoder("geometry_msgs/msg/Twist")({"linear": {"x": 0.25, "y": 0.0, "z": 0.0},
                                                "angular": {"x": 0.0, "y": 0.0, "z": 0.5}}), attachment=att)
    goal.put(b"\xff" * 7)
    pose = {"header": {"stamp": {"sec": 0, "nanosec": 0}, "frame_id": "map"},
            "pose": {"position": {"x": 1.25, "y": -0.5, "z": 0.0}, "orientation": {"x": 0, "y": 0, "z": 0, "w": 1}}}
    goal.put(encoder("geometry_msgs/msg/PoseStamped")(pose))
    wait(lambda: twists and goals, what="the bridged twist and goal")
    assert [(t.v, t.w, t.seq, t.stamp) for t in twists] == [(0.25, 0.5, 17, 4.0)]
    assert [(g.x, g.y, g.goal_id, g.stamp) for g in goals] == [(1.25, -0.5, "ros2-1", 4.0)]
    snap = bridge.node.stats.snapshot()
    assert snap[bridge.ros_keys["cmd_vel"]]["rejected"] == 2
    assert snap[bridge.ros_keys["goal_pose"]]["rejected"] == 1
    for s in subs:
        s.close()
