"""ROS 2 key expressions, liveliness tokens and sample attachments as ``rmw_zenoh`` builds them.

This is the one place (besides common/keys.py, which re-exports it as ``keys.ros2``) where a key
expression for the ROS 2 side is built. Everything here is pure: strings and bytes in, strings
and bytes out, no zenoh session.

Pinned to ``rmw_zenoh`` (ROS 2 Jazzy 0.2.4 and later, Kilted, Rolling) as its design document
describes it: ``docs/design.md`` of github.com/ros2/rmw_zenoh at commit
2feea92b2e423b74ae2a4c0171c56ac851db45af, sections "Topic and Service name mapping to Zenoh key
expressions", "Graph Cache" and "Publishers", checked against the implementation in
``rmw_zenoh_cpp/src/detail/liveliness_utils.cpp`` (commit 3411fdec149fe0c932f24d4d79ef908eb81d7482:
``TopicInfo``, ``Entity``, ``qos_to_keyexpr``, ``mangle_name``), ``qos.cpp`` (the default QoS the
compact QoS string is relative to), ``type_support_common.cpp`` (the DDS type name) and
``attachment_helpers.cpp`` (commit 534747dca92adf15e1b1b975123037ca278db5ba: the attachment).

- Topic key expression: ``<domain_id>/<fully_qualified_name without its leading and trailing
  slash>/<dds type name>/<type hash>``, e.g.
  ``0/chatter/std_msgs::msg::dds_::String_/RIHS01_df66...1a18``. The DDS type name of
  ``pkg/msg/Name`` is ``pkg::msg::dds_::Name_``; the type hash is ``RIHS01_<sha256 hex>`` (REP-2016, over the REP-2011 type description).
- Liveliness tokens (each ``/`` of a name replaced by ``%``; an empty enclave or namespace is ``%``)::

      @ros2_lv/<domain>/<zid>/<node_id>/<node_id>/NN/<enclave>/<namespace>/<node_name>
      @ros2_lv/<domain>/<zid>/<node_id>/<entity_id>/<MP|MS|SS|SC>/<enclave>/<namespace>/<node_name>/
          <mangled fully qualified name>/<dds type name>/<type hash>/<qos>

  ``<zid>`` is the zenoh session id as zenoh prints it; node and entity ids are decimal numbers,
  unique within the session. ``<qos>`` is ``qos_to_keyexpr``: each policy written only where it
  differs from rmw_zenoh's default (reliable, volatile, keep_last depth 42, infinite durations).
- Attachment on every sample (the Jazzy 0.2.4+ layout; 0.2.3 and earlier put a string before each
  field, and are not supported): int64 sequence number (little endian, from 1), int64 source
  timestamp (ns since the UNIX epoch, little endian), one byte 16 (the GID's length, a zenoh-ext
  serializer sequence length) and the 16-byte GID. rmw_zenoh's GID of an entity is the XXH3-128 of
  its liveliness token, low 64 bits first, each half in little-endian order.
"""

from __future__ import annotations

import re
import struct
from dataclasses import dataclass
from enum import IntEnum

RMW_ZENOH_DESIGN = "github.com/ros2/rmw_zenoh docs/design.md @ 2feea92b2e423b74ae2a4c0171c56ac851db45af"
RMW_ZENOH_VERSIONS = "rmw_zenoh_cpp 0.2.4+ (ROS 2 Jazzy), Kilted, Rolling"
ADMIN_SPACE = "@ros2_lv"
GID_SIZE = 16
ATTACHMENT_SIZE = 8 + 8 + 1 + GID_SIZE

_ROS_TYPE = re.compile(r"^([A-Za-z][A-Za-z0-9_]*)/(msg|srv|action)/([A-Za-z][A-Za-z0-9_]*)$")
_ROS_NAME = re.compile(r"^(/[A-Za-z_][A-Za-z0-9_]*)+$")
_TYPE_HASH = re.compile(r"^RIHS01_[0-9a-f]{64}$")


class EntityKind:
    NODE = "NN"
    PUBLISHER = "MP"
    SUBSCRIPTION = "MS"
    SERVICE = "SS"
    CLIENT = "SC"


class Reliability(IntEnum):  # rmw_qos_reliability_policy_e
    SYSTEM_DEFAULT = 0
    RELIABLE = 1
    BEST_EFFORT = 2


class Durability(IntEnum):  # rmw_qos_durability_policy_e
    SYSTEM_DEFAULT = 0
    TRANSIENT_LOCAL = 1
    VOLATILE = 2


class History(IntEnum):  # rmw_qos_history_policy_e
    SYSTEM_DEFAULT = 0
    KEEP_LAST = 1
    KEEP_ALL = 2


@dataclass(frozen=True)
class RosQos:
    """The QoS policies rmw_zenoh encodes in a token (durations are always rmw's infinite here)."""

    reliability: Reliability = Reliability.RELIABLE
    durability: Durability = Durability.VOLATILE
    history: History = History.KEEP_LAST
    depth: int = 10


# rmw_zenoh_cpp/src/detail/qos.cpp: QoS::QoS()
RMW_ZENOH_DEFAULT_QOS = RosQos(Reliability.RELIABLE, Durability.VOLATILE, History.KEEP_LAST, 42)
SENSOR_DATA_QOS = RosQos(Reliability.BEST_EFFORT, Durability.VOLATILE, History.KEEP_LAST, 5)  # rmw_qos_profile_sensor_data
DEFAULT_QOS = RosQos()  # rmw_qos_profile_default: reliable, volatile, keep_last 10
LATCHED_QOS = RosQos(Reliability.RELIABLE, Durability.TRANSIENT_LOCAL, History.KEEP_LAST, 1)  # map_server's /map
TF_QOS = RosQos(depth=100)  # tf2_ros::DynamicBroadcasterQoS


def dds_type_name(ros_type: str) -> str:
    """``sensor_msgs/msg/LaserScan`` -> ``sensor_msgs::msg::dds_::LaserScan_``."""
    m = _ROS_TYPE.match(ros_type)
    if not m:
        raise ValueError(f"ROS type {ros_type!r} is not pkg/msg/Name")
    pkg, kind, name = m.groups()
    return f"{pkg}::{kind}::dds_::{name}_"


def check_type_hash(type_hash: str) -> str:
    if not _TYPE_HASH.match(type_hash):
        raise ValueError(f"type hash {type_hash!r} is not RIHS01_<64 hex digits>")
    return type_hash


def fully_qualified(name: str, namespace: str = "/") -> str:
    """The fully qualified name of a topic: ``scan`` in ``/robot1`` is ``/robot1/scan``."""
    ns = "/" + namespace.strip("/") if namespace.strip("/") else ""
    fqn = name if name.startswith("/") else f"{ns}/{name}"
    if not _ROS_NAME.match(fqn):
        raise ValueError(f"ROS name {fqn!r} is not a valid fully qualified name")
    return fqn


def check_namespace(namespace: str) -> str:
    """A ROS namespace: "/" or "/a/b" (letters, digits, '_'; a token stays plain key chunks)."""
    if namespace != "/" and not _ROS_NAME.match(namespace):
        raise ValueError(f"ROS namespace {namespace!r} must be '/' or like '/robot1'")
    return namespace


def check_node_name(name: str) -> str:
    if not re.match(r"^[A-Za-z_][A-Za-z0-9_]*$", name or ""):
        raise ValueError(f"ROS node name {name!r} must be letters, digits and '_', not starting with a digit")
    return name


def mangle(name: str) -> str:
    """liveliness_utils.cpp mangle_name: every ``/`` becomes ``%``."""
    return name.replace("/", "%")


def demangle(name: str) -> str:
    return name.replace("%", "/")


def topic_keyexpr(domain_id: int, fqn: str, ros_type: str, type_hash: str) -> str:
    """The key expression a topic's samples travel on (liveliness_utils.cpp TopicInfo)."""
    if not _ROS_NAME.match(fqn):
        raise ValueError(f"ROS name {fqn!r} is not a valid fully qualified name")
    return f"{int(domain_id)}/{fqn.strip('/')}/{dds_type_name(ros_type)}/{check_type_hash(type_hash)}"


def qos_to_keyexpr(qos: RosQos) -> str:
    """liveliness_utils.cpp qos_to_keyexpr: ``reliability:durability:history,depth:deadline_s,ns:
    lifespan_s,ns:liveliness,lease_s,lease_ns``, each value left empty where it is the default.
    Deadline, lifespan and liveliness here are always the defaults (infinite, automatic)."""
    d = RMW_ZENOH_DEFAULT_QOS

    def differ(v: int, default: int) -> str:
        return "" if v == default else str(int(v))

    return (f"{differ(qos.reliability, d.reliability)}:{differ(qos.durability, d.durability)}:"
            f"{differ(qos.history, d.history)},{differ(qos.depth, d.depth)}:,:,:,,")


@dataclass(frozen=True)
class NodeInfo:
    domain_id: int
    zid: str
    node_id: int
    name: str
    namespace: str = "/"
    enclave: str = "/"


def node_token(node: NodeInfo) -> str:
    """The ``NN`` token of a node (entity id = node id, as rmw_zenoh declares it)."""
    return _token(node, node.node_id, EntityKind.NODE)


def entity_token(node: NodeInfo, entity_id: int, kind: str, fqn: str, ros_type: str, type_hash: str,
                 qos: RosQos) -> str:
    """The token of a publisher (MP), subscription (MS), service (SS) or client (SC) of ``node``."""
    if kind not in (EntityKind.PUBLISHER, EntityKind.SUBSCRIPTION, EntityKind.SERVICE, EntityKind.CLIENT):
        raise ValueError(f"entity kind {kind!r} is not MP, MS, SS or SC")
    if not _ROS_NAME.match(fqn):
        raise ValueError(f"ROS name {fqn!r} is not a valid fully qualified name")
    topic = f"{mangle(fqn)}/{dds_type_name(ros_type)}/{check_type_hash(type_hash)}/{qos_to_keyexpr(qos)}"
    return f"{_token(node, entity_id, kind)}/{topic}"


def _token(node: NodeInfo, entity_id: int, kind: str) -> str:
    if not re.match(r"^[0-9a-f]+$", node.zid):
        raise ValueError(f"zenoh id {node.zid!r} is not hexadecimal")
    return (f"{ADMIN_SPACE}/{int(node.domain_id)}/{node.zid}/{int(node.node_id)}/{int(entity_id)}/{kind}/"
            f"{mangle(check_namespace(node.enclave))}/{mangle(check_namespace(node.namespace))}/"
            f"{check_node_name(node.name)}")


def graph_keyexpr(domain_id: int) -> str:
    """Every token of a domain (liveliness_utils.cpp subscription_token)."""
    return f"{ADMIN_SPACE}/{int(domain_id)}/**"


def domain_keyexprs(domain_id: int) -> tuple[str, ...]:
    """Every key a ROS 2 domain's traffic uses: its topics (``<domain>/**``), what zenoh-ext's
    advanced publishers and subscribers (transient local) add under a topic (``@adv`` is a verbatim
    chunk, which ``**`` does not match) and its graph of liveliness tokens."""
    d = int(domain_id)
    return (f"{d}/**", f"{d}/**/@adv/**", graph_keyexpr(d))


@dataclass(frozen=True)
class TokenInfo:
    """A liveliness token taken apart (what rmw_zenoh's graph cache reads from it)."""

    domain_id: int
    zid: str
    node_id: str
    entity_id: str
    kind: str
    enclave: str
    namespace: str
    node_name: str
    topic: str | None = None
    dds_type: str | None = None
    type_hash: str | None = None
    qos: str | None = None


def parse_token(token: str) -> TokenInfo:
    """liveliness_utils.cpp Entity::make(keyexpr): at least 9 non-empty parts; 13 for non-nodes."""
    parts = token.split("/")
    if len(parts) < 9 or any(not p for p in parts) or parts[0] != ADMIN_SPACE:
        raise ValueError(f"not an rmw_zenoh liveliness token: {token!r}")
    kind = parts[5]
    if kind not in ("NN", "MP", "MS", "SS", "SC"):
        raise ValueError(f"unknown entity kind {kind!r} in {token!r}")
    base = dict(domain_id=int(parts[1]), zid=parts[2], node_id=parts[3], entity_id=parts[4], kind=kind,
                enclave=demangle(parts[6]), namespace=demangle(parts[7]), node_name=demangle(parts[8]))
    if kind == "NN":
        return TokenInfo(**base)
    if len(parts) != 13:
        raise ValueError(f"a {kind} token needs 13 parts, not {len(parts)}: {token!r}")
    return TokenInfo(**base, topic=demangle(parts[9]), dds_type=parts[10], type_hash=parts[11], qos=parts[12])


def entity_gid(token: str) -> bytes:
    """rmw_zenoh's GID of an entity: XXH3-128 of its token, low 64 bits then high 64 bits, each in
    little-endian order (the memcpy of the two uint64 halves on a little-endian host)."""
    import xxhash

    h = xxhash.xxh3_128_intdigest(token.encode())
    return (h & (2**64 - 1)).to_bytes(8, "little") + (h >> 64).to_bytes(8, "little")


def encode_attachment(sequence_number: int, source_timestamp_ns: int, gid: bytes) -> bytes:
    """The attachment rmw_zenoh puts on every sample (attachment_helpers.cpp serialize_to_zbytes)."""
    if len(gid) != GID_SIZE:
        raise ValueError(f"a GID has {GID_SIZE} bytes, not {len(gid)}")
    return struct.pack("<qqB", sequence_number, source_timestamp_ns, GID_SIZE) + bytes(gid)


@dataclass(frozen=True)
class Attachment:
    sequence_number: int
    source_timestamp_ns: int
    gid: bytes


def decode_attachment(data: bytes) -> Attachment:
    """The inverse of :func:`encode_attachment`; anything else raises ValueError."""
    if len(data) != ATTACHMENT_SIZE or data[16] != GID_SIZE:
        raise ValueError(f"not an rmw_zenoh attachment ({len(data)} bytes; want {ATTACHMENT_SIZE}, gid length 16)")
    seq, ts = struct.unpack_from("<qq", data)
    return Attachment(seq, ts, bytes(data[17:]))
