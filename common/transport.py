"""Zenoh configuration, sessions and typed pub/sub/query helpers (DESIGN.md section 3).

Defaults are safe for one machine: peer mode, listening on 127.0.0.1 only, multicast scouting off,
gossip on, shared memory off (see ``SHM_DEFAULT``). Peers meet at a fixed rendezvous endpoint (``tcp/127.0.0.1:7447``, or
``$AGV_ZENOH_RENDEZVOUS``): the first process to start listens there, later ones listen on an
ephemeral loopback port and connect to it. ``--connect``, ``--listen``, ``--mode`` and
``--zenoh-config`` override all of this, so the same code runs across hosts through routers.

Zenoh callbacks never do work: they hand the raw bytes to a :class:`Channel`, and a worker thread
decodes, validates and calls the user's handler.
"""

from __future__ import annotations

import json
import logging
import os
import re
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from enum import Enum
from typing import Any, Generic, TypeVar

import zenoh

from common import codec
from common.messages import Message

log = logging.getLogger("agv.transport")

DEFAULT_RENDEZVOUS = "tcp/127.0.0.1:7447"
LOOPBACK_ANY_PORT = "tcp/127.0.0.1:0"
M = TypeVar("M", bound=Message)


def rendezvous_endpoint() -> str:
    return os.environ.get("AGV_ZENOH_RENDEZVOUS", DEFAULT_RENDEZVOUS)


@dataclass(frozen=True)
class ZenohOptions:
    """What every command's --mode / --connect / --listen / --zenoh-config options give."""

    mode: str = "peer"
    connect: tuple[str, ...] = ()
    listen: tuple[str, ...] = ()
    config_file: str | None = None

    def __post_init__(self) -> None:
        if self.mode not in ("peer", "client", "router"):
            raise ValueError(f"--mode must be peer, client or router, not {self.mode!r}")


# zenoh reports a key a file leaves out as null, except the listen endpoints, whose unset value is
# this per-mode table (listening on every interface: never our default)
_UNSET_LISTEN = json.loads(zenoh.Config().get_json("listen/endpoints"))


@dataclass(frozen=True)
class _FileFacts:
    """What a --zenoh-config file decides itself; everything else gets our safe default."""

    mode: str | None
    sets_listen: bool
    sets_connect: bool
    sets_shared_memory: bool = False


# Zenoh 1.10's shared-memory transport is on by default: any local peer that sends a payload of
# 3 KiB or more gets a 16 MiB pool, and every session it reaches maps that pool; the mapping stays
# after the sender's session closes. So each new local sender of large payloads (each reconnect of a
# hostile client) added 16 MB to the RSS of every receiver and of the router, for good (issue 16:
# "RSS grows about 20 MB per 12k malformed payloads"; bench/fuzz.py --reconnect-every measures it).
# Our payloads are small enough for loopback TCP, so it is off unless a --zenoh-config file turns it
# on (a peer with it on then still talks to us over TCP: it is negotiated per session).
SHM_DEFAULT = "false"
_COMMENTS = re.compile(r"//[^\n]*|/\*.*?\*/", re.S)


def _names_shared_memory(path: str) -> bool:
    """True when a config file (comments aside) says anything about transport/shared_memory: zenoh
    reports this key as set (true) whether the file sets it or not, so the text decides."""
    try:
        with open(path, encoding="utf-8") as f:
            text = _COMMENTS.sub("", f.read())
    except (OSError, UnicodeDecodeError):
        return False
    return re.search(r"\bshared_memory\b", text) is not None


def _load_file(path: str) -> tuple[zenoh.Config, _FileFacts]:
    try:
        conf = zenoh.Config.from_file(path)
    except Exception as e:
        # zenoh's message draws the offending line over several lines: keep ours to one
        detail = " ".join(" ".join(str(e).split()).split(" at /")[:1])
        raise ValueError(f"{path}: not a valid zenoh config: {detail}") from None
    mode = json.loads(conf.get_json("mode"))
    listen = json.loads(conf.get_json("listen/endpoints"))
    connect = json.loads(conf.get_json("connect/endpoints"))
    return conf, _FileFacts(mode, listen != _UNSET_LISTEN, connect not in ([], None), _names_shared_memory(path))


def effective_mode(opts: ZenohOptions) -> str:
    """The config file's mode when it sets one, else --mode."""
    if opts.config_file:
        mode = _load_file(opts.config_file)[1].mode
        if mode is not None:
            return mode
    return opts.mode


def build_config(opts: ZenohOptions, listen: Iterable[str] | None = None,
                 connect: Iterable[str] | None = None) -> zenoh.Config:
    """A zenoh Config: a --zenoh-config file merged over our safe defaults.

    The file decides what it sets; what it leaves out keeps the defaults (peer mode or --mode,
    multicast scouting off, gossip on, listening on 127.0.0.1 only, shared memory off), so a file that only sets, say,
    timestamping does not turn multicast on or listen on every interface (zenoh's own defaults)."""
    facts = _FileFacts(None, False, False)
    if opts.config_file:
        conf, facts = _load_file(opts.config_file)
    else:
        conf = zenoh.Config()
    mode = facts.mode or opts.mode
    if facts.mode is None:
        conf.insert_json5("mode", json.dumps(opts.mode))
    if json.loads(conf.get_json("scouting/multicast/enabled")) is None:
        conf.insert_json5("scouting/multicast/enabled", "false")
    if json.loads(conf.get_json("scouting/gossip/enabled")) is None:
        conf.insert_json5("scouting/gossip/enabled", "true")
    if not facts.sets_shared_memory:
        conf.insert_json5("transport/shared_memory/enabled", SHM_DEFAULT)
    if listen is None and not facts.sets_listen:
        listen = [] if mode == "client" else [rendezvous_endpoint()] if mode == "router" else [LOOPBACK_ANY_PORT]
    if listen is not None:
        conf.insert_json5("listen/endpoints", json.dumps(list(listen)))
    if connect is not None:
        conf.insert_json5("connect/endpoints", json.dumps(list(connect)))
    return conf


def open_session(opts: ZenohOptions = ZenohOptions()) -> zenoh.Session:
    """Open a session; with no explicit endpoints, become the rendezvous or connect to it."""
    listen = list(opts.listen) or None
    connect = list(opts.connect) or None
    mode = opts.mode
    if opts.config_file:
        facts = _load_file(opts.config_file)[1]
        mode = facts.mode or opts.mode
        if listen is None and connect is None and (facts.sets_listen or facts.sets_connect):
            return zenoh.open(build_config(opts))  # the file places this session (defaults merged)
    rdv = rendezvous_endpoint()
    if mode == "client":
        return zenoh.open(build_config(opts, listen=[], connect=connect or [rdv]))
    if listen is None and connect is None:
        try:  # first process on this machine: listen at the rendezvous
            return zenoh.open(build_config(opts, listen=[rdv], connect=[]))
        except zenoh.ZError:
            return zenoh.open(build_config(opts, listen=[LOOPBACK_ANY_PORT], connect=[rdv]))
    default_listen = [rdv] if mode == "router" else [LOOPBACK_ANY_PORT]
    return zenoh.open(build_config(opts, listen=listen or default_listen, connect=connect or []))


# ---------------------------------------------------------------------------- QoS


class QoS(Enum):
    """DESIGN.md section 3: sensors latest-wins, commands reliable, experience reliable + BLOCK."""

    SENSOR = "sensor"
    COMMAND = "command"
    EXPERIENCE = "experience"


def _publisher_kwargs(qos: QoS) -> dict[str, Any]:
    if qos is QoS.SENSOR:
        return dict(congestion_control=zenoh.CongestionControl.DROP,
                    reliability=zenoh.Reliability.BEST_EFFORT, express=True,
                    priority=zenoh.Priority.DATA_HIGH)
    if qos is QoS.COMMAND:
        return dict(congestion_control=zenoh.CongestionControl.DROP,
                    reliability=zenoh.Reliability.RELIABLE, express=True,
                    priority=zenoh.Priority.INTERACTIVE_HIGH)
    return dict(congestion_control=zenoh.CongestionControl.BLOCK,
                reliability=zenoh.Reliability.RELIABLE, priority=zenoh.Priority.DATA)


# ---------------------------------------------------------------------------- counters


@dataclass
class KeyStats:
    received: int = 0
    rejected: int = 0
    published: int = 0
    dropped: int = 0
    last_error: str = ""
    _last_log: float = field(default=0.0, repr=False)


class Stats:
    """Per-key counters shared by a node's publishers and subscribers (thread-safe)."""

    def __init__(self, logger: logging.Logger | None = None) -> None:
        self._keys: dict[str, KeyStats] = {}
        self._lock = threading.Lock()
        self.log = logger or log

    def _get(self, key: str) -> KeyStats:
        ks = self._keys.get(key)
        if ks is None:
            with self._lock:
                ks = self._keys.setdefault(key, KeyStats())
        return ks

    def received(self, key: str) -> None:
        self._get(key).received += 1

    def published(self, key: str) -> None:
        self._get(key).published += 1

    def dropped(self, key: str) -> None:
        self._get(key).dropped += 1

    def rejected(self, key: str, error: Exception) -> None:
        ks = self._get(key)
        ks.rejected += 1
        ks.last_error = str(error)
        now = time.monotonic()
        if now - ks._last_log >= 1.0:  # at most once a second per key
            ks._last_log = now
            self.log.warning("rejected payload on %s (%d so far): %s", key, ks.rejected, error)

    def snapshot(self) -> dict[str, dict[str, int | str]]:
        with self._lock:
            items = list(self._keys.items())
        return {k: {"received": v.received, "rejected": v.rejected, "published": v.published,
                    "dropped": v.dropped} for k, v in items}

    def get(self, key: str) -> KeyStats:
        return self._get(key)


# ---------------------------------------------------------------------------- channel


class Channel:
    """A bounded hand-off from zenoh's callback threads to one worker thread.

    ``ring=True`` keeps only the newest items (latest-wins sensors); otherwise items queue up to
    ``capacity`` and any beyond are dropped and counted.
    """

    def __init__(self, capacity: int, ring: bool = False) -> None:
        self._items: deque[Any] = deque(maxlen=capacity if ring else None)
        self._capacity = capacity
        self._ring = ring
        self._cond = threading.Condition()
        self._closed = False
        self.overflow = 0

    def put(self, item: Any) -> bool:
        with self._cond:
            if self._closed:
                return False
            if not self._ring and len(self._items) >= self._capacity:
                self.overflow += 1
                return False
            self._items.append(item)
            self._cond.notify()
            return True

    def get(self, timeout: float | None = None) -> Any:
        """The next item, or None on timeout or once closed and empty."""
        with self._cond:
            if not self._items and not self._closed:
                self._cond.wait(timeout)
            if self._items:
                return self._items.popleft()
            return None

    def close(self) -> None:
        with self._cond:
            self._closed = True
            self._cond.notify_all()

    @property
    def closed(self) -> bool:
        return self._closed


# ---------------------------------------------------------------------------- typed helpers


class Publisher(Generic[M]):
    def __init__(self, session: zenoh.Session, key: str, msg_type: type[M], qos: QoS = QoS.COMMAND,
                 stats: Stats | None = None) -> None:
        self.key = key
        self.msg_type = msg_type
        self.stats = stats or Stats()
        self._counts: KeyStats | None = None  # this key's counters, from the first put on
        self._pub = session.declare_publisher(key, **_publisher_kwargs(qos))

    def put(self, msg: M) -> None:
        if type(msg) is not self.msg_type:
            raise TypeError(f"{self.key} carries {self.msg_type.__name__}, not {type(msg).__name__}")
        self._pub.put(codec.encode(msg))
        self._count_published()

    def _count_published(self) -> None:
        counts = self._counts
        if counts is None:
            counts = self._counts = self.stats.get(self.key)
        counts.published += 1

    def wait_matched(self, timeout: float = 5.0) -> bool:
        """Block until a subscriber matches this publisher (or the timeout passes)."""
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if self._pub.matching_status.matching:
                return True
            time.sleep(0.01)
        return False

    def close(self) -> None:
        try:
            self._pub.undeclare()
        except Exception:  # session already closed
            pass


class _Worker:
    """A daemon thread draining a Channel into a handler; exceptions in the handler are logged."""

    def __init__(self, name: str, channel: Channel, handle: Callable[[Any], None]) -> None:
        self.channel = channel
        self._handle = handle
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while True:
            item = self.channel.get(timeout=0.5)
            if item is None:
                if self.channel.closed:
                    return
                continue
            try:
                self._handle(item)
            except Exception:
                log.exception("handler on %s failed; the service goes on", self._thread.name)

    def stop(self, timeout: float = 1.0) -> None:
        self.channel.close()
        if threading.current_thread() is not self._thread:
            self._thread.join(timeout)


class Subscriber(Generic[M]):
    """Decodes on its own thread and calls ``handler(msg, key)``; bad payloads are counted and dropped.

    Samples wait in zenoh's own channel handler (a ring of one for sensor streams: latest wins; a
    FIFO otherwise), so zenoh's threads do nothing but enqueue; a worker thread blocked in the
    handler's ``recv`` (which releases the GIL) decodes and calls ``handler``. ``msg_type=None``
    accepts any known message (tools). ``fetch_latest=True`` first queries the key so a late
    subscriber gets a latched value (the map) from a :class:`LatchedPublisher`.
    ``with_source=True`` calls ``handler(msg, key, source)``: the publishing session's zenoh id as the
    transport gives it (a sample's source_info, which a :class:`LatchedPublisher` sets; a reply's
    replier id), or None. The sender chooses what it puts in source_info: it tells publishers apart,
    it does not authenticate them (the router's roles do, services/security/roles.py).
    """

    def __init__(self, session: zenoh.Session, key: str, msg_type: type[M] | None,
                 handler: Callable[[M, str], None], qos: QoS = QoS.COMMAND, stats: Stats | None = None,
                 fetch_latest: bool = False, raw: bool = False, with_source: bool = False) -> None:
        self.key = key
        self._with_source = with_source
        self.msg_type = msg_type
        self.stats = stats or Stats()
        self._handler = handler
        self._raw = raw
        self._counts: KeyStats | None = None  # created by the first message, as Stats does
        self._decode: Callable[[bytes], Any] = (
            codec.decoder(msg_type) if msg_type else codec.decode_any)
        # while a fetch_latest query runs, it and the worker take turns (a lock) and the first
        # delivery stops it (an Event); once it has ended (or with no fetch) a message costs neither
        self._fetching = fetch_latest
        self._lock = threading.Lock()
        self._delivered = threading.Event()
        self._closed = threading.Event()
        channel = zenoh.handlers.RingChannel(1) if qos is QoS.SENSOR else zenoh.handlers.FifoChannel(10_000)
        self._sub = session.declare_subscriber(key, channel)
        self._thread = threading.Thread(target=self._run, args=(self._sub.handler,), name=f"sub:{key}",
                                        daemon=True)
        self._thread.start()
        if fetch_latest:
            threading.Thread(target=self._fetch, args=(session,), daemon=True).start()

    def _run(self, handler: zenoh.Handler) -> None:
        recv, on_item, with_source = handler.recv, self._on_item, self._with_source
        while True:
            try:
                sample = recv()
            except zenoh.ZError:  # undeclared: the channel is closed
                return
            source = None
            if with_source:
                info = sample.source_info
                source = str(info.source_id.zid) if info is not None and info.source_id is not None else None
            if self._fetching:
                self._deliver(str(sample.key_expr), sample.payload.to_bytes(), source)
                continue
            try:
                on_item(str(sample.key_expr), sample.payload.to_bytes(), source)
            except Exception:
                log.exception("handler on %s failed; the service goes on", self.key)

    def _fetch(self, session: zenoh.Session) -> None:
        """Query the latched value until one arrives, by the query or by the subscription.

        The publisher may not be up yet (services start in any order) and a one-shot query would
        then miss a value that is published only once (the map), so retry with a growing pause.
        """
        try:
            pause = 0.25
            while not self._closed.is_set() and not self._delivered.is_set():
                try:
                    for reply in session.get(self.key, timeout=2.0):
                        if reply.ok is not None and not self._delivered.is_set():  # a live sample is newer
                            rid = reply.replier_id
                            self._deliver(str(reply.ok.key_expr), reply.ok.payload.to_bytes(),
                                          str(rid.zid) if rid is not None else None)
                except Exception as e:  # the session closed while fetching
                    log.debug("fetch of %s ended: %s", self.key, e)
                    return
                self._closed.wait(pause)
                pause = min(2 * pause, 2.0)
        finally:
            with self._lock:  # the worker's next message skips the lock (this thread delivers no more)
                self._fetching = False

    def _deliver(self, key: str, payload: bytes, source: str | None = None) -> None:
        with self._lock:
            self._delivered.set()
            try:
                self._on_item(key, payload, source)
            except Exception:
                log.exception("handler on %s failed; the service goes on", key)

    def _on_item(self, key: str, payload: bytes, source: str | None = None) -> None:
        counts = self._counts
        if counts is not None and key == self.key:
            counts.received += 1
        else:
            self.stats.received(key)
            if key == self.key:  # not a wildcard's match: look this key's counters up once
                self._counts = self.stats.get(key)
        if self._raw:
            self._handler(payload, key)  # type: ignore[arg-type]
            return
        try:
            msg = self._decode(payload)
        except codec.DecodeError as e:
            self.stats.rejected(key, e)
            return
        if self._with_source:
            self._handler(msg, key, source)  # type: ignore[call-arg]
        else:
            self._handler(msg, key)

    def close(self) -> None:
        self._closed.set()
        try:
            self._sub.undeclare()
        except Exception:
            pass
        if threading.current_thread() is not self._thread:
            self._thread.join(1.0)


class LatchedPublisher(Publisher[M]):
    """Publishes and also answers queries on its key with the latest value (a latched topic)."""

    def __init__(self, session: zenoh.Session, key: str, msg_type: type[M], qos: QoS = QoS.COMMAND,
                 stats: Stats | None = None) -> None:
        super().__init__(session, key, msg_type, qos, stats)
        self._latest: bytes | None = None
        self._sn = 0  # source_info's sequence number: subscribers tell this publisher from others
        channel = Channel(capacity=256)
        self._worker = _Worker(f"latched:{key}", channel, self._answer)
        self._queryable = session.declare_queryable(key, lambda q: channel.put(q))

    def put(self, msg: M) -> None:
        self._latest = codec.encode(msg)
        self._sn += 1
        self._pub.put(self._latest, source_info=zenoh.SourceInfo(self._pub.id, self._sn))
        self._count_published()

    def _answer(self, query: zenoh.Query) -> None:
        try:
            if self._latest is not None:
                query.reply(self.key, self._latest)
        finally:
            query.drop()

    def close(self) -> None:
        try:
            self._queryable.undeclare()
        except Exception:
            pass
        self._worker.stop()
        super().close()


class Queryable:
    """Answers queries on ``key`` from a worker thread: ``handler(request_bytes_or_None)`` returns
    the messages to reply with (an exception becomes a reply error with its text)."""

    def __init__(self, session: zenoh.Session, key: str,
                 handler: Callable[[bytes | None], list[Message]], stats: Stats | None = None) -> None:
        self.key = key
        self.stats = stats or Stats()
        self._handler = handler
        channel = Channel(capacity=256)
        self._worker = _Worker(f"queryable:{key}", channel, self._answer)
        stats = self.stats

        def on_query(q: zenoh.Query) -> None:  # zenoh's thread: hand off; a flood past 256 is counted
            if not channel.put(q):
                stats.dropped(key)
        self._q = session.declare_queryable(key, on_query)

    def _answer(self, query: zenoh.Query) -> None:
        try:
            payload = query.payload.to_bytes() if query.payload is not None else None
            self.stats.received(self.key)
            try:
                replies = self._handler(payload)
            except codec.DecodeError as e:
                self.stats.rejected(self.key, e)
                query.reply_err(str(e).encode())
                return
            except Exception as e:
                log.exception("query handler on %s failed", self.key)
                query.reply_err(str(e).encode())
                return
            for msg in replies:
                query.reply(self.key, codec.encode(msg))
                self.stats.published(self.key)
        finally:
            query.drop()

    def close(self) -> None:
        try:
            self._q.undeclare()
        except Exception:
            pass
        self._worker.stop()


class QueryError(RuntimeError):
    pass


def request(session: zenoh.Session, key: str, payload: Message | bytes | None = None,
            timeout: float = 5.0) -> list[Message]:
    """Query ``key`` and return every decoded reply (errors raise QueryError; bad replies are skipped)."""
    body = codec.encode(payload) if isinstance(payload, Message) else payload
    out: list[Message] = []
    errors: list[str] = []
    for reply in session.get(key, payload=body, timeout=timeout,
                             consolidation=zenoh.ConsolidationMode.NONE):
        if reply.ok is not None:
            try:
                out.append(codec.decode_any(reply.ok.payload.to_bytes()))
            except codec.DecodeError as e:
                log.warning("bad reply on %s: %s", key, e)
        else:
            errors.append(reply.err.payload.to_bytes().decode(errors="replace"))
    if not out and errors:
        raise QueryError(f"{key}: {errors[0]}")
    return out
