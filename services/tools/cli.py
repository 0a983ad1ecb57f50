"""`agv topics`, `agv echo` and `agv router`: inspect live traffic like ros2 topic."""

from __future__ import annotations

import json
import sys
import threading
import time
from collections import defaultdict
from typing import Annotated

import typer
from rich.console import Console
from rich.table import Table

from common import codec
from common import messages as m
from common.keys import message_for_key, parse_alive, parse_robot_alive
from common.node import setup_logging
from common.transport import QoS, Subscriber, open_session
from services.cliutil import ZenohArgs, fail, zenoh_block


def _open(zenoh: ZenohArgs, mode: str | None = None):
    try:
        return open_session(zenoh.options(mode))
    except typer.Exit:
        raise
    except ValueError as e:
        fail(str(e))
    except Exception as e:
        fail(f"cannot open zenoh session: {e}")


# What each service of the contract publishes and reads on its robot's keys (README, "Wire format").
# Keys sent only on events (goal, waypoints, nav_status, replan) are quiet for long stretches, and
# the map is sent once and then answers queries: `agv topics` lists them for every live node anyway.
SERVICE_KEYS: dict[str, dict[str, tuple[str, ...]]] = {
    "sim": {"pub": ("odom", "laser_scan", "replan", "map"), "sub": ("cmd_vel",)},
    "global_planner": {"pub": ("waypoints", "nav_status"), "sub": ("goal", "map", "odom", "replan")},
    "local_controller": {"pub": ("cmd_vel", "nav_status", "replan"), "sub": ("waypoints", "odom", "laser_scan")},
}
LATCHED = ("map", "*/waypoints", "policy/*")  # answer queries with their latest value (ROS: transient local)


def _key_of(keys, robot: str, leaf: str) -> str:
    return keys.map if leaf == "map" else f"{keys.ns}/{robot}/{leaf}"


def _liveliness(session, key: str) -> list[str]:
    try:
        return [str(r.ok.key_expr) for r in session.liveliness().get(key, timeout=1.0) if r.ok is not None]
    except Exception:  # the session is closing
        return []


def live_nodes(session, keys) -> list[tuple[str, str, tuple[str, ...]]]:
    """(service, id, robots served) of every node alive in the namespace."""
    served: dict[tuple[str, str], set[str]] = defaultdict(set)
    for k in _liveliness(session, keys.robot_alive_all):
        parsed = parse_robot_alive(k)
        if parsed:
            served[(parsed[1], parsed[2])].add(parsed[0])
    nodes = [p for p in map(parse_alive, _liveliness(session, keys.alive_all)) if p]
    return [(svc, nid, tuple(sorted(served.get((svc, nid), ())))) for svc, nid in sorted(set(nodes))]


@zenoh_block(without=("robot", "log_level"))
def topics(
    duration: Annotated[float, typer.Option(help="seconds to listen")] = 2.0,
    zenoh: ZenohArgs = ZenohArgs(),
) -> None:
    """List live nodes (and the robot each serves) and the keys: those seen during a short listen with
    their rates, latched ones (map, waypoints, policy) by a query, and quiet ones of the live nodes."""
    if not duration > 0:
        fail(f"--duration must be a positive number of seconds, not {duration}")
    keys = zenoh.keys()
    ns = zenoh.ns
    session = _open(zenoh)
    counts: dict[str, int] = defaultdict(int)
    sizes: dict[str, int] = defaultdict(int)
    latched: dict[str, int] = {}
    lock = threading.Lock()

    def seen(payload: bytes, key: str) -> None:
        with lock:
            counts[key] += 1
            sizes[key] += len(payload)

    t0 = time.monotonic()
    sub = Subscriber(session, keys.everything, None, seen, qos=QoS.COMMAND, raw=True)
    time.sleep(min(0.5, duration))
    nodes = live_nodes(session, keys)
    for pattern in LATCHED:
        try:
            for reply in session.get(f"{ns}/{pattern}", timeout=1.0):
                if reply.ok is not None:
                    latched[str(reply.ok.key_expr)] = len(reply.ok.payload.to_bytes())
        except Exception:
            pass
    time.sleep(max(0.0, duration - (time.monotonic() - t0)))
    sub.close()
    session.close()
    with lock:
        counts_, sizes_ = dict(counts), dict(sizes)
    # who publishes / reads each key, from the contract, for the nodes that are alive
    roles: dict[str, list[str]] = defaultdict(list)
    for service, _nid, robots in nodes:
        for robot in robots:
            for role, leaves in SERVICE_KEYS.get(service, {}).items():
                for leaf in leaves:
                    entry = f"{role} {service}"
                    key = _key_of(keys, robot, leaf)
                    if entry not in roles[key]:
                        roles[key].append(entry)
    console = Console(width=None if sys.stdout.isatty() else 160)
    t = Table(title=f"live nodes in '{ns}'")
    for c in ("service", "id", "robot"):
        t.add_column(c)
    for service, nid, robots in nodes:
        t.add_row(service, nid, ", ".join(robots) or "-")
    console.print(t)
    t = Table(title=f"keys in '{ns}' ({duration:.1f} s listen, latched keys queried)")
    for c in ("key", "type", "messages", "rate (Hz)", "bytes/msg", "state", "live nodes"):
        t.add_column(c)
    for key in sorted(set(counts_) | set(latched) | set(roles)):
        mt = message_for_key(key)
        n = counts_.get(key, 0)
        if n:
            state = "streaming" if n / duration >= 1.0 else "occasional"
            size = sizes_[key] // n
        elif key in latched:
            state, size = "latched (answers queries)", latched[key]
        elif any(r.startswith("pub ") for r in roles.get(key, ())):
            state, size = "quiet (sent on events)", None
        else:
            state, size = "read, no publisher heard", None
        if n and key in latched:
            state += ", latched"
        t.add_row(key, mt.TYPE if mt else "?", str(n), f"{n / duration:.1f}" if n else "-",
                  str(size) if size is not None else "-", state, "; ".join(roles.get(key, ())) or "-")
    console.print(t)


@zenoh_block(without=("ns", "robot", "log_level"))
def echo(
    key: Annotated[str, typer.Argument(help="key expression, e.g. agv/r0/odom")],
    count: Annotated[int, typer.Option("--count", "-n", help="stop after N messages (0 = forever)")] = 0,
    timeout: Annotated[float, typer.Option(help="give up after this many seconds (0 = never)")] = 0.0,
    full: Annotated[bool, typer.Option("--full", help="print whole arrays")] = False,
    hint_after: Annotated[float, typer.Option(help="seconds of silence before a hint on stderr (no publisher "
                                                   "seen, and the live keys close to KEY; 0 = none)")] = 2.0,
    zenoh: ZenohArgs = ZenohArgs(),
) -> None:
    """Decode and print the messages on KEY, one JSON object per line (like ros2 topic echo)."""
    setup_logging("WARNING")
    session = _open(zenoh)
    expected = message_for_key(key) if "*" not in key else None
    done = threading.Event()
    n = [0]
    max_items = 1 << 30 if full else 16

    def show(msg, k: str) -> None:
        if done.is_set():
            return
        print(json.dumps({"key": k, **codec.to_jsonable(msg, max_items)}), flush=True)
        n[0] += 1
        if count and n[0] >= count:
            done.set()

    # latched topics (map, waypoints) answer queries with their latest value, like ROS transient local
    latched = expected in (m.OccupancyGrid, m.Path)
    heard: dict[str, int] = defaultdict(int)  # every key heard meanwhile, for the hint
    hlock = threading.Lock()

    def hear(_payload: bytes, k: str) -> None:
        with hlock:
            heard[k] += 1

    probe = Subscriber(session, "**", None, hear, qos=QoS.COMMAND, raw=True) if hint_after > 0 else None
    sub = Subscriber(session, key, expected, show, qos=QoS.COMMAND, fetch_latest=latched)
    t0 = time.monotonic()
    try:
        while not done.is_set():
            left = t0 + timeout - time.monotonic() if timeout > 0 else 0.2
            if left <= 0:
                break
            done.wait(min(0.2, left))
            if probe is not None and (n[0] or time.monotonic() - t0 >= hint_after):
                probe.close()
                probe = None
                if not n[0]:
                    with hlock:
                        live = dict(heard)
                    live.update(_latched_keys(session))
                    print(_silent_hint(key, time.monotonic() - t0, live, sub.stats), file=sys.stderr, flush=True)
    except KeyboardInterrupt:
        pass
    if probe is not None:
        probe.close()
    sub.close()
    session.close()
    rejected = sum(c["rejected"] for c in sub.stats.snapshot().values())
    if rejected:
        print(f"{rejected} payloads on {key} were not valid messages and were dropped", file=sys.stderr)
    if count and n[0] < count:
        raise typer.Exit(1)


def _silent_hint(key: str, waited: float, live: dict[str, int], stats) -> str:
    """One line: nothing valid arrived on ``key``; which live keys look like it."""
    import difflib

    rejected = sum(c["rejected"] for c in stats.snapshot().values())
    head = f"no message on {key} in {waited:.0f} s"
    if rejected:
        return f"{head}: {rejected} payloads arrived but were not valid messages for the key (still listening)"
    head += ": no publisher seen"
    if message_for_key(key) is None and "*" not in key:
        head += f" ({key} is not a key of the contract)"
    elif (message_for_key(key) or m.Odometry).TYPE in ("Goal", "Path", "NavStatus", "Replan"):
        head += " (it is sent on events only)"
    if not live:
        return head + "; nothing else is heard either: is the stack up (agv up)? (still listening)"
    near = sorted(live, key=lambda k: (-difflib.SequenceMatcher(None, key, k).ratio(), k))[:4]
    return head + "; live keys close to it: " + ", ".join(near) + " (still listening)"


def _latched_keys(session) -> dict[str, int]:
    """Keys that answer a query for their latest value (map, waypoints, policy), in any namespace."""
    out: dict[str, int] = {}
    for pattern in LATCHED:
        try:
            for reply in session.get(f"*/{pattern}", timeout=0.5):
                if reply.ok is not None:
                    out[str(reply.ok.key_expr)] = 1
        except Exception:
            pass
    return out


@zenoh_block(without=("ns", "robot", "mode", "log_level"))
def router(zenoh: ZenohArgs = ZenohArgs()) -> None:
    """Run a zenoh router (a Python session in router mode) at the rendezvous endpoint."""
    setup_logging()
    session = _open(zenoh, "router")
    print(f"router {session.zid()} up", file=sys.stderr, flush=True)
    stop = threading.Event()
    import signal
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    stop.wait()
    session.close()


def register(app: typer.Typer) -> None:
    app.command()(topics)
    app.command()(echo)
    app.command()(router)
