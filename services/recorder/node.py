"""Zenoh adapters of the recorder: ``RecorderNode`` (subscribe raw -> McapRecorder, flushed to disk
at least every ``FLUSH_PERIOD`` s by its writer thread) and ``ReplayNode`` (recorded bytes ->
publishers on their keys)."""

from __future__ import annotations

import threading
import time

import zenoh

from common import codec
from common.keys import Keys
from common.node import Node
from common.transport import Channel, ZenohOptions
from services.recorder.core import McapRecorder, Recorded, key_matches, replay

# A FIFO deep enough for bursts while the writer is busy (QoS.COMMAND semantics: nothing is
# replaced; anything beyond this is counted as dropped, never silently lost).
FIFO_CAPACITY = 100_000
LATCHED_TYPES = frozenset({"OccupancyGrid"})


class RecorderNode:
    """Records every sample under ``pattern`` to ``out``; stop with ``stop()`` or SIGINT/SIGTERM."""

    def __init__(self, out: str, pattern: str, opts: ZenohOptions = ZenohOptions(), keys: Keys = Keys()) -> None:
        self.node = Node("recorder", opts, keys)
        self.log = self.node.log
        self.pattern = pattern
        self.recorder = McapRecorder(out)
        self.dropped = 0
        self._fifo = Channel(capacity=FIFO_CAPACITY)
        fifo = self._fifo

        def on_sample(sample: zenoh.Sample) -> None:  # zenoh's thread: stamp, copy, hand off
            if not fifo.put((str(sample.key_expr), sample.payload.to_bytes(), time.time_ns())):
                self.dropped += 1

        self._sub = self.node.session.declare_subscriber(pattern, on_sample)
        self._writer = threading.Thread(target=self._drain, name="recorder-writer", daemon=True)
        self._writer.start()
        # the map is latched (published once): ask for it so a late recorder still has it
        if key_matches(pattern, keys.map):
            threading.Thread(target=self._fetch_latched, args=(keys.map,), daemon=True).start()

    def _fetch_latched(self, key: str) -> None:
        try:
            for reply in self.node.session.get(key, timeout=2.0):
                if reply.ok is not None:
                    self._fifo.put((str(reply.ok.key_expr), reply.ok.payload.to_bytes(), time.time_ns()))
        except Exception as e:  # the session closed while fetching
            self.log.debug("fetch of %s ended: %s", key, e)

    def _drain(self) -> None:
        while True:
            item = self._fifo.get(timeout=0.1)
            if item is None:
                if self._fifo.closed:
                    return
                self.recorder.maybe_flush()  # idle: what came last still reaches the disk in time
                continue
            key, payload, t_ns = item
            self.node.stats.received(key)
            try:
                self.recorder.add(key, payload, t_ns)
            except codec.DecodeError as e:
                self.node.stats.rejected(key, e)  # logs at most once a second per key

    def run(self, duration: float = 0.0) -> None:
        """Block until a signal (or ``duration`` seconds when > 0)."""
        self.node.install_signal_handlers()
        deadline = time.monotonic() + duration if duration > 0 else None
        while not self.node.stop_event.is_set():
            left = None if deadline is None else deadline - time.monotonic()
            if left is not None and left <= 0:
                break
            self.node.stop_event.wait(0.2 if left is None else min(0.2, left))

    def stop(self) -> str:
        """Stop receiving, write what is queued, finish the file; returns the one-line summary."""
        try:
            self._sub.undeclare()
        except Exception:
            pass
        self._fifo.close()
        self._writer.join()
        self.recorder.close()
        self.node.close()
        line = self.recorder.summary_line()
        if self.dropped:
            line += f"; dropped {self.dropped} (writer too slow)"
        return line


class ReplayNode:
    """Republishes recorded payloads on their keys, reliably, with the recorded spacing."""

    def __init__(self, records: list[Recorded], opts: ZenohOptions = ZenohOptions(), keys: Keys = Keys()) -> None:
        self.node = Node("replay", opts, keys)
        self.records = records
        self._pubs = {k: self.node.session.declare_publisher(
            k, congestion_control=zenoh.CongestionControl.BLOCK, reliability=zenoh.Reliability.RELIABLE)
            for k in dict.fromkeys(r.key for r in records)}
        # the map is a latched topic (DESIGN.md section 2): answer queries with the last one replayed,
        # so a planner started during the replay still gets it
        self._latest: dict[str, bytes] = {}
        self._queries = Channel(capacity=256)
        self._queryables = [self.node.session.declare_queryable(k, self._queries.put)
                            for k in dict.fromkeys(r.key for r in records if r.msg_type in LATCHED_TYPES)]
        self._answerer = threading.Thread(target=self._answer, name="replay-latched", daemon=True)
        self._answerer.start()

    def _answer(self) -> None:
        while True:
            query = self._queries.get(timeout=0.5)
            if query is None:
                if self._queries.closed:
                    return
                continue
            try:
                key = str(query.key_expr)
                for k, payload in list(self._latest.items()):
                    if key_matches(key, k):
                        query.reply(k, payload)
            except Exception as e:  # the session is closing
                self.node.log.debug("latched reply failed: %s", e)
            finally:
                query.drop()

    def wait_for_subscribers(self, timeout: float) -> bool:
        """Wait until every key has a matching subscriber (or timeout), so the start is not lost."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline and not self.node.stop_event.is_set():
            if all(p.matching_status.matching for p in self._pubs.values()):
                return True
            time.sleep(0.05)
        return False

    def run(self, rate: float, loops: int = 1) -> int:
        self.node.install_signal_handlers()
        stop = self.node.stop_event

        def publish(rec: Recorded) -> None:
            if rec.msg_type in LATCHED_TYPES:
                self._latest[rec.key] = rec.payload
            self._pubs[rec.key].put(rec.payload)
            self.node.stats.published(rec.key)

        def sleep(s: float) -> None:
            stop.wait(s)

        return replay(self.records, rate, publish, sleep=sleep, loops=loops, should_stop=stop.is_set)

    def close(self) -> None:
        for q in self._queryables:
            try:
                q.undeclare()
            except Exception:
                pass
        self._queries.close()
        self._answerer.join(timeout=1.0)
        for p in self._pubs.values():
            try:
                p.undeclare()
            except Exception:
                pass
        self.node.close()
