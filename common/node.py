"""Service lifecycle shared by every node.

``Node`` opens the zenoh session, declares the liveliness token ``{ns}/alive/{service}/{id}``, turns
SIGINT/SIGTERM into a clean stop (everything undeclared and the session closed within 2 s, exit 0),
keeps per-key counters (received, rejected, published) and logs them periodically.

Two defences every service gets here, once:

- ``subscribe(..., check=f)`` runs ``f(msg)`` (a pure check from common/bounds.py) before the handler;
  a :class:`~common.codec.DecodeError` (``BoundsError`` is one) is counted as a rejected payload on
  that key and the message is dropped, exactly like one that did not decode.
- ``guard(step)`` runs one iteration of a main loop: an exception is counted (``loop_errors``),
  logged at most once a second, and the loop goes on; ``spin`` uses it, and services with their own
  loop call it. Each guarded step also ``beat()``s: under ``agv up`` the supervisor passes a
  heartbeat file, and a loop that stops beating (hung, or SIGSTOPped) is killed and restarted.
"""

from __future__ import annotations

import logging
import os
import signal
import threading
import time
import uuid
from collections.abc import Callable
from typing import Any, TypeVar

import zenoh

from common.codec import DecodeError
from common.keys import Keys
from common.messages import Message
from common.transport import (
    LatchedPublisher,
    Publisher,
    QoS,
    Queryable,
    Stats,
    Subscriber,
    ZenohOptions,
    open_session,
)

M = TypeVar("M", bound=Message)

# services that serve one robot (or several: ``Node.serve_robot``) also declare the token
# ``{ns}/{robot}/alive/{service}/{id}``, so `agv topics` and `agv goal` can tell which robot a node serves
ROBOT_SERVICES = frozenset({"sim", "global_planner", "local_controller"})
# "0": no periodic per-key counter lines (`agv up` and `agv demo` set it for their children unless --stats)
STATS_LOG_ENV = "AGV_LOG_STATS"
# seconds between those lines (default 10): bench/fuzz.py reads the counters off them every second
STATS_PERIOD_ENV = "AGV_STATS_PERIOD"


def stats_period_from_env(default: float = 10.0) -> float:
    """``$AGV_STATS_PERIOD`` when it is a positive number of seconds, else ``default``."""
    try:
        period = float(os.environ.get(STATS_PERIOD_ENV, ""))
    except ValueError:
        return default
    return period if period > 0 else default

# set by the supervisor (services/stack/supervisor.py) for each child it starts
HEARTBEAT_FILE_ENV = "AGV_HEARTBEAT_FILE"
SUPERVISOR_PID_ENV = "AGV_SUPERVISOR_PID"
HEARTBEAT_PERIOD = 0.5  # s between touches of the heartbeat file (the supervisor waits far longer)


class Heartbeat:
    """Touches the supervisor's heartbeat file at most every ``period`` s; a no-op without one.

    Only the supervisor's own child beats: the environment is inherited by anything it spawns (the
    trainer's actors), and a grandchild's beat must not keep a hung parent looking alive.
    """

    def __init__(self, period: float = HEARTBEAT_PERIOD) -> None:
        path = os.environ.get(HEARTBEAT_FILE_ENV)
        parent = os.environ.get(SUPERVISOR_PID_ENV)
        self.path = path if path and parent == str(os.getppid()) else None
        self.period = period
        self._last = -float("inf")

    def beat(self) -> None:
        if self.path is None:
            return
        now = time.monotonic()
        if now - self._last < self.period:
            return
        self._last = now
        try:
            with open(self.path, "w") as f:  # the supervisor watches for the content to change
                f.write(f"{os.getpid()} {time.monotonic_ns()}\n")
        except OSError:
            pass  # the supervisor's folder is gone (it is shutting down): nothing to tell


def setup_logging(level: str = "INFO") -> None:
    logging.basicConfig(level=getattr(logging, level.upper(), logging.INFO),
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")


class Node:
    def __init__(self, service: str, opts: ZenohOptions = ZenohOptions(), keys: Keys = Keys(),
                 node_id: str | None = None, stats_period: float | None = None) -> None:
        self.service = service
        self.keys = keys
        self.node_id = node_id or f"{os.getpid()}-{uuid.uuid4().hex[:6]}"
        self.log = logging.getLogger(f"agv.{service}")
        self.stats = Stats(self.log)
        self.stop_event = threading.Event()
        self.stats_period = stats_period if stats_period is not None else stats_period_from_env()
        self._entities: list[Any] = []
        self.session: zenoh.Session = open_session(opts)
        self._token = self.session.liveliness().declare_token(keys.alive(service, self.node_id))
        self._robot_tokens: dict[str, Any] = {}
        if service in ROBOT_SERVICES:
            self.serve_robot(keys.robot)
        self._closed = False
        self.loop_errors = 0
        self._last_loop_log = -float("inf")
        self._heartbeat = Heartbeat()

    def serve_robot(self, robot: str) -> None:
        """Declare ``{ns}/{robot}/alive/{service}/{id}`` too: this node serves that robot."""
        if robot not in self._robot_tokens:
            key = self.keys.for_robot(robot).robot_alive(self.service, self.node_id)
            self._robot_tokens[robot] = self.session.liveliness().declare_token(key)

    # --- entities -------------------------------------------------------------------------
    def publisher(self, key: str, msg_type: type[M], qos: QoS = QoS.COMMAND) -> Publisher[M]:
        return self._keep(Publisher(self.session, key, msg_type, qos, self.stats))

    def latched(self, key: str, msg_type: type[M], qos: QoS = QoS.COMMAND) -> LatchedPublisher[M]:
        return self._keep(LatchedPublisher(self.session, key, msg_type, qos, self.stats))

    def subscribe(self, key: str, msg_type: type[M] | None, handler: Callable[[M, str], None],
                  qos: QoS = QoS.COMMAND, fetch_latest: bool = False,
                  check: Callable[[M], None] | None = None, with_source: bool = False) -> Subscriber[M]:
        """``check(msg)`` raising DecodeError (e.g. BoundsError) rejects the message before ``handler``;
        ``with_source``: ``handler(msg, key, source)`` with the publisher's zenoh id (see Subscriber)."""
        if check is not None:
            handler = self._checked(handler, check)
        return self._keep(Subscriber(self.session, key, msg_type, handler, qos, self.stats, fetch_latest,
                                     with_source=with_source))

    def _checked(self, handler: Callable[[M, str], None], check: Callable[[M], None]) -> Callable[[M, str], None]:
        def checked(msg: M, key: str, *source: str | None) -> None:
            try:
                check(msg)
            except DecodeError as e:  # counted with the decode errors of the key, dropped
                self.stats.rejected(key, e)
                return
            handler(msg, key, *source)
        return checked

    def queryable(self, key: str, handler: Callable[[bytes | None], list[Message]]) -> Queryable:
        return self._keep(Queryable(self.session, key, handler, self.stats))

    def _keep(self, entity: Any) -> Any:
        self._entities.append(entity)
        return entity

    # --- lifecycle ------------------------------------------------------------------------
    def install_signal_handlers(self) -> None:
        if threading.current_thread() is not threading.main_thread():
            return
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda *_: self.stop_event.set())

    def beat(self) -> None:
        """Tell the supervisor this process's main loop still turns (cheap: call it every iteration)."""
        self._heartbeat.beat()

    def loop_error(self, exc: BaseException) -> None:
        """Count and log (at most once a second, traceback included) an exception of the main loop."""
        self.loop_errors += 1
        now = time.monotonic()
        if now - self._last_loop_log >= 1.0:
            self._last_loop_log = now
            self.log.error("main loop step failed (%d so far); going on: %s: %s", self.loop_errors,
                           type(exc).__name__, exc, exc_info=exc)

    def guard(self, step: Callable[[], None]) -> bool:
        """One main-loop iteration: beat, run ``step``; an exception is counted and logged, never raised."""
        self.beat()
        try:
            step()
            return True
        except Exception as e:
            self.loop_error(e)
            return False

    def spin(self, step: Callable[[], None] | None = None, period: float = 0.05) -> None:
        """Run until stopped, calling ``step`` every ``period`` seconds (if given), guarded."""
        self.install_signal_handlers()
        next_stats = time.monotonic() + self.stats_period
        while not self.stop_event.is_set():
            self.guard(step if step is not None else _nothing)
            self.stop_event.wait(period)
            if time.monotonic() >= next_stats:
                next_stats += self.stats_period
                self.log_stats()

    def log_stats(self) -> None:
        quiet = os.environ.get(STATS_LOG_ENV, "1") == "0"  # `agv up` without --stats
        for key, c in () if quiet else sorted(self.stats.snapshot().items()):
            self.log.info("%s received=%d rejected=%d published=%d dropped=%d", key, c["received"],
                          c["rejected"], c["published"], c["dropped"])
        if self.loop_errors:
            self.log.info("main loop errors=%d", self.loop_errors)

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        self.stop_event.set()
        for e in reversed(self._entities):
            e.close()
        for token in (*self._robot_tokens.values(), self._token):
            try:
                token.undeclare()
            except Exception:
                pass
        self.session.close()

    def __enter__(self) -> Node:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _nothing() -> None:
    pass
