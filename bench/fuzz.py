"""Malformed and hostile traffic against a running stack (issue 16, deliverables 7 and 8).

Starts a real lockstep stack as `agv up` composes it (an `agv router`, `agv sim --clock lockstep`,
`agv planner`, `agv controller --lockstep`, each its own process under the supervisor of
services/stack/supervisor.py, on a private loopback port and namespace), drives one goal as a
baseline, then, as a client of the router (the way an attacker on the bus reaches it), sends to each
key the services read:

- ``--malformed N`` payloads that no reader may accept (random bytes, truncated msgpack, wrong
  envelope types and versions, missing fields, wrong field types, NaN/inf where floats go, array maps
  whose shape claims 10^9 elements or disagrees with the data, msgpack headers claiming 4 GiB, deep
  nesting, bad UTF-8, ...; every one is checked to raise DecodeError before it is sent), the keys
  interleaved in rounds;
- ``--hostile M`` valid messages with absurd values (coordinates 1e18 / 1e308 / 3e38, stamps 1e300,
  Replans with 10^6 points (``--big`` of them) or over the obstacle bound, a 4 x 4 grid at 1e-300 m,
  grids claiming more cells than the bound, paths over the point bound, ...).

The attacker runs stock zenoh (shared memory on) and closes and reopens its session every
``--reconnect-every`` (10,000) malformed payloads, as a client that keeps coming back would: with
zenoh's shared memory on in the services too (``--services-shm``, zenoh's own default) each new
session left a 16 MB mapping in every one of them; common/transport.py now turns it off.

It reports per key what was sent and what each receiving service counted (its own per-key counters,
read from the lines it logs every second: received, rejected, dropped), per service the crashes,
restarts and main-loop errors, and its RSS (VmRSS) at start, after the first 10,000 malformed
payloads and every 10,000 after (the issue's bound: within 50 MB between 10k and 100k), and
finally whether a goal is still reached, with the baseline goal's wall time as the ratio's
denominator.

    nice -n 5 .venv/bin/python bench/fuzz.py --quick
    nice -n 5 .venv/bin/python bench/fuzz.py                     # 10,000 + 1,000 per key
    nice -n 5 .venv/bin/python bench/fuzz.py --malformed 100000 --keys odom,laser_scan,cmd_vel
    nice -n 5 .venv/bin/python bench/fuzz.py --malformed 12500 --services-shm   # zenoh's default: RSS grows

Prints JSON on stdout, progress (rich) on stderr. Only 127.0.0.1 is used.
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import math
import os
import re
import sys
import threading
import time
import uuid
from collections import deque
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass, field

import msgpack
import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
from bench._util import emit  # noqa: E402
from common import codec  # noqa: E402
from common import messages as m  # noqa: E402
from common.keys import Keys  # noqa: E402
from common.node import STATS_LOG_ENV, STATS_PERIOD_ENV  # noqa: E402
from services.stack.supervisor import ServiceSpec, Supervisor, agv_argv  # noqa: E402

log = logging.getLogger("agv.fuzz")
MB = 1024 * 1024

# each key the stack's services read: the Keys property, the message it carries, who reads it, and
# whether it is a subscription ("put") or a queryable ("query")
TARGETS: dict[str, tuple[type[m.Message], tuple[str, ...], str]] = {
    "cmd_vel": (m.Twist, ("sim",), "put"),
    "sim_reset": (m.ResetRequest, ("sim",), "query"),
    "map": (m.OccupancyGrid, ("planner",), "put"),
    "goal": (m.Goal, ("planner",), "put"),
    "odom": (m.Odometry, ("planner", "controller"), "put"),
    "replan": (m.Replan, ("planner", "controller"), "put"),
    "waypoints": (m.Path, ("controller",), "put"),
    "laser_scan": (m.LaserScan, ("controller",), "put"),
}
SERVICES = ("router", "sim", "planner", "controller")


# ---------------------------------------------------------------------------- payloads


def sample(msg_type: type[m.Message], rng: np.random.Generator) -> m.Message:
    """A plausible valid message of the type (what the mutations start from)."""
    f4 = np.float32
    if msg_type is m.Twist:
        return m.Twist(1.0, 0.2, 0.1, int(rng.integers(0, 1000)), "pid")
    if msg_type is m.ResetRequest:
        return m.ResetRequest(3, np.array([0.0, 0.0, 0.0], f4), np.array([1.0, 1.0], f4))
    if msg_type is m.OccupancyGrid:
        return m.OccupancyGrid(0.0, 0.05, -0.8, -0.8, 32, 32, rng.choice([0, 100, -1], (32, 32)).astype(np.int8))
    if msg_type is m.Goal:
        return m.Goal(1.0, "g", 1.0, -1.0)
    if msg_type is m.Odometry:
        return m.Odometry(1.0, 0.1, 0.2, 0.3, 0.2, 0.0)
    if msg_type is m.Replan:
        return m.Replan(1.0, "g", "blocked", 0.5, 0.5, rng.uniform(-3, 3, (20, 2)).astype(f4))
    if msg_type is m.Path:
        return m.Path(1.0, "g", "astar", "ok", rng.uniform(-3, 3, (30, 2)).astype(f4), "astar")
    if msg_type is m.LaserScan:
        return m.LaserScan(1.0, 5, -math.pi / 2, math.pi / 2, math.pi / 360, 0.2, 10.0,
                           rng.uniform(0.2, 10.0, 360).astype(f4))
    raise ValueError(msg_type)


def _fields(msg_type: type[m.Message]) -> list[str]:
    return [f.name for f in dataclasses.fields(msg_type)]


def _float_fields(msg_type: type[m.Message]) -> list[str]:
    return [f.name for f in dataclasses.fields(msg_type) if f.type in ("float", float)]


def _array_fields(msg_type: type[m.Message]) -> list[str]:
    return [f.name for f in dataclasses.fields(msg_type) if "array" in f.metadata]


def _str_fields(msg_type: type[m.Message]) -> list[str]:
    return [f.name for f in dataclasses.fields(msg_type) if f.type in ("str", str)]


def _pack(d: object) -> bytes:
    return msgpack.packb(d, use_bin_type=True)


def _mut(kind: str) -> Callable:
    def deco(fn: Callable) -> Callable:
        MALFORMED[kind] = fn
        return fn
    return deco


MALFORMED: dict[str, Callable[[np.random.Generator, type[m.Message]], bytes]] = {}


RANDOM_SHARE: list[float | None] = [None]  # of all payloads, the random-bytes share (--random-share)
LARGE_SHARE = [0.5]  # of the random payloads, the share of 1-8 KB ones (--large: all)


@_mut("random_bytes")
def _random_bytes(rng, t):
    # the issue saw RSS grow with payloads of 1 KB and more: half are 1-8 KB
    n = int(rng.integers(1024, 8192)) if rng.random() < LARGE_SHARE[0] else int(rng.integers(1, 256))
    return rng.bytes(n)


@_mut("empty")
def _empty(rng, t):
    return b""


@_mut("truncated")
def _truncated(rng, t):
    b = codec.encode(sample(t, rng))
    return b[: int(rng.integers(1, len(b)))]


@_mut("trailing_garbage")
def _trailing(rng, t):
    return codec.encode(sample(t, rng)) + rng.bytes(int(rng.integers(1, 64)))


@_mut("not_a_map")
def _not_a_map(rng, t):
    return _pack([None, 1, -1.5, "x", b"y", [], {}, True][int(rng.integers(0, 8))])


@_mut("wrong_type")
def _wrong_type(rng, t):
    d = codec.to_map(sample(t, rng))
    d["_type"] = ["Odometry", "Goal", "Replan", "NavStatus", "", "X" * 5000, 7][int(rng.integers(0, 7))]
    if d["_type"] == t.TYPE:
        d["_type"] = "NavStatus"
    return _pack(d)


@_mut("wrong_version")
def _wrong_version(rng, t):
    d = codec.to_map(sample(t, rng))
    d["_v"] = [0, -1, 99, 2**63, "1", 1.0, None, True][int(rng.integers(0, 8))]
    if d["_v"] in t.READS and type(d["_v"]) is int:
        d["_v"] = 99
    return _pack(d)


@_mut("missing_field")
def _missing(rng, t):
    d = codec.to_map(sample(t, rng))
    del d[_fields(t)[int(rng.integers(0, len(_fields(t))))]]
    return _pack(d)


@_mut("wrong_field_type")
def _wrong_field(rng, t):
    d = codec.to_map(sample(t, rng))
    name = _fields(t)[int(rng.integers(0, len(_fields(t))))]
    bad = [None, "1.0", [1, 2], {"a": 1}, b"\x00", True, 1e300 if type(d[name]) is int else [None]]
    d[name] = bad[int(rng.integers(0, len(bad)))]
    return _pack(d)


@_mut("nan_inf")
def _nan_inf(rng, t):
    d = codec.to_map(sample(t, rng))
    floats = _float_fields(t)
    arrays = [a for a in _array_fields(t) if t.__dataclass_fields__[a].metadata["array"][3]]  # finite ones
    bad = [math.nan, math.inf, -math.inf][int(rng.integers(0, 3))]
    if floats and (not arrays or rng.random() < 0.6):
        d[floats[int(rng.integers(0, len(floats)))]] = bad
    elif arrays:
        a = d[arrays[0]]
        arr = np.frombuffer(a["data"], np.float32).copy() if a["dtype"] == "<f4" else None
        if arr is None or arr.size == 0:
            arr = np.zeros((1, 2), np.float32)
        arr.reshape(-1)[int(rng.integers(0, arr.size))] = bad
        d[arrays[0]] = {"dtype": "<f4", "shape": list(arr.shape) if arr.ndim else [arr.size], "data": arr.tobytes()}
    else:  # no float anywhere (ResetRequest's arrays may be empty): a NaN where an int goes
        d[_fields(t)[0]] = bad
    return _pack(d)


@_mut("huge_shape")
def _huge_shape(rng, t):
    d = codec.to_map(sample(t, rng))
    arrays = _array_fields(t)
    if not arrays:  # no array: a 4 GiB string claimed in a field
        return _huge_header(rng, t)
    a = d[arrays[int(rng.integers(0, len(arrays)))]]
    nd = len(a["shape"])
    a["shape"] = [[10**9] * nd, [2**62] * nd, [-1] * nd, [1.5] * nd, [3] * (nd + 1), []][int(rng.integers(0, 6))]
    return _pack(d)


@_mut("bad_array_map")
def _bad_array(rng, t):
    d = codec.to_map(sample(t, rng))
    arrays = _array_fields(t)
    if not arrays:
        return _wrong_field(rng, t)
    name = arrays[int(rng.integers(0, len(arrays)))]
    a = dict(d[name])
    choice = int(rng.integers(0, 5))
    if choice == 0:
        a["dtype"] = "<f8" if a["dtype"] != "<f8" else "<i4"
    elif choice == 1:
        a["data"] = a["data"] + b"\x00" * int(rng.integers(1, 9))
    elif choice == 2:
        a["data"] = "not bytes"
    elif choice == 3:
        a["extra"] = 1
    else:
        a = [a["dtype"], a["shape"], a["data"]]
    d[name] = a
    return _pack(d)


@_mut("huge_header")
def _huge_header(rng, t):
    # a msgpack str32 / bin32 / array32 / map32 header claiming ~4 GiB, followed by a few bytes
    tag = [b"\xdb", b"\xc6", b"\xdd", b"\xdf"][int(rng.integers(0, 4))]
    body = tag + b"\xff\xff\xff\xf0" + rng.bytes(int(rng.integers(0, 64)))
    if rng.random() < 0.5:
        return body
    # inside the envelope: {"_type": .., "_v": 1, "x": <huge>}
    return b"\x83" + _pack("_type") + _pack(t.TYPE) + _pack("_v") + _pack(1) + _pack("x") + body


@_mut("deep_nesting")
def _deep(rng, t):
    depth = int(rng.integers(200, 5000))
    return b"\x91" * depth + b"\xc0"


@_mut("bad_utf8")
def _bad_utf8(rng, t):
    # {"_type": <str with invalid utf-8>, "_v": 1}
    s = b"\xff\xfe" + rng.bytes(6)
    return b"\x82" + _pack("_type") + bytes([0xA0 | len(s)]) + s + _pack("_v") + _pack(1)


@_mut("long_string")
def _long_string(rng, t):
    d = codec.to_map(sample(t, rng))
    strs = _str_fields(t)
    d[strs[0] if strs else "_type"] = "A" * int(rng.integers(4097, 20000))
    return _pack(d)


@_mut("ext_and_keys")
def _ext(rng, t):
    d = codec.to_map(sample(t, rng))
    choice = int(rng.integers(0, 3))
    if choice == 0:
        d[_fields(t)[0]] = msgpack.ExtType(5, rng.bytes(8))
    elif choice == 1:
        return _pack({1: 2, **d})  # a non-string map key
    else:
        d[_fields(t)[0]] = msgpack.Timestamp(1, 0)
    return _pack(d)


MALFORMED_KINDS = tuple(MALFORMED)
# a query with an empty payload is a plain reset request (DESIGN.md: "payload: optional"), not malformed
SKIP_KINDS = {"sim_reset": {"empty"}}


def is_malformed(payload: bytes, msg_type: type[m.Message]) -> bool:
    try:
        codec.decode(payload, msg_type)
    except codec.DecodeError:
        return True
    except Exception:  # anything else would be a codec bug: the service would count it as a crash
        raise
    return False


def malformed_stream(target: str, rng: np.random.Generator, pool: int = 4096) -> Iterator[tuple[str, bytes]]:
    """Endless (kind, payload) pairs for a key, every one checked to be rejected by the codec.

    The structured kinds are made (and checked) once, ``pool`` of them, and then cycled; random bytes
    are fresh each time. Making them costs ~0.25 ms each, and the senders should be the bottleneck
    of nothing but the wire."""
    msg_type = TARGETS[target][0]
    kinds = [k for k in MALFORMED_KINDS if k not in SKIP_KINDS.get(target, ()) and k != "random_bytes"]
    made: list[tuple[str, bytes]] = []
    i = 0
    while len(made) < pool:
        kind = kinds[i % len(kinds)]
        i += 1
        p = MALFORMED[kind](rng, msg_type)
        if p and is_malformed(p, msg_type) or (not p and target != "sim_reset"):
            made.append((kind, p))
    j = 0
    share = RANDOM_SHARE[0] if RANDOM_SHARE[0] is not None else 1.0 / (len(kinds) + 1)
    while True:
        if rng.random() < share:  # random bytes as often as each other kind, unless --random-share
            p = _random_bytes(rng, msg_type)
            if is_malformed(p, msg_type):
                yield "random_bytes", p
        else:
            yield made[j % len(made)]
            j += 1


def hostile_messages(target: str, rng: np.random.Generator, big: int) -> list[tuple[str, m.Message]]:
    """One round of valid messages with absurd values for a key (cycled up to --hostile); ``big``
    of the costly ones (10^6-point Replans, 10^6-beam scans, 10^5-point paths) per round at most."""
    f4 = np.float32
    huge = [1e18, -1e18, 1e308, -1e308, 3e38, 1e4 + 1.0]
    out: list[tuple[str, m.Message]] = []
    if target == "goal":
        out += [(f"goal_x={v:g}", m.Goal(1.0, f"h{i}", v, 0.5)) for i, v in enumerate(huge)]
        out += [(f"goal_y={v:g}", m.Goal(1.0, f"h{i}", 0.5, v)) for i, v in enumerate(huge)]
        out.append(("goal_stamp=1e300", m.Goal(1e300, "hs", 0.5, 0.5)))
    elif target == "replan":
        none = np.zeros((0, 2), f4)
        for reason in ("blocked", "collision"):
            out += [(f"replan_{reason}_x={v:g}", m.Replan(1.0, "", reason, v, 0.5, none)) for v in huge]
        out.append(("replan_10001_points", m.Replan(1.0, "", "blocked", 0.5, 0.5,
                                                    rng.uniform(-3, 3, (10_001, 2)).astype(f4))))
        out.append(("replan_point_3e38", m.Replan(1.0, "", "blocked", 0.5, 0.5, np.array([[3e38, 0.5]], f4))))
        out.append(("replan_stamp=1e300", m.Replan(1e300, "", "blocked", 0.5, 0.5, none)))
        out += [("replan_1e6_points", m.Replan(1.0, "", "blocked", 0.5, 0.5,
                                               rng.uniform(-3, 3, (1_000_000, 2)).astype(f4)))] * big
    elif target == "map":
        z4 = np.zeros((4, 4), np.int8)
        out += [(f"grid_4x4_res={r:g}", m.OccupancyGrid(0.0, r, 0.0, 0.0, 4, 4, z4))
                for r in (1e-300, 1e-9, 0.001, 11.0, 1e300)]
        out += [(f"grid_origin={v:g}", m.OccupancyGrid(0.0, 0.05, v, 0.0, 4, 4, z4)) for v in huge]
        # the header claims more cells than the bound (the data is a 4 x 4 patch)
        out += [(f"grid_{w}x{h}_claimed", m.OccupancyGrid(0.0, 0.05, 0.0, 0.0, w, h, z4))
                for w, h in ((100_000, 100_000), (2**31, 2), (0, 4), (-4, 4))]
        out.append(("grid_stamp=1e300", m.OccupancyGrid(1e300, 0.05, 0.0, 0.0, 4, 4, z4)))
    elif target == "odom":
        out += [(f"odom_x={v:g}", m.Odometry(1.0, v, 0.0, 0.0, 0.0, 0.0)) for v in huge]
        out += [(f"odom_y={v:g}", m.Odometry(1.0, 0.0, v, 0.0, 0.0, 0.0)) for v in huge]
        out.append(("odom_stamp=1e300", m.Odometry(1e300, 0.0, 0.0, 0.0, 0.0, 0.0)))
    elif target == "waypoints":
        out += [(f"path_point={v:g}", m.Path(1.0, "h", "x", "ok", np.array([[0.0, 0.0], [v, 0.0]], f4), ""))
                for v in (1e18, -1e18, 3e38, 1e4 + 1.0)]
        out.append(("path_stamp=1e300", m.Path(1e300, "h", "x", "ok", np.zeros((2, 2), f4), "")))
        out += [("path_100001_points", m.Path(1.0, "h", "x", "ok", rng.uniform(-3, 3, (100_001, 2)).astype(f4),
                                              ""))] * big
    elif target == "laser_scan":
        r = np.full(360, 5.0, f4)
        # seqs the sim never sent (the controller answers any scan; the lockstep sim ignores the echo)
        seq = -(2**62)
        out += [("scan_stamp=1e300", m.LaserScan(1e300, seq, -1.5, 1.5, 3.0 / 360, 0.2, 10.0, r)),
                ("scan_increment=1e-300", m.LaserScan(1.0, seq, -1.5, 1.5, 1e-300, 0.2, 10.0, r)),
                ("scan_range_max=1e308", m.LaserScan(1.0, seq, -1.5, 1.5, 3.0 / 360, 0.2, 1e308, r)),
                ("scan_angles=1e18", m.LaserScan(1.0, seq, -1e18, 1e18, 3.0 / 360, 0.2, 10.0, r)),
                ("scan_ranges=3e38", m.LaserScan(1.0, seq, -1.5, 1.5, 3.0 / 360, 0.2, 10.0, np.full(360, 3e38, f4))),
                ("scan_1_beam", m.LaserScan(1.0, seq, -1.5, 1.5, 3.0 / 360, 0.2, 10.0, np.ones(1, f4)))]
        out += [("scan_1e6_beams", m.LaserScan(1.0, seq, -1.5, 1.5, 3.0 / 360, 0.2, 10.0,
                                               np.full(1_000_000, 5.0, f4)))] * big
    elif target == "cmd_vel":
        # seqs that answer no scan: the lockstep sim ignores (and counts) them
        out += [(f"twist_v={v:g}", m.Twist(1.0, v, 0.0, -(2**62), "")) for v in huge]
        out += [(f"twist_w={v:g}", m.Twist(1.0, 0.0, v, 2**62, "")) for v in huge]
        out.append(("twist_stamp=1e300", m.Twist(1e300, 0.1, 0.0, -(2**63), "")))
    elif target == "sim_reset":
        out += [(f"reset_start_x={v:g}", m.ResetRequest(-1, np.array([v, 0.0, 0.0], f4), np.zeros(0, f4)))
                for v in (1e18, -1e18, 3e38, 1e4 + 1.0)]
        out += [(f"reset_goal_y={v:g}", m.ResetRequest(-1, np.zeros(0, f4), np.array([0.0, v], f4)))
                for v in (1e18, 3e38, -1e4 - 1.0)]
    return out


# ---------------------------------------------------------------------------- the stack


STATS_LINE = re.compile(r"^\[(?P<svc>[\w-]+)\] .*?: (?P<key>\S+) received=(?P<rc>\d+) rejected=(?P<rj>\d+) "
                        r"published=(?P<pb>\d+) dropped=(?P<dr>\d+)\s*$")
LOOP_LINE = re.compile(r"^\[(?P<svc>[\w-]+)\] .*main loop errors=(?P<n>\d+)")
STALE_LINE = re.compile(r"^\[(?P<svc>[\w-]+)\] .*lockstep: (?P<n>\d+) cmd_vel ignored")


def rss_mb(pid: int | None) -> float | None:
    """VmRSS of a process in MB (psutil is not a dependency; /proc is enough on Linux)."""
    if pid is None:
        return None
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return round(int(line.split()[1]) / 1024, 1)
    except OSError:
        return None
    return None


class _Supervisor(Supervisor):
    """The stack's supervisor, its children's output read here instead of printed."""

    def __init__(self, specs, on_line: Callable[[str], None]) -> None:
        super().__init__(specs)
        self._on_line = on_line

    def _pump(self, name: str, proc) -> None:  # type: ignore[override]
        for line in proc.stdout:
            self._on_line(f"[{name}] {line.rstrip()}")


class _SupervisorEvents(logging.Handler):
    """Counts the supervisor's own lines: a child that exited, one killed as hung, one given up."""

    def __init__(self) -> None:
        super().__init__(logging.INFO)
        self.exits: dict[str, int] = {}
        self.hung: dict[str, int] = {}
        self.lines: list[str] = []

    def emit(self, record: logging.LogRecord) -> None:
        msg = record.getMessage()
        name = msg.split(" ", 1)[0]
        if " exited with status " in msg or msg.startswith("giving up on "):
            name = msg.split(" ")[3].rstrip(":") if msg.startswith("giving up on ") else name
            self.exits[name] = self.exits.get(name, 0) + 1
            self.lines.append(msg)
        elif "hung, killing it" in msg:
            self.hung[name] = self.hung.get(name, 0) + 1
            self.lines.append(msg)


@dataclass
class StackConfig:
    world: str = "arena"
    planner: str = "astar"
    controller: str = "pid"
    seed: int = 0
    stats_period: float = 1.0
    startup_timeout: float = 90.0
    clock: str = "lockstep"  # or "realtime", as `agv up` runs by default (the controller then answers every scan)
    sender: str = "client"  # "client": through the router; "peer": as `agv` tools join (gossip, direct links)
    # True: the services run with zenoh's shared memory on (its own default; ours is off), to see
    # what that costs under reconnecting senders
    services_shm: bool = False


class FuzzStack:
    """A supervised lockstep stack behind an embedded router, and a client session on that router."""

    def __init__(self, cfg: StackConfig = StackConfig()) -> None:
        from common.transport import ZenohOptions, open_session
        from services.stack.node import free_endpoint

        self.cfg = cfg
        self.ns = f"fz{uuid.uuid4().hex[:8]}"
        self.keys = Keys(self.ns)
        self.endpoint = free_endpoint()
        self.lines: deque[str] = deque(maxlen=400)
        self._lock = threading.Lock()
        self.counters: dict[str, dict[str, dict[str, int]]] = {}  # service -> key -> counts
        self.loop_errors: dict[str, int] = {}
        self.stale_cmds: dict[str, int] = {}
        self.reports: dict[str, int] = {}  # service -> stats reports seen
        self.events = _SupervisorEvents()
        logging.getLogger("agv.up").addHandler(self.events)
        env = {STATS_LOG_ENV: "1", STATS_PERIOD_ENV: str(cfg.stats_period),
               "AGV_ZENOH_RENDEZVOUS": self.endpoint}
        zargs: list[str] = []
        self._conf_dir = None
        if cfg.services_shm:
            import tempfile

            self._conf_dir = tempfile.TemporaryDirectory(prefix="agv-fuzz-")
            path = os.path.join(self._conf_dir.name, "shm-on.json5")
            with open(path, "w") as f:
                f.write("{ transport: { shared_memory: { enabled: true } } }\n")
            zargs = ["--zenoh-config", path]
        common = ["--ns", self.ns, "--connect", self.endpoint, *zargs]
        specs = [
            ServiceSpec("router", agv_argv("router", "--listen", self.endpoint, *zargs), env),
            ServiceSpec("sim", agv_argv("sim", "--world", cfg.world, "--clock", cfg.clock, "--seed", str(cfg.seed),
                                        *common), env),
            ServiceSpec("planner", agv_argv("planner", "--algo", cfg.planner, *common), env),
            ServiceSpec("controller", agv_argv("controller", "--algo", cfg.controller,
                                               *(["--lockstep"] if cfg.clock == "lockstep" else []), *common), env),
        ]
        self.supervisor = _Supervisor(specs, self._line)
        self._stop = threading.Event()
        self.supervisor.start_all()
        self._thread = threading.Thread(target=self._supervise, daemon=True)
        self._thread.start()
        self.pids0 = {s: self.supervisor.pid_of(s) for s in SERVICES}
        # a client of the router: everything this session sends goes through it, as an attacker's would
        self.session = self._open_client(open_session, ZenohOptions(mode=cfg.sender, connect=(self.endpoint,)),
                                         cfg.startup_timeout)
        self._wait_up(cfg.startup_timeout)

    @staticmethod
    def _open_client(open_session, opts, timeout: float):
        """A client cannot open before its router listens (ZError): retry until it does."""
        import zenoh

        end = time.monotonic() + timeout
        while True:
            try:
                return open_session(opts)
            except zenoh.ZError:
                if time.monotonic() > end:
                    raise
                time.sleep(0.3)

    def _supervise(self) -> None:
        while not self._stop.wait(0.2):
            self.supervisor.poll_once()

    def _line(self, line: str) -> None:
        self.lines.append(line)
        mt = STATS_LINE.match(line)
        if mt:
            svc = mt["svc"]
            with self._lock:
                self.counters.setdefault(svc, {})[mt["key"]] = {
                    "received": int(mt["rc"]), "rejected": int(mt["rj"]), "published": int(mt["pb"]),
                    "dropped": int(mt["dr"])}
                self.reports[svc] = self.reports.get(svc, 0) + 1
            return
        mt = LOOP_LINE.match(line)
        if mt:
            with self._lock:
                self.loop_errors[mt["svc"]] = int(mt["n"])
            return
        mt = STALE_LINE.match(line)
        if mt:
            with self._lock:
                self.stale_cmds[mt["svc"]] = int(mt["n"])

    def _wait_up(self, timeout: float) -> None:
        from common.transport import Publisher, Subscriber

        self.status: deque[m.NavStatus] = deque(maxlen=1000)
        self._status_cond = threading.Condition()

        def on_status(st: m.NavStatus, _k: str) -> None:
            with self._status_cond:
                self.status.append(st)
                self._status_cond.notify_all()

        self._status_sub = Subscriber(self.session, self.keys.nav_status, m.NavStatus, on_status)
        self.goal_pub = Publisher(self.session, self.keys.goal, m.Goal)
        end = time.monotonic() + timeout
        if not self.goal_pub.wait_matched(timeout):
            raise RuntimeError(f"the planner did not come up in {timeout:.0f} s; log tail:\n" + self.tail())
        # every service has logged counters once: its subscribers are declared and the map is in
        while time.monotonic() < end:
            with self._lock:
                if all(self.reports.get(s, 0) for s in ("sim", "planner", "controller")):
                    return
            time.sleep(0.2)
        raise RuntimeError("the services logged no counters; log tail:\n" + self.tail())

    def tail(self, n: int = 40) -> str:
        return "\n".join(list(self.lines)[-n:])

    def pids(self) -> dict[str, int | None]:
        return {s: self.supervisor.pid_of(s) for s in SERVICES}

    def rss(self) -> dict[str, float | None]:
        return {s: rss_mb(p) for s, p in self.pids().items()}

    def snapshot(self) -> dict[str, dict[str, dict[str, int]]]:
        with self._lock:
            return {s: {k: dict(c) for k, c in d.items()} for s, d in self.counters.items()}

    def settle(self, timeout: float = 15.0) -> dict[str, dict[str, dict[str, int]]]:
        """Counters once every service has reported twice more and the rejections stopped rising."""
        end = time.monotonic() + timeout
        with self._lock:
            start = dict(self.reports)
        last = None
        while time.monotonic() < end:
            time.sleep(self.cfg.stats_period)
            with self._lock:
                fresh = all(self.reports.get(s, 0) >= start.get(s, 0) + 2 for s in ("sim", "planner", "controller"))
            snap = self.snapshot()
            rejected = {s: {k: c["rejected"] + c["dropped"] for k, c in d.items()} for s, d in snap.items()}
            if fresh and rejected == last:
                return snap
            last = rejected if fresh else None
        return self.snapshot()

    def restarts(self) -> dict[str, int]:
        return {c.spec.name: c.restarts for c in self.supervisor.children}

    def goal(self, x: float, y: float, timeout: float = 120.0) -> dict:
        """Send a goal and wait for its NavStatus reached / failed (wall time)."""
        gid = f"fz-{uuid.uuid4().hex[:6]}"
        t0 = time.monotonic()
        self.goal_pub.put(m.Goal(0.0, gid, x, y))
        end = t0 + timeout
        state = None
        with self._status_cond:
            while time.monotonic() < end:
                for st in self.status:
                    if st.goal_id == gid and st.state in ("reached", "failed"):
                        state = st.state
                        break
                if state:
                    break
                self._status_cond.wait(0.2)
        return {"goal": [x, y], "state": state or "timeout", "reached": state == "reached",
                "wall_s": round(time.monotonic() - t0, 2)}

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2.0)
        try:
            self._status_sub.close()
            self.goal_pub.close()
        finally:
            self.session.close()
            self.supervisor.stop_all()
            logging.getLogger("agv.up").removeHandler(self.events)
            if self._conf_dir is not None:
                self._conf_dir.cleanup()


# ---------------------------------------------------------------------------- sending


class Sender:
    """Puts raw payloads on a key (reliable, BLOCK: nothing is lost before the receiver), or
    queries it (the sim's reset) and counts the replies."""

    def __init__(self, session, key: str, target: str) -> None:
        import zenoh

        self.session = session
        self.target = target
        self.key = key
        self.kind = TARGETS[target][2]
        self.error_replies = 0
        self.ok_replies = 0
        self.no_reply = 0
        self._pub = None
        if self.kind == "put":
            self._pub = session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK,
                                                  reliability=zenoh.Reliability.RELIABLE)

    def send(self, payload: bytes) -> None:
        if self._pub is not None:
            self._pub.put(payload)
            return
        got = False
        for reply in self.session.get(self.key, payload=payload, timeout=5.0):
            got = True
            if reply.ok is not None:
                self.ok_replies += 1
            else:
                self.error_replies += 1
        self.no_reply += not got

    def close(self) -> None:
        if self._pub is not None:
            self._pub.undeclare()


class Attacker:
    """The sending side: its own zenoh session (stock zenoh's shared memory on, unless told
    otherwise, as a hostile client would run it), one Sender per key, reopened on ``reconnect()``."""

    def __init__(self, stack: FuzzStack, targets: tuple[str, ...], shm: bool = True) -> None:
        self.stack = stack
        self.targets = targets
        self.shm = shm
        self.sessions = 0
        self.replies = {t: {"error_replies": 0, "ok_replies": 0, "no_reply": 0} for t in targets
                        if TARGETS[t][2] == "query"}
        self._open()

    def _open(self) -> None:
        import zenoh

        from common.transport import LOOPBACK_ANY_PORT, ZenohOptions, build_config

        mode = self.stack.cfg.sender
        conf = build_config(ZenohOptions(mode=mode), listen=[] if mode == "client" else [LOOPBACK_ANY_PORT],
                            connect=[self.stack.endpoint])
        conf.insert_json5("transport/shared_memory/enabled", "true" if self.shm else "false")
        self.session = zenoh.open(conf)
        self.sessions += 1
        self.senders = {t: Sender(self.session, getattr(self.stack.keys, t), t) for t in self.targets}
        for s in self.senders.values():  # the subscribers are known before the first put
            if s._pub is not None:
                end = time.monotonic() + 10
                while not s._pub.matching_status.matching and time.monotonic() < end:
                    time.sleep(0.02)

    def reconnect(self) -> None:
        self.close()
        self._open()

    def close(self) -> None:
        for t, s in self.senders.items():
            s.close()
            if t in self.replies:
                for k in self.replies[t]:
                    self.replies[t][k] += getattr(s, k)
        self.session.close()


@dataclass
class FuzzConfig:
    malformed: int = 10_000  # per key
    hostile: int = 1_000  # per key
    big: int = 3  # per key: the costly hostile messages (10^6-point Replans, ...)
    keys: tuple[str, ...] = tuple(TARGETS)
    rss_every: int = 10_000  # malformed payloads (all keys together) between RSS samples
    # malformed payloads (all keys together) after which the attacker closes its session and opens a
    # new one (0: one session throughout); with zenoh's shared memory on in the services, each new
    # session of a sender of large payloads left 16 MB in each of them (common/transport.py)
    reconnect_every: int = 10_000
    attacker_shm: bool = True  # the attacker runs stock zenoh: shared memory on
    round_size: int = 100  # payloads per key before moving on to the next key
    seed: int = 0
    baseline_goal: tuple[float, float] | None = (-2.6, -2.0)
    final_goal: tuple[float, float] = (0.5, -2.5)
    goal_timeout: float = 120.0
    stack: StackConfig = field(default_factory=StackConfig)


def _progress():
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    return Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                    console=Console(stderr=True), transient=False)


def _delta(after: dict, before: dict, svc: str, key: str) -> dict[str, int]:
    a = after.get(svc, {}).get(key, {})
    b = before.get(svc, {}).get(key, {})
    return {c: a.get(c, 0) - b.get(c, 0) for c in ("received", "rejected", "dropped")}


def send_malformed(stack: FuzzStack, attacker: Attacker, cfg: FuzzConfig, progress=None) -> dict:
    """``cfg.malformed`` payloads per key, keys interleaved in rounds; RSS every ``cfg.rss_every``."""
    rng = np.random.default_rng(cfg.seed)
    streams = {t: malformed_stream(t, rng) for t in cfg.keys}
    sent = dict.fromkeys(cfg.keys, 0)
    kinds: dict[str, dict[str, int]] = {t: {} for t in cfg.keys}
    bytes_sent = dict.fromkeys(cfg.keys, 0)
    send_s = dict.fromkeys(cfg.keys, 0.0)
    curve = [{"malformed_sent": 0, "rss_mb": stack.rss()}]
    total, next_rss = 0, cfg.rss_every
    next_reconnect = cfg.reconnect_every or None
    task = progress.add_task("malformed", total=cfg.malformed * len(cfg.keys)) if progress else None
    t0 = time.monotonic()
    while any(sent[t] < cfg.malformed for t in cfg.keys):
        for t in cfg.keys:
            n = min(cfg.round_size, cfg.malformed - sent[t])
            tk = time.perf_counter()
            for _ in range(n):
                kind, p = next(streams[t])
                attacker.senders[t].send(p)
                kinds[t][kind] = kinds[t].get(kind, 0) + 1
                bytes_sent[t] += len(p)
            send_s[t] += time.perf_counter() - tk
            sent[t] += n
            total += n
            if progress:
                progress.update(task, advance=n)
            if total >= next_rss:
                time.sleep(0.5)  # what is in flight lands first
                curve.append({"malformed_sent": total, "rss_mb": stack.rss()})
                next_rss += cfg.rss_every
            if next_reconnect is not None and total >= next_reconnect and total < cfg.malformed * len(cfg.keys):
                attacker.reconnect()
                next_reconnect += cfg.reconnect_every
    elapsed = time.monotonic() - t0
    if curve[-1]["malformed_sent"] != total:
        time.sleep(0.5)
        curve.append({"malformed_sent": total, "rss_mb": stack.rss()})
    return {"sent": sent, "kinds": kinds, "bytes": bytes_sent, "rss_curve": curve, "send_s": round(elapsed, 2),
            "per_key_rate": {t: round(sent[t] / send_s[t], 1) if send_s[t] > 0 else None for t in cfg.keys},
            "rate_per_s": round(total / elapsed, 1) if elapsed > 0 else None}


def send_hostile(stack: FuzzStack, attacker: Attacker, cfg: FuzzConfig, progress=None) -> dict:
    """``cfg.hostile`` valid messages with absurd values per key (the round of each key cycled)."""
    rng = np.random.default_rng(cfg.seed + 1)
    sent = dict.fromkeys(cfg.keys, 0)
    kinds: dict[str, dict[str, int]] = {t: {} for t in cfg.keys}
    task = progress.add_task("hostile", total=cfg.hostile * len(cfg.keys)) if progress else None
    for t in cfg.keys:
        cheap = hostile_messages(t, rng, 0)
        costly = [x for x in hostile_messages(t, rng, cfg.big) if x[0] not in {c[0] for c in cheap}]
        plan = costly + [cheap[i % len(cheap)] for i in range(max(0, cfg.hostile - len(costly)))]
        encoded: dict[str, bytes] = {}
        for kind, msg in plan:
            p = encoded.get(kind) if kind not in ("replan_1e6_points",) else None
            if p is None:
                p = codec.encode(msg)
                codec.decode(p, TARGETS[t][0])  # valid: it decodes
                encoded[kind] = p
            attacker.senders[t].send(p)
            kinds[t][kind] = kinds[t].get(kind, 0) + 1
            sent[t] += 1
            if progress:
                progress.update(task, advance=1)
            if len(p) > MB:
                time.sleep(0.05)  # an 8 MB message at a time, as a sender of such could manage
    return {"sent": sent, "kinds": kinds}


def _per_key(stack: FuzzStack, cfg: FuzzConfig, sent: dict, after: dict, before: dict) -> dict:
    """Per key: what was sent, and what each service that reads it counted meanwhile."""
    out = {}
    for t in cfg.keys:
        key = getattr(stack.keys, t)
        receivers = {svc: _delta(after, before, svc, key) for svc in TARGETS[t][1]}
        for d in receivers.values():
            d["counted_share"] = round((d["rejected"] + d["dropped"]) / sent[t], 4) if sent[t] else None
        out[t] = {"sent": sent[t], "receivers": receivers}
    return out


def run(cfg: FuzzConfig, stack: FuzzStack | None = None, quiet: bool = False) -> dict:
    """The whole bench: stack up, baseline goal, malformed, hostile, final goal. Returns the figures."""
    t_start = time.monotonic()
    own = stack is None
    stack = stack or FuzzStack(cfg.stack)
    result: dict = {"config": {k: v for k, v in asdict(cfg).items() if k != "stack"} | {"stack": asdict(cfg.stack)}}
    try:
        result["config"]["ns"] = stack.ns
        goals = {}
        if cfg.baseline_goal is not None:
            goals["baseline"] = stack.goal(*cfg.baseline_goal, timeout=cfg.goal_timeout)
        rss0 = stack.rss()
        c0 = stack.settle()
        attacker = Attacker(stack, cfg.keys, cfg.attacker_shm)
        progress = None if quiet else _progress()
        if progress:
            progress.start()
        try:
            mal = send_malformed(stack, attacker, cfg, progress)
            c1 = stack.settle()
            hos = send_hostile(stack, attacker, cfg, progress)
            c2 = stack.settle()
        finally:
            if progress:
                progress.stop()
            attacker.close()
        replies = attacker.replies
        result["attacker_sessions"] = attacker.sessions
        goals["after"] = stack.goal(*cfg.final_goal, timeout=cfg.goal_timeout)
        if "baseline" in goals and goals["baseline"]["reached"] and goals["after"]["reached"]:
            goals["after_to_baseline_wall_ratio"] = round(goals["after"]["wall_s"] / max(1e-3, goals["baseline"]["wall_s"]), 2)
        rss_end = stack.rss()
        restarts = stack.restarts()
        pids = stack.pids()
        keys_out = {}
        mal_rows = _per_key(stack, cfg, mal["sent"], c1, c0)
        hos_rows = _per_key(stack, cfg, hos["sent"], c2, c1)
        for t in cfg.keys:
            keys_out[t] = {"malformed": mal_rows[t], "hostile": hos_rows[t],
                           "malformed_kinds": mal["kinds"][t], "malformed_bytes": mal["bytes"][t],
                           "malformed_per_s": mal["per_key_rate"][t],
                           "hostile_kinds": hos["kinds"][t]}
            if t in replies:
                keys_out[t]["query_replies"] = replies[t]
        services = {}
        curve = mal["rss_curve"]

        def at(n: int, svc: str) -> float | None:
            pts = [c for c in curve if c["malformed_sent"] >= n]
            return pts[0]["rss_mb"].get(svc) if pts else None

        for svc in SERVICES:
            r10, r100 = at(10_000, svc), at(100_000, svc)
            services[svc] = {
                "crashes": stack.events.exits.get(svc, 0), "hung_kills": stack.events.hung.get(svc, 0),
                "restarts": restarts.get(svc, 0), "same_pid": pids.get(svc) == stack.pids0.get(svc),
                "loop_errors": stack.loop_errors.get(svc, 0),
                "rss_mb": {"start": rss0.get(svc), "after_10k": r10, "after_100k": r100,
                           "after_malformed": curve[-1]["rss_mb"].get(svc), "end": rss_end.get(svc)},
                "rss_growth_10k_to_100k_mb": round(r100 - r10, 1) if r10 is not None and r100 is not None else None,
                "rss_growth_10k_to_last_mb": (round(curve[-1]["rss_mb"][svc] - r10, 1)
                                              if r10 is not None and curve[-1]["rss_mb"].get(svc) is not None
                                              else None),
            }
        if "sim" in stack.stale_cmds:
            services["sim"]["stale_cmd_vel_ignored"] = stack.stale_cmds["sim"]
        growth = [s["rss_growth_10k_to_100k_mb"] for s in services.values() if s["rss_growth_10k_to_100k_mb"] is not None]
        result |= {
            "keys": keys_out,
            "services": services,
            "rss_curve": curve,
            "malformed_rate_per_s": mal["rate_per_s"],
            "goals": goals,
            "summary": {
                "malformed_sent": sum(mal["sent"].values()), "hostile_sent": sum(hos["sent"].values()),
                "crashes": sum(s["crashes"] for s in services.values()),
                "restarts": sum(s["restarts"] for s in services.values()),
                "loop_errors": sum(s["loop_errors"] for s in services.values()),
                "goal_reached_after": goals["after"]["reached"],
                "max_rss_growth_10k_to_100k_mb": max(growth) if growth else None,
                "rss_bound_mb": 50.0,
            },
            "supervisor_events": stack.events.lines[-20:],
        }
    finally:
        if own:
            stack.close()
    result["elapsed_s"] = round(time.monotonic() - t_start, 1)
    return result


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--malformed", type=int, default=10_000, help="malformed payloads per key")
    ap.add_argument("--hostile", type=int, default=1_000, help="hostile valid messages per key")
    ap.add_argument("--big", type=int, default=3, help="costly hostile messages per key (10^6-point Replans, ...)")
    ap.add_argument("--keys", default=",".join(TARGETS), help=f"comma-separated, of {', '.join(TARGETS)}")
    ap.add_argument("--rss-every", type=int, default=10_000)
    ap.add_argument("--quick", action="store_true", help="500 malformed + 100 hostile per key, 1 big")
    ap.add_argument("--world", default="arena")
    ap.add_argument("--planner", default="astar")
    ap.add_argument("--controller", default="pid")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--clock", choices=["lockstep", "realtime"], default="lockstep")
    ap.add_argument("--sender", choices=["client", "peer"], default="client",
                    help="client: everything through the stack's router; peer: as the agv tools join")
    ap.add_argument("--large", action="store_true", help="every random payload 1-8 KB (else half of them)")
    ap.add_argument("--random-share", type=float, default=None,
                    help="share of random-bytes payloads (default: as often as each other kind, 1/17)")
    ap.add_argument("--reconnect-every", type=int, default=10_000,
                    help="malformed payloads between the attacker's reconnects (0: one session)")
    ap.add_argument("--attacker-no-shm", action="store_true", help="the attacker with zenoh's shared memory off")
    ap.add_argument("--services-shm", action="store_true",
                    help="the services with zenoh's shared memory on (zenoh's default; ours is off)")
    ap.add_argument("--no-baseline", action="store_true", help="skip the goal before the fuzz")
    ap.add_argument("--log-tail", action="store_true", help="print the stack's last log lines to stderr at the end")
    a = ap.parse_args()
    keys = tuple(k.strip() for k in a.keys.split(",") if k.strip())
    bad = [k for k in keys if k not in TARGETS]
    if bad:
        print(f"--keys: unknown {', '.join(bad)} (known: {', '.join(TARGETS)})", file=sys.stderr)
        raise SystemExit(2)
    if a.large:
        LARGE_SHARE[0] = 1.0
    if a.random_share is not None:
        RANDOM_SHARE[0] = a.random_share
    if a.quick:
        a.malformed, a.hostile, a.big, a.rss_every, a.reconnect_every = 500, 100, 1, 1000, 1000
    logging.basicConfig(level=logging.WARNING, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    cfg = FuzzConfig(malformed=a.malformed, hostile=a.hostile, big=a.big, keys=keys, rss_every=a.rss_every,
                     reconnect_every=a.reconnect_every, attacker_shm=not a.attacker_no_shm,
                     seed=a.seed, baseline_goal=None if a.no_baseline else (-2.6, -2.0),
                     stack=StackConfig(world=a.world, planner=a.planner, controller=a.controller, seed=a.seed,
                                       clock=a.clock, sender=a.sender, services_shm=a.services_shm))
    stack = FuzzStack(cfg.stack)
    try:
        out = run(cfg, stack)
        if a.log_tail:
            print(stack.tail(80), file=sys.stderr)
    finally:
        stack.close()
    emit(out)


if __name__ == "__main__":
    main()
