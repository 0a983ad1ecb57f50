"""The only place key expressions are built (DESIGN.md section 2).

The ROS 2 bridge's keys and liveliness tokens follow rmw_zenoh's format, not ours: they are built in
common/rmw_zenoh.py, which this module re-exports as ``keys.ros2``.

``Keys(ns, robot)`` gives every key of one robot; ``message_for_key`` tells which message type a
concrete key carries, so tools like ``agv echo`` and the codec agree on what a key may hold.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

from common import messages as m
from common import rmw_zenoh as ros2  # noqa: F401  # the ROS 2 side's keys (rmw_zenoh's format), built there

DEFAULT_NS = "agv"
DEFAULT_ROBOT = "r0"
_CHUNK = re.compile(r"^[A-Za-z0-9_\-.]+$")
ACK_LEAF = "ack"  # {ns}/experience/{algo}/ack: never an actor's name


def check_chunk(value: str, what: str) -> str:
    """A namespace, robot, service or actor name must be one plain key chunk (no / * $ ? #)."""
    if not _CHUNK.match(value or ""):
        raise ValueError(f"{what} {value!r} must be letters, digits, '_', '-' or '.', and not empty")
    return value


@dataclass(frozen=True)
class Keys:
    ns: str = DEFAULT_NS
    robot: str = DEFAULT_ROBOT

    def __post_init__(self) -> None:
        check_chunk(self.ns, "namespace")
        check_chunk(self.robot, "robot")

    # per-robot topics
    def _r(self, leaf: str) -> str:
        return f"{self.ns}/{self.robot}/{leaf}"

    @property
    def odom(self) -> str:
        return self._r("odom")

    @property
    def laser_scan(self) -> str:
        return self._r("laser_scan")

    @property
    def cmd_vel(self) -> str:
        return self._r("cmd_vel")

    @property
    def goal(self) -> str:
        return self._r("goal")

    @property
    def waypoints(self) -> str:
        return self._r("waypoints")

    @property
    def replan(self) -> str:
        return self._r("replan")

    @property
    def nav_status(self) -> str:
        return self._r("nav_status")

    @property
    def sim_reset(self) -> str:
        return self._r("sim/reset")

    @property
    def ground_truth(self) -> str:
        """The sim's true pose (an Odometry), published only with odometry noise on: for evaluation
        and mapping checks, never read by a controller, planner or mapper (DESIGN.md section 7)."""
        return self._r("ground_truth")

    @property
    def pose(self) -> str:
        """The mapper's / localiser's corrected pose (a PoseEstimate, map frame)."""
        return self._r("pose")

    # namespace-wide topics
    @property
    def map(self) -> str:
        return f"{self.ns}/map"

    def experience(self, algo: str, actor: str) -> str:
        if actor == ACK_LEAF:
            raise ValueError(f"actor name {actor!r} is reserved (the trainer's acknowledgements)")
        return f"{self.ns}/experience/{check_chunk(algo, 'algo')}/{check_chunk(actor, 'actor')}"

    def experience_ack(self, algo: str) -> str:
        """The trainer's ExperienceAck (durable seq per actor stream); it shares the experience branch."""
        return f"{self.ns}/experience/{check_chunk(algo, 'algo')}/{ACK_LEAF}"

    def experience_all(self, algo: str = "*") -> str:
        return f"{self.ns}/experience/{algo}/*"

    def episodes(self, algo: str, actor: str) -> str:
        return f"{self.ns}/episodes/{check_chunk(algo, 'algo')}/{check_chunk(actor, 'actor')}"

    def episodes_all(self, algo: str = "*") -> str:
        return f"{self.ns}/episodes/{algo}/*"

    def policy(self, algo: str) -> str:
        return f"{self.ns}/policy/{check_chunk(algo, 'algo')}"

    def alive(self, service: str, node_id: str) -> str:
        return f"{self.ns}/alive/{check_chunk(service, 'service')}/{check_chunk(node_id, 'node id')}"

    @property
    def alive_all(self) -> str:
        return f"{self.ns}/alive/**"

    def robot_alive(self, service: str, node_id: str) -> str:
        """The second token of a node that serves this robot (``agv topics`` shows who serves whom)."""
        return f"{self.ns}/{self.robot}/alive/{check_chunk(service, 'service')}/{check_chunk(node_id, 'node id')}"

    @property
    def robot_alive_all(self) -> str:
        return f"{self.ns}/*/alive/*/*"

    @property
    def everything(self) -> str:
        return f"{self.ns}/**"

    def for_robot(self, robot: str) -> Keys:
        return Keys(self.ns, robot)


ANY = "*"  # one key chunk of any value
REPLAY_SUFFIX = "-replay"


def replay_namespace(ns: str = DEFAULT_NS) -> str:
    """Where ``agv replay --into`` republishes a recording of ``ns`` on a router with roles: the replay
    role may put there only, so a recording never feeds a live stack's sensors or commands."""
    return check_chunk(f"{check_chunk(ns, 'namespace')}{REPLAY_SUFFIX}", "namespace")


def in_namespace(key: str, ns: str) -> str:
    """``key`` (``{ns}/...``) moved to namespace ``ns``: its first chunk replaced."""
    check_chunk(ns, "namespace")
    _, sep, rest = key.partition("/")
    return f"{ns}/{rest}" if sep else ns


@dataclass(frozen=True)
class KeyPatterns:
    """Key expressions that match a key of every robot, algorithm, actor or node of one namespace:
    what a router's access-control rule names (services/security/roles.py). A concrete key from
    :class:`Keys` of the same namespace is included in the pattern of the same name."""

    ns: str = DEFAULT_NS

    def __post_init__(self) -> None:
        check_chunk(self.ns, "namespace")

    def _r(self, leaf: str) -> str:
        return f"{self.ns}/{ANY}/{leaf}"

    odom = property(lambda self: self._r("odom"))
    laser_scan = property(lambda self: self._r("laser_scan"))
    ground_truth = property(lambda self: self._r("ground_truth"))
    pose = property(lambda self: self._r("pose"))
    cmd_vel = property(lambda self: self._r("cmd_vel"))
    goal = property(lambda self: self._r("goal"))
    waypoints = property(lambda self: self._r("waypoints"))
    replan = property(lambda self: self._r("replan"))
    nav_status = property(lambda self: self._r("nav_status"))
    sim_reset = property(lambda self: self._r("sim/reset"))
    map = property(lambda self: Keys(self.ns).map)
    experience = property(lambda self: Keys(self.ns).experience_all())  # the trainer's acks included
    experience_ack = property(lambda self: f"{self.ns}/experience/{ANY}/{ACK_LEAF}")
    episodes = property(lambda self: Keys(self.ns).episodes_all())
    policy = property(lambda self: f"{self.ns}/policy/{ANY}")
    alive_all = property(lambda self: Keys(self.ns).alive_all)
    robot_alive_all = property(lambda self: Keys(self.ns).robot_alive_all)
    everything = property(lambda self: Keys(self.ns).everything)
    replay_everything = property(lambda self: Keys(replay_namespace(self.ns)).everything)

    def alive(self, service: str) -> str:
        """Every liveliness token of ``service``: ``{ns}/alive/{service}/*``."""
        return f"{self.ns}/alive/{check_chunk(service, 'service')}/{ANY}"

    def robot_alive(self, service: str) -> str:
        """Every per-robot token of ``service``: ``{ns}/*/alive/{service}/*``."""
        return f"{self.ns}/{ANY}/alive/{check_chunk(service, 'service')}/{ANY}"


_ROBOT_LEAVES: dict[str, type[m.Message]] = {
    "odom": m.Odometry,
    "ground_truth": m.Odometry,
    "laser_scan": m.LaserScan,
    "cmd_vel": m.Twist,
    "goal": m.Goal,
    "waypoints": m.Path,
    "replan": m.Replan,
    "nav_status": m.NavStatus,
    "pose": m.PoseEstimate,
}
_NS_BRANCHES: dict[str, type[m.Message]] = {
    "experience": m.ExperienceBatch,
    "episodes": m.EpisodeSummary,
    "policy": m.PolicyWeights,
}


def message_for_key(key: str) -> type[m.Message] | None:
    """The message type a concrete key carries, or None for keys outside the contract."""
    parts = key.split("/")
    if len(parts) == 2 and parts[1] == "map":
        return m.OccupancyGrid
    if len(parts) == 3 and parts[2] in _ROBOT_LEAVES:
        return _ROBOT_LEAVES[parts[2]]
    if len(parts) == 4 and parts[1] == "experience" and parts[3] == ACK_LEAF:
        return m.ExperienceAck
    if len(parts) >= 3 and parts[1] in _NS_BRANCHES:
        return _NS_BRANCHES[parts[1]]
    return None


def robot_of(key: str) -> str | None:
    """The robot of a per-robot topic key ``{ns}/{robot}/{leaf}`` (odom, laser_scan, ...), else None."""
    parts = key.split("/")
    return parts[1] if len(parts) == 3 and parts[2] in _ROBOT_LEAVES else None


def parse_robot_alive(key: str) -> tuple[str, str, str] | None:
    """(robot, service, id) from a token ``{ns}/{robot}/alive/{service}/{id}``."""
    parts = key.split("/")
    if len(parts) == 5 and parts[2] == "alive":
        return parts[1], parts[3], parts[4]
    return None


def parse_alive(key: str) -> tuple[str, str] | None:
    """(service, id) from a liveliness key ``{ns}/alive/{service}/{id}``."""
    parts = key.split("/")
    if len(parts) == 4 and parts[1] == "alive":
        return parts[2], parts[3]
    return None
