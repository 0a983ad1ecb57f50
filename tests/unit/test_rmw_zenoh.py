"""Key expressions, liveliness tokens and attachments against rmw_zenoh's design document.

The expected strings are the examples in github.com/ros2/rmw_zenoh docs/design.md at commit
2feea92b2e423b74ae2a4c0171c56ac851db45af ("Topic and Service name mapping to Zenoh key
expressions", "Graph Cache", "Publishers"), copied as they stand there. (The document labels its token
examples "with ROS_DOMAIN_ID=0 by default" while they read domain 2; the strings are what is tested.)
"""

import pytest

from common import keys
from common import rmw_zenoh as rz

STRING_HASH = "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18"
ADD_TWO_INTS_HASH = "RIHS01_e118de6bf5eeb66a2491b5bda11202e7b68f198d6f67922cf30364858239c81a"
STRING = "std_msgs/msg/String"
ADD_TWO_INTS = "example_interfaces/srv/AddTwoInts"

# (domain, fully qualified name, type, hash, the design document's key expression)
TOPIC_KEYS = [
    (0, "/chatter", STRING, STRING_HASH,
     "0/chatter/std_msgs::msg::dds_::String_/RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18"),
    (0, "/robot1/chatter", STRING, STRING_HASH,
     "0/robot1/chatter/std_msgs::msg::dds_::String_/"
     "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18"),
    (2, "/add_two_ints", ADD_TWO_INTS, ADD_TWO_INTS_HASH,
     "2/add_two_ints/example_interfaces::srv::dds_::AddTwoInts_/"
     "RIHS01_e118de6bf5eeb66a2491b5bda11202e7b68f198d6f67922cf30364858239c81a"),
]


@pytest.mark.parametrize("domain,fqn,ros_type,type_hash,expected", TOPIC_KEYS)
def test_topic_key_expressions_match_the_design_document(domain, fqn, ros_type, type_hash, expected):
    assert rz.topic_keyexpr(domain, fqn, ros_type, type_hash) == expected
    assert keys.ros2.topic_keyexpr(domain, fqn, ros_type, type_hash) == expected  # keys.py re-exports it


# (zid, node id, entity id, kind, node name, topic, type, hash, qos, the design document's token)
TOKENS = [
    ("aac3178e146ba6f1fc6e6a4085e77f21", 0, 0, "NN", "listener", None, None, None, None,
     "@ros2_lv/2/aac3178e146ba6f1fc6e6a4085e77f21/0/0/NN/%/%/listener"),
    ("aac3178e146ba6f1fc6e6a4085e77f21", 0, 10, "MS", "listener", "/chatter", STRING, STRING_HASH, rz.DEFAULT_QOS,
     "@ros2_lv/2/aac3178e146ba6f1fc6e6a4085e77f21/0/10/MS/%/%/listener/%chatter/std_msgs::msg::dds_::String_/"
     "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18/::,10:,:,:,,"),
    ("8b20917502ee955ac4476e0266340d5c", 0, 10, "MP", "talker", "/chatter", STRING, STRING_HASH,
     rz.RosQos(depth=7),
     "@ros2_lv/2/8b20917502ee955ac4476e0266340d5c/0/10/MP/%/%/talker/%chatter/std_msgs::msg::dds_::String_/"
     "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18/::,7:,:,:,,"),
    ("f9980ee0495eaafb3e38f0d19e2eae12", 0, 10, "SS", "add_two_ints_server", "/add_two_ints", ADD_TWO_INTS,
     ADD_TWO_INTS_HASH, rz.DEFAULT_QOS,
     "@ros2_lv/2/f9980ee0495eaafb3e38f0d19e2eae12/0/10/SS/%/%/add_two_ints_server/%add_two_ints/"
     "example_interfaces::srv::dds_::AddTwoInts_/"
     "RIHS01_e118de6bf5eeb66a2491b5bda11202e7b68f198d6f67922cf30364858239c81a/::,10:,:,:,,"),
    ("e1dc8d1b45ae8717fce78689cc655685", 0, 10, "SC", "add_two_ints_client", "/add_two_ints", ADD_TWO_INTS,
     ADD_TWO_INTS_HASH, rz.DEFAULT_QOS,
     "@ros2_lv/2/e1dc8d1b45ae8717fce78689cc655685/0/10/SC/%/%/add_two_ints_client/%add_two_ints/"
     "example_interfaces::srv::dds_::AddTwoInts_/"
     "RIHS01_e118de6bf5eeb66a2491b5bda11202e7b68f198d6f67922cf30364858239c81a/::,10:,:,:,,"),
]


@pytest.mark.parametrize("zid,nid,eid,kind,name,topic,ros_type,type_hash,qos,expected", TOKENS)
def test_liveliness_tokens_match_the_design_document(zid, nid, eid, kind, name, topic, ros_type, type_hash, qos,
                                                     expected):
    node = rz.NodeInfo(domain_id=2, zid=zid, node_id=nid, name=name)
    if kind == "NN":
        token = rz.node_token(node)
    else:
        token = rz.entity_token(node, eid, kind, topic, ros_type, type_hash, qos)
    assert token == expected
    info = rz.parse_token(token)  # and it reads back as rmw_zenoh's graph cache reads it
    assert (info.domain_id, info.zid, info.kind, info.node_name, info.namespace, info.enclave) == \
        (2, zid, kind, name, "/", "/")
    if kind != "NN":
        assert (info.topic, info.dds_type, info.type_hash) == (topic, rz.dds_type_name(ros_type), type_hash)


# the compact QoS string (liveliness_utils.cpp qos_to_keyexpr) against rmw_zenoh's default QoS
QOS = [
    (rz.RMW_ZENOH_DEFAULT_QOS, "::,:,:,:,,"),
    (rz.DEFAULT_QOS, "::,10:,:,:,,"),
    (rz.SENSOR_DATA_QOS, "2::,5:,:,:,,"),
    (rz.LATCHED_QOS, ":1:,1:,:,:,,"),
    (rz.TF_QOS, "::,100:,:,:,,"),
    (rz.RosQos(rz.Reliability.BEST_EFFORT, rz.Durability.TRANSIENT_LOCAL, rz.History.KEEP_ALL, 42), "2:1:2,:,:,:,,"),
]


@pytest.mark.parametrize("qos,expected", QOS)
def test_compact_qos_strings(qos, expected):
    assert rz.qos_to_keyexpr(qos) == expected


@pytest.mark.parametrize("ros_type,dds", [
    ("sensor_msgs/msg/LaserScan", "sensor_msgs::msg::dds_::LaserScan_"),
    ("nav_msgs/msg/Odometry", "nav_msgs::msg::dds_::Odometry_"),
    ("tf2_msgs/msg/TFMessage", "tf2_msgs::msg::dds_::TFMessage_"),
    ("geometry_msgs/msg/PoseStamped", "geometry_msgs::msg::dds_::PoseStamped_"),
    ("example_interfaces/srv/AddTwoInts", "example_interfaces::srv::dds_::AddTwoInts_"),
])
def test_dds_type_names(ros_type, dds):
    assert rz.dds_type_name(ros_type) == dds


@pytest.mark.parametrize("name,ns,fqn", [("scan", "/", "/scan"), ("scan", "/robot1", "/robot1/scan"),
                                         ("scan", "robot1/", "/robot1/scan"), ("/tf", "/robot1", "/tf")])
def test_fully_qualified_names(name, ns, fqn):
    assert rz.fully_qualified(name, ns) == fqn


def test_namespaced_tokens_mangle_the_namespace():
    node = rz.NodeInfo(0, "ab12", 0, "agv_bridge", namespace="/fleet/r1")
    token = rz.entity_token(node, 3, "MP", "/fleet/r1/scan", "sensor_msgs/msg/LaserScan", "RIHS01_" + "0" * 64,
                            rz.SENSOR_DATA_QOS)
    assert token.startswith("@ros2_lv/0/ab12/0/3/MP/%/%fleet%r1/agv_bridge/%fleet%r1%scan/")
    assert rz.topic_keyexpr(0, "/fleet/r1/scan", "sensor_msgs/msg/LaserScan", "RIHS01_" + "0" * 64).startswith(
        "0/fleet/r1/scan/sensor_msgs::msg::dds_::LaserScan_/")


@pytest.mark.parametrize("bad", [
    lambda: rz.dds_type_name("LaserScan"),
    lambda: rz.topic_keyexpr(0, "scan", "sensor_msgs/msg/LaserScan", "RIHS01_" + "0" * 64),
    lambda: rz.topic_keyexpr(0, "/scan", "sensor_msgs/msg/LaserScan", "RIHS01_xyz"),
    lambda: rz.fully_qualified("sc an"),
    lambda: rz.node_token(rz.NodeInfo(0, "not-hex", 0, "n")),
    lambda: rz.node_token(rz.NodeInfo(0, "ab", 0, "bad/name")),
    lambda: rz.parse_token("@ros2_lv/0/ab/0/0/NN/%/%"),
    lambda: rz.parse_token("@ros2_lv/0/ab/0/1/MP/%/%/n/%scan"),
    lambda: rz.decode_attachment(b"\x00" * 32),
])
def test_malformed_names_and_tokens_are_refused(bad):
    with pytest.raises(ValueError):
        bad()


def test_attachment_layout_is_the_zenoh_ext_serializers():
    """design.md "Publishers": int64 seq LE, int64 timestamp LE, 1-byte GID length (16), 16-byte GID:
    exactly what zenoh-ext's serializer writes for (int64, int64, bytes), as rmw_zenoh's C++ does."""
    import zenoh.ext

    gid = bytes(range(16))
    data = rz.encode_attachment(7, 1_700_000_000_123_456_789, gid)
    assert len(data) == rz.ATTACHMENT_SIZE == 33
    assert data == zenoh.ext.z_serialize((zenoh.ext.Int64(7), zenoh.ext.Int64(1_700_000_000_123_456_789), gid)).to_bytes()
    back = rz.decode_attachment(data)
    assert (back.sequence_number, back.source_timestamp_ns, back.gid) == (7, 1_700_000_000_123_456_789, gid)
    s, t, g = zenoh.ext.z_deserialize(tuple[zenoh.ext.Int64, zenoh.ext.Int64, bytes], zenoh.ZBytes(data))
    assert (int(s), int(t), g) == (7, 1_700_000_000_123_456_789, gid)


def test_gid_is_the_xxh3_128_of_the_token():
    import xxhash

    token = TOKENS[2][-1]
    gid = rz.entity_gid(token)
    assert len(gid) == 16
    digest = xxhash.xxh3_128_digest(token.encode())  # canonical (big-endian) form: high64 then low64
    assert gid == digest[8:][::-1] + digest[:8][::-1]
    assert rz.entity_gid(TOKENS[1][-1]) != gid
