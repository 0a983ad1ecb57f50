"""Every wire message, defined once (DESIGN.md section 2).

Each message is a frozen dataclass with class attributes ``TYPE`` (the envelope's ``_type``) and
``VERSION`` (``_v``). Field metadata tells the codec how to validate a field:

- ``array(dtype, ndim, cols=None, finite=True)``: a numpy array of that little-endian dtype and rank;
  ``cols`` fixes the last dimension; ``finite=False`` allows inf/NaN (laser ranges use inf for no return).
- ``choice(*values)``: a string that must be one of the values.
- plain ``float`` fields must be finite; ``int`` fields must be integers (never bool); ``bytes`` is binary.
- ``added(version, default, *choices)``: a field a later version of the message added; a payload of an
  earlier version, which cannot carry it, reads as ``default`` (so a reader of v2 still accepts v1).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np


def array(dtype: str, ndim: int, cols: int | None = None, finite: bool = True, optional: bool = False) -> Any:
    meta = {"array": (np.dtype(dtype), ndim, cols, finite)}
    if optional:  # an optional array defaults to empty (size 0)
        shape = (0,) * (ndim - 1 if cols else ndim) + ((cols,) if cols else ())
        return field(default_factory=lambda: np.zeros(shape, dtype), metadata=meta)
    return field(metadata=meta)


def choice(*values: str) -> Any:
    return field(metadata={"choice": frozenset(values)})


def added(version: int, default: Any, *choices: str) -> Any:
    meta: dict[str, Any] = {"since": version}
    if choices:
        meta["choice"] = frozenset(choices)
    return field(default=default, metadata=meta)


@dataclass(frozen=True, eq=False)
class Message:
    TYPE: ClassVar[str] = ""
    VERSION: ClassVar[int] = 1
    # versions this build can read; a later version may add fields (DESIGN.md section 2)
    READS: ClassVar[frozenset[int]] = frozenset({1})

    def __eq__(self, other: object) -> bool:
        if type(other) is not type(self):
            return NotImplemented
        for name in self.__dataclass_fields__:
            a, b = getattr(self, name), getattr(other, name)
            if isinstance(a, np.ndarray):
                if not (a.dtype == b.dtype and a.shape == b.shape and np.array_equal(a, b, equal_nan=True)):
                    return False
            elif a != b:
                return False
        return True

    __hash__ = None  # type: ignore[assignment]


@dataclass(frozen=True, eq=False)
class Odometry(Message):
    TYPE: ClassVar[str] = "Odometry"
    stamp: float
    x: float
    y: float
    theta: float
    v: float
    w: float


@dataclass(frozen=True, eq=False)
class LaserScan(Message):
    TYPE: ClassVar[str] = "LaserScan"
    stamp: float
    seq: int
    angle_min: float
    angle_max: float
    angle_increment: float
    range_min: float
    range_max: float
    ranges: np.ndarray = array("<f4", 1, finite=False)


# who decided a command (Twist v2): the controller's own "actor" (a learned policy), "pid" or "planner"
# (a classical local planner, DWA); "override": the waypoint follower changed the controller's command
# (safety stop, braking cap, spin recovery, mover shield); "follower": the follower's own stop (no path,
# blocked, reached); "teleop": a person at `agv teleop` (added in v3: the sim prefers these while they
# come, services/sim/mux.py); "": not said (a v1 sender, a watchdog stop)
TWIST_SOURCES = ("", "actor", "pid", "planner", "override", "follower", "teleop")


@dataclass(frozen=True, eq=False)
class Twist(Message):
    TYPE: ClassVar[str] = "Twist"
    # v3 adds the source "teleop" (no new field); a v3 reader reads v1 (no source) and v2 as they were
    VERSION: ClassVar[int] = 3
    READS: ClassVar[frozenset[int]] = frozenset({1, 2, 3})
    stamp: float
    v: float
    w: float
    seq: int = -1
    source: str = added(2, "", *TWIST_SOURCES)


@dataclass(frozen=True, eq=False)
class OccupancyGrid(Message):
    TYPE: ClassVar[str] = "OccupancyGrid"
    stamp: float
    resolution: float
    origin_x: float
    origin_y: float
    width: int
    height: int
    data: np.ndarray = array("<i1", 2)


@dataclass(frozen=True, eq=False)
class Goal(Message):
    TYPE: ClassVar[str] = "Goal"
    stamp: float
    goal_id: str
    x: float
    y: float


PATH_STATUS = ("ok", "fallback", "no_path")
# which stage of the planner produced the points (services/global_planner/core.py STAGES);
# "" = not known: a v1 sender, a planner without stages (the stack's "direct"), or none ran
PLAN_STAGES = ("", "policy", "skip", "retry", "fallback", "astar")


@dataclass(frozen=True, eq=False)
class Path(Message):
    """v2 adds ``stage``; a v1 payload decodes with stage ""."""

    TYPE: ClassVar[str] = "Path"
    VERSION: ClassVar[int] = 2
    READS: ClassVar[frozenset[int]] = frozenset({1, 2})
    stamp: float
    goal_id: str
    planner: str
    status: str = choice(*PATH_STATUS)
    points: np.ndarray = array("<f4", 2, cols=2)
    stage: str = added(2, "", *PLAN_STAGES)


REPLAN_REASONS = ("blocked", "collision", "timeout", "manual")


@dataclass(frozen=True, eq=False)
class Replan(Message):
    TYPE: ClassVar[str] = "Replan"
    stamp: float
    goal_id: str
    reason: str = choice(*REPLAN_REASONS)
    x: float = field(default=0.0)
    y: float = field(default=0.0)
    obstacles: np.ndarray = array("<f4", 2, cols=2, optional=True)


@dataclass(frozen=True, eq=False)
class PoseEstimate(Message):
    """The mapper's (or a localiser's) corrected pose, in the map frame, with its covariance over
    (x, y, theta) (m^2, m rad, rad^2), as ROS's PoseWithCovarianceStamped keeps the planar part."""

    TYPE: ClassVar[str] = "PoseEstimate"
    stamp: float
    x: float
    y: float
    theta: float
    cov: np.ndarray = array("<f4", 2, cols=3)

    def __post_init__(self) -> None:
        if np.shape(self.cov) != (3, 3):
            raise ValueError(f"PoseEstimate cov must be 3 x 3, got shape {np.shape(self.cov)}")


NAV_STATES = ("idle", "planning", "driving", "reached", "failed")


@dataclass(frozen=True, eq=False)
class NavStatus(Message):
    TYPE: ClassVar[str] = "NavStatus"
    stamp: float
    goal_id: str
    state: str = choice(*NAV_STATES)
    waypoint_index: int = 0
    n_waypoints: int = 0
    distance_to_goal: float = 0.0
    detail: str = ""


@dataclass(frozen=True, eq=False)
class ExperienceBatch(Message):
    """v2 adds ``stream`` and ``acked`` (at-least-once delivery, DESIGN.md section 7): ``stream`` is
    drawn at random by each actor process at start (0 = not said, a v1 sender), so (actor, stream,
    seq) names one batch across actor and trainer restarts; ``acked`` is the highest seq of the
    stream the actor has seen acknowledged as durable (-1 = none), so a trainer that lacks older
    batches counts them as lost instead of waiting for them."""

    TYPE: ClassVar[str] = "ExperienceBatch"
    VERSION: ClassVar[int] = 2
    READS: ClassVar[frozenset[int]] = frozenset({1, 2})
    actor: str
    algo: str
    seq: int
    policy_version: int
    obs: np.ndarray = array("<f4", 2)
    act: np.ndarray = array("<f4", 2)
    rew: np.ndarray = array("<f4", 1)
    next_obs: np.ndarray = array("<f4", 2)
    terminated: np.ndarray = array("<u1", 1)
    truncated: np.ndarray = array("<u1", 1)
    stream: int = added(2, 0)
    acked: int = added(2, -1)

    def __post_init__(self) -> None:
        b = self.rew.shape[0]
        shapes_ok = (
            self.obs.shape[0] == b
            and self.act.shape[0] == b
            and self.next_obs.shape == self.obs.shape
            and self.terminated.shape == (b,)
            and self.truncated.shape == (b,)
        )
        if not shapes_ok:
            raise ValueError("ExperienceBatch arrays disagree on batch size or observation size")


EPISODE_OUTCOMES = ("reached", "collision", "timeout", "no_path")


@dataclass(frozen=True, eq=False)
class EpisodeSummary(Message):
    TYPE: ClassVar[str] = "EpisodeSummary"
    actor: str
    algo: str
    episode: int
    ret: float
    length: int
    outcome: str = choice(*EPISODE_OUTCOMES)
    policy_version: int = 0


@dataclass(frozen=True, eq=False)
class ExperienceAck(Message):
    """The trainer's durable high-water mark of one actor stream, on ``{ns}/experience/{algo}/ack``:
    every batch of (actor, stream) with seq <= ``durable`` is journaled or checkpointed (-1 = none
    yet). ``trainer`` names the trainer's session: a new one means it restarted, and the actor resends
    everything above ``durable`` that it still holds."""

    TYPE: ClassVar[str] = "ExperienceAck"
    algo: str
    actor: str
    stream: int
    durable: int
    trainer: str


@dataclass(frozen=True, eq=False)
class PolicyWeights(Message):
    TYPE: ClassVar[str] = "PolicyWeights"
    algo: str
    version: int
    format: str = choice("safetensors")
    blob: bytes = b""


@dataclass(frozen=True, eq=False)
class ResetRequest(Message):
    """Payload of a query on ``{ns}/{robot}/sim/reset``; every field optional (-1 / empty = not given)."""

    TYPE: ClassVar[str] = "ResetRequest"
    seed: int = -1
    start: np.ndarray = array("<f4", 1, optional=True)  # [x, y, theta] or empty
    goal: np.ndarray = array("<f4", 1, optional=True)  # [x, y] or empty


ALL_MESSAGES: tuple[type[Message], ...] = (
    Odometry,
    LaserScan,
    Twist,
    OccupancyGrid,
    Goal,
    Path,
    Replan,
    NavStatus,
    ExperienceBatch,
    EpisodeSummary,
    PolicyWeights,
    ResetRequest,
    ExperienceAck,
    PoseEstimate,
)
BY_TYPE: dict[str, type[Message]] = {m.TYPE: m for m in ALL_MESSAGES}
