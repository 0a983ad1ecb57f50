"""The view's conversions on hand cases, each decoded with nothing but the schema it carries
(google.protobuf from the FileDescriptorSet), the Foxglove export through the same code, and the
shipped layout."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from mcap.reader import make_reader

from common import codec
from common import messages as m
from services.recorder import core as rec_core
from services.viewer import core
from services.viewer import layout as lay
from services.viewer.export import export_foxglove
from tests.foxglove_decode import decoder

T = 1_700_000_000_250_000_000  # a receive time, ns


def decoded(out: core.Out):
    name, enc, data, menc = core.channel_spec(out)
    return decoder(name, enc, data)(core.payload(out)), name, menc


def yaw(q) -> float:
    return 2 * math.atan2(q.z, q.w)


def test_grid_keeps_cells_rows_origin_and_resolution():
    g = m.OccupancyGrid(0.0, 0.05, -4.0, -3.0, 3, 2, np.array([[0, 100, -1], [0, 0, 100]], "<i1"))
    msg, name, menc = decoded(core.Out(core.MAP_TOPIC, core.grid(g, T)))
    assert (name, menc) == ("foxglove.Grid", "protobuf")
    assert msg.frame_id == "map" and msg.column_count == 3 and msg.row_stride == 3 and msg.cell_stride == 1
    assert msg.cell_size.x == pytest.approx(0.05) and msg.cell_size.y == pytest.approx(0.05)
    assert (msg.pose.position.x, msg.pose.position.y) == (-4.0, -3.0) and msg.pose.orientation.w == 1.0
    assert list(np.frombuffer(msg.data, "<i1")) == [0, 100, -1, 0, 0, 100]  # row 0 = lowest y, as ours
    assert [(f.name, f.offset, f.type) for f in msg.fields] == [("occupancy", 0, 2)]  # INT8
    assert (msg.timestamp.seconds, msg.timestamp.nanos) == (1_700_000_000, 250_000_000)


def test_laser_scan_in_the_robots_frame_no_return_is_zero():
    s = m.LaserScan(1.3, 7, -math.pi / 2, math.pi / 2, math.pi / 2, 0.1, 10.0,
                    np.array([1.0, np.inf, np.nan, 2.0], "<f4"))
    msg, name, _ = decoded(core.Out("/r1/scan", core.laser_scan(s, "r1", T)))
    assert name == "foxglove.LaserScan" and msg.frame_id == "r1/base_link"
    assert list(msg.ranges) == [1.0, 0.0, 0.0, 2.0]
    assert msg.start_angle == pytest.approx(-math.pi / 2)
    assert msg.end_angle == pytest.approx(-math.pi / 2 + 3 * math.pi / 2)  # the last beam's angle
    assert msg.pose.orientation.w == 1.0


def test_odometry_is_a_pose_and_the_tf_tree_map_odom_base_link():
    o = m.Odometry(2.0, 1.5, -0.5, 0.3, 0.2, 0.0)
    view = core.ViewerCore("agv")
    outs = view.feed("agv/r0/odom", o, T)
    assert [x.topic for x in outs] == ["/r0/odom", "/tf"]
    pose, name, _ = decoded(outs[0])
    assert name == "foxglove.PoseInFrame" and pose.frame_id == "map"
    assert (pose.pose.position.x, pose.pose.position.y) == (1.5, -0.5) and yaw(pose.pose.orientation) == pytest.approx(0.3)
    tf, name, _ = decoded(outs[1])
    assert name == "foxglove.FrameTransforms"
    (a, b) = tf.transforms
    assert (a.parent_frame_id, a.child_frame_id) == ("map", "r0/odom")
    assert (a.translation.x, a.translation.y, a.rotation.w) == (0.0, 0.0, 1.0)
    assert (b.parent_frame_id, b.child_frame_id) == ("r0/odom", "r0/base_link")
    assert (b.translation.x, b.translation.y) == (1.5, -0.5) and yaw(b.rotation) == pytest.approx(0.3)


def test_plan_poses_head_to_the_next_point_and_the_waypoint_follows_nav_status():
    view = core.ViewerCore("agv")
    path = m.Path(2.0, "g1", "astar", "ok", np.array([[0, 0], [1, 0], [1, 1]], "<f4"))
    plan_out, wp_out = view.feed("agv/r0/waypoints", path, T)
    plan, name, _ = decoded(plan_out)
    assert name == "foxglove.PosesInFrame" and plan_out.topic == "/r0/plan" and plan.frame_id == "map"
    assert [(p.position.x, p.position.y) for p in plan.poses] == [(0, 0), (1, 0), (1, 1)]
    assert [yaw(p.orientation) for p in plan.poses] == pytest.approx([0.0, math.pi / 2, math.pi / 2])
    wp, name, _ = decoded(wp_out)
    assert name == "foxglove.SceneUpdate" and not wp.entities and wp.deletions[0].id == "r0/waypoint"  # no status yet
    outs = view.feed("agv/r0/nav_status", m.NavStatus(2.5, "g1", "driving", 1, 3, 1.7, ""), T)
    assert [x.topic for x in outs] == ["/r0/nav_status", "/r0/waypoint"]
    status, name, menc = decoded(outs[0])
    assert (name, menc) == ("NavStatus", "json") and status["state"] == "driving" and status["waypoint_index"] == 1
    wp, _, _ = decoded(outs[1])
    (e,) = wp.entities
    assert e.id == "r0/waypoint" and e.frame_id == "map"
    assert (e.spheres[0].pose.position.x, e.spheres[0].pose.position.y) == (1.0, 0.0)
    # the same index again: NavStatus only; reached (or another goal's path): the sphere goes
    assert [x.topic for x in view.feed("agv/r0/nav_status", m.NavStatus(2.6, "g1", "driving", 1, 3, 1.6, ""), T)] \
        == ["/r0/nav_status"]
    wp, _, _ = decoded(view.feed("agv/r0/nav_status", m.NavStatus(3.0, "g1", "reached", 2, 3, 0.1, ""), T)[1])
    assert not wp.entities and wp.deletions[0].id == "r0/waypoint"
    wp, _, _ = decoded(view.feed("agv/r0/nav_status", m.NavStatus(3.1, "g2", "driving", 0, 3, 3.0, ""), T)[1])
    assert not wp.entities


def test_goal_is_a_pose_in_the_map():
    (out,) = core.ViewerCore("agv").feed("agv/r2/goal", m.Goal(1.0, "g7", -2.5, 0.75), T)
    msg, name, _ = decoded(out)
    assert out.topic == "/r2/goal" and name == "foxglove.PoseInFrame" and msg.frame_id == "map"
    assert (msg.pose.position.x, msg.pose.position.y) == (-2.5, 0.75)


def test_movers_are_cylinders_with_constant_velocity_predicted_paths():
    mv = core.MoverView(1.0, 2.0, 0.5, -0.25, 0.25)
    pts = core.predicted_path(mv, horizon=4.5, step=0.5)
    assert len(pts) == 10 and pts[0] == (1.0, 2.0) and pts[-1] == pytest.approx((1.0 + 2.25, 2.0 - 1.125))
    msg, name, _ = decoded(core.Out("/r0/movers", core.movers([mv], "r0", T)))
    assert name == "foxglove.SceneUpdate"
    assert msg.deletions[0].type == 1  # All: the last update's movers go first
    (e,) = msg.entities
    assert e.frame_id == "map" and e.id == "r0/mover/0"
    c = e.cylinders[0]
    assert (c.pose.position.x, c.pose.position.y) == (1.0, 2.0) and c.size.x == pytest.approx(0.5)
    assert np.allclose([(p.x, p.y) for p in e.lines[0].points], pts)
    empty, _, _ = decoded(core.Out("/r0/movers", core.movers([], "r0", T)))
    assert not empty.entities and empty.deletions[0].type == 1


def test_the_view_tracks_a_moving_disc_in_the_scans_as_the_controller_does():
    from services.local_controller.movers import MoverTracker
    from tests.unit.test_controller_movers import AMIN, INC, N, scan_of

    view = core.ViewerCore("agv", tracker=MoverTracker)
    view.feed("agv/r0/odom", m.Odometry(0.0, 0.0, 0.0, 0.0, 0.0, 0.0), T)
    last = None
    for k in range(15):  # r = 0.25 m from (2, -1) up at 0.3 m/s, the robot still at the origin
        t = 0.1 * k
        r = scan_of((0.0, 0.0, 0.0), [(2.0, -1.0 + 0.3 * t, 0.25)]).astype("<f4")
        outs = view.feed("agv/r0/laser_scan", m.LaserScan(t, k, AMIN, AMIN + INC * (N - 1), INC, 0.1, 10.0, r), T)
        assert [x.topic for x in outs] == ["/r0/scan", "/r0/movers"]
        last = outs[1]
    msg, _, _ = decoded(last)
    (e,) = msg.entities
    p = e.cylinders[0].pose.position
    assert math.hypot(p.x - 2.0, p.y - (-1.0 + 0.3 * 1.4)) < 0.15
    line = e.lines[0].points
    assert line[-1].y - line[0].y == pytest.approx(0.3 * core.PREDICTION_HORIZON, abs=0.3)  # heading +y


def test_what_the_view_does_not_draw_and_the_robots_it_leaves_out():
    view = core.ViewerCore("agv", robots=("r0",))
    o = m.Odometry(1.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    assert view.feed("agv/r0/ground_truth", o, T) == []  # an Odometry, but not the odometry
    assert view.feed("agv/r0/cmd_vel", m.Twist(1.0, 0.1, 0.0), T) == []
    assert view.feed("agv/r1/odom", o, T) == []  # not one of --robots
    assert view.feed("other/r0/odom", o, T) == []  # another namespace
    assert view.feed("agv/policy/oddpg", m.PolicyWeights("oddpg", 1, "safetensors", b""), T) == []


def test_a_late_subscriber_gets_the_map_and_latched_topics_again_not_the_streams():
    view = core.ViewerCore("agv")
    g = m.OccupancyGrid(0.0, 0.05, 0.0, 0.0, 1, 1, np.zeros((1, 1), "<i1"))
    view.feed("agv/map", g, T)
    view.feed("agv/r0/goal", m.Goal(1.0, "g1", 1.0, 1.0), T)
    view.feed("agv/r0/odom", m.Odometry(1.0, 0.0, 0.0, 0.0, 0.0, 0.0), T)
    assert view.replay_latest("/map").topic == "/map" and view.replay_latest("/r0/goal").topic == "/r0/goal"
    assert view.replay_latest("/r0/odom") is None and view.replay_latest("/tf") is None
    assert view.replay_latest("/r0/plan") is None  # nothing yet


def test_the_schemas_are_the_sdks_own():
    import foxglove.messages as fm

    for out, cls in ((core.Out("/a", core.goal(m.Goal(0.0, "g", 0.0, 0.0), T)), fm.PoseInFrame),
                     (core.Out("/b", core.movers([], "r0", T)), fm.SceneUpdate)):
        name, enc, data, _ = core.channel_spec(out)
        s = cls.get_schema()
        assert (name, enc, data) == (s.name, s.encoding, bytes(s.data))


# ---------------------------------------------------------------------------- export


def test_foxglove_export_is_the_views_conversion(tmp_path):
    from tests.unit.test_recorder_core import one_of_each

    src = tmp_path / "src.mcap"
    rec = rec_core.McapRecorder(str(src))
    for i, (key, msg) in enumerate(one_of_each()):
        rec.add(key, codec.encode(msg), 1_000_000_000 * (i + 1))
    rec.close()
    dst = tmp_path / "fox.mcap"
    counts = export_foxglove(str(src), str(dst))
    assert counts["/tf"] == 1 and counts["/r0/odom"] == 1 and counts["/r0/scan"] == 1
    out = {}
    with open(dst, "rb") as f:
        for sch, ch, msg in make_reader(f).iter_messages():
            out[ch.topic] = (sch.name, sch.encoding, ch.message_encoding,
                             decoder(sch.name, sch.encoding, sch.data)(msg.data), msg.log_time, msg.publish_time,
                             sch.data)
    protobuf = {t: v[0] for t, v in out.items() if v[1] == "protobuf"}
    assert protobuf == {"/map": "foxglove.Grid", "/r0/scan": "foxglove.LaserScan", "/r0/odom": "foxglove.PoseInFrame",
                        "/tf": "foxglove.FrameTransforms", "/r0/plan": "foxglove.PosesInFrame",
                        "/r0/waypoint": "foxglove.SceneUpdate", "/r0/goal": "foxglove.PoseInFrame",
                        "/r0/movers": "foxglove.SceneUpdate"}
    assert all(v[2] == "protobuf" for t, v in out.items() if t in protobuf)
    # byte for byte the schema the live view advertises
    assert out["/map"][6] == core.channel_spec(core.Out("/map", core.grid(
        m.OccupancyGrid(0.0, 1.0, 0.0, 0.0, 1, 1, np.zeros((1, 1), "<i1")), 0)))[2]
    scan = out["/r0/scan"][3]
    assert list(scan.ranges) == [1.0, 0.0, 2.0] and scan.frame_id == "r0/base_link"
    assert scan.end_angle == pytest.approx(math.pi / 2)
    pose = out["/r0/odom"]
    assert (pose[3].pose.position.x, pose[3].pose.position.y) == (0.5, -0.5)
    assert pose[4] == 1_000_000_000 and pose[5] == 1_250_000_000  # log time = receive, publish = sim stamp
    assert list(np.frombuffer(out["/map"][3].data, "<i1")) == [0, 100, -1, 0, 0, 100]
    assert len(out["/r0/plan"][3].poses) == 3 and out["/r0/plan"][3].poses[2].position.x == 4.0
    status = out["/r0/nav_status"]
    assert status[:3] == ("NavStatus", "jsonschema", "json") and status[3]["state"] == "driving"
    # what the view does not draw stays on its key as JSON
    assert out["agv/r0/cmd_vel"][:3] == ("Twist", "jsonschema", "json")
    import base64
    assert out["agv/policy/oddpg"][3]["blob"] == base64.b64encode(b"\x00\x01weights").decode()
    assert "agv/r0/odom" not in out and "agv/r0/laser_scan" not in out


# ---------------------------------------------------------------------------- layout


def test_the_shipped_layout_opens_on_the_3d_panel_with_every_topic():
    with open(lay.SHIPPED) as f:
        text = f.read()
    assert text == lay.layout_json(("r0",)), "services/viewer/layout.json is stale: write it with layout_json()"
    layout = json.loads(text)
    first = layout["content"]["items"][0]["content"]
    assert first["panelType"] == "ThreeDee" and first["config"]["followTf"] == "map"
    named = lay.topics_of(layout)
    assert set(core.all_topics(["r0"])) - {core.TF_TOPIC} <= named
    assert set(first["config"]["transforms"]) == {"r0/odom", "r0/base_link"}  # the tf tree's frames
    two = json.loads(lay.layout_json(("r0", "r1")))
    assert set(core.all_topics(["r0", "r1"])) - {core.TF_TOPIC} <= lay.topics_of(two)


def test_robot_of_names_the_robot_of_per_robot_keys_only():
    from common.keys import Keys, robot_of

    k = Keys("agv", "r7")
    assert [robot_of(x) for x in (k.odom, k.laser_scan, k.goal, k.nav_status, k.waypoints)] == ["r7"] * 5
    assert [robot_of(x) for x in (k.map, k.policy("sac"), k.experience("oddpg", "a0"), "agv/r7/unknown")] == [None] * 4
