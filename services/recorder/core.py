"""Recording and replay of wire traffic, as pure logic (no zenoh).

A recording is an MCAP file with one channel per key expression. Messages keep their wire bytes
(message encoding ``msgpack``, the envelope of DESIGN.md section 2), and each message type has a
``jsonschema`` schema named after its ``_type`` that describes the envelope's fields, so any MCAP
tool can list what a file holds. ``log_time`` is the receive time (ns since the Unix epoch) and
``publish_time`` is the message ``stamp`` (simulation seconds -> ns) where the type has one.

The Foxglove export (``agv export --foxglove``) is the live view's conversion run over a recording:
services/viewer/export.py (see ``deploy/README.md`` for the mapping).

A SIGKILLed recorder loses at most about a second: chunks are at most ``CHUNK_SIZE`` and the writer
closes the chunk in progress, flushes and fsyncs at least every ``FLUSH_PERIOD`` s. Reading goes
through :mod:`services.recorder.salvage`, record by record, so a torn file (no summary) reads up to
its last whole chunk and a corrupted one reads every chunk whose CRC holds; :class:`ReadReport` says
what was missing, and :func:`recover` writes what was read as a finished file.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import time
from collections import Counter
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import IO, Any

from mcap.writer import CompressionType, Writer

from common import codec
from common.keys import message_for_key
from common.messages import BY_TYPE, Message
from services.recorder import salvage

MESSAGE_ENCODING = "msgpack"
SCHEMA_ENCODING = "jsonschema"
PROFILE = "agvnav"
CHUNK_SIZE = 256 * 1024   # bytes: a chunk closes at this size ...
FLUSH_PERIOD = 0.5        # ... or this many seconds after the last flush, whichever comes first


class RecordingError(ValueError):
    """A file that is not a readable recording (missing, truncated, not MCAP)."""


# ---------------------------------------------------------------------------- schemas


def _field_schema(f: dataclasses.Field) -> dict[str, Any]:
    if "array" in f.metadata:
        dtype, ndim, cols, _ = f.metadata["array"]
        return {"type": "object", "description": f"{ndim}-d array of {dtype.str}"
                + (f" with {cols} columns" if cols else ""),
                "properties": {"dtype": {"const": dtype.str},
                               "shape": {"type": "array", "items": {"type": "integer"}},
                               "data": {"type": "string", "contentEncoding": "base64"}}}
    if "choice" in f.metadata:
        return {"type": "string", "enum": sorted(f.metadata["choice"])}
    kind = {"float": "number", "int": "integer", "str": "string"}.get(str(f.type))
    if kind:
        return {"type": kind}
    return {"type": "string", "contentEncoding": "base64"}  # bytes


def envelope_schema(cls: type[Message]) -> bytes:
    """A JSON Schema of a message type's envelope (binary fields are msgpack bin on the wire)."""
    fields = dataclasses.fields(cls)
    schema = {"title": cls.TYPE, "type": "object",
              "properties": {"_type": {"const": cls.TYPE}, "_v": {"const": cls.VERSION},
                             **{f.name: _field_schema(f) for f in fields}},
              "required": ["_type", "_v", *(f.name for f in fields)]}
    return json.dumps(schema, separators=(",", ":")).encode()


def publish_time_ns(msg: Message, log_time_ns: int) -> int:
    """The message's own stamp in ns; types without a stamp (experience, weights) use log_time."""
    stamp = getattr(msg, "stamp", None)
    if isinstance(stamp, float) and math.isfinite(stamp) and stamp >= 0.0:
        return int(round(stamp * 1e9))
    return log_time_ns


def validate(key: str, payload: bytes) -> Message:
    """Decode a sample as the type its key carries (any known type for keys outside the contract)."""
    expected = message_for_key(key)
    return codec.decode(payload, expected) if expected else codec.decode_any(payload)


# ---------------------------------------------------------------------------- writing


class McapRecorder:
    """Writes valid samples to an MCAP file; invalid ones are counted per key and dropped.

    ``maybe_flush()`` (the writer thread calls it after every sample and when idle) closes the chunk
    in progress and flushes it to disk every ``flush_period`` s, so a killed recorder loses at most
    that much; each channel is also described in a metadata record outside any chunk, so a reader
    still knows a channel whose first chunk was lost."""

    def __init__(self, out: str | IO[bytes], flush_period: float = FLUSH_PERIOD,
                 chunk_size: int = CHUNK_SIZE, clock: Callable[[], float] = time.monotonic) -> None:
        self._file: IO[bytes] | None = open(out, "wb") if isinstance(out, str) else None
        stream = self._file if self._file is not None else out
        self._stream = stream
        # no compression: zstd/lz4 are optional extras of the mcap package and not installed
        self._writer = Writer(stream, chunk_size=chunk_size, compression=CompressionType.NONE)
        self._writer.start(profile=PROFILE, library="agvnav-recorder")
        stream.flush()  # the magic and header on disk at once: a recorder killed early leaves an empty recording
        self.flush_period, self._clock = float(flush_period), clock
        self._last_flush = clock()
        self._unflushed = 0
        self.flushes = 0
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._seq: Counter[str] = Counter()
        self.recorded: Counter[str] = Counter()
        self.rejected: Counter[str] = Counter()
        self._closed = False

    def _channel(self, key: str, msg_type: str) -> int:
        cid = self._channels.get(key)
        if cid is None:
            sid = self._schemas.get(msg_type)
            if sid is None:
                sid = self._writer.register_schema(msg_type, SCHEMA_ENCODING, envelope_schema(BY_TYPE[msg_type]))
                self._schemas[msg_type] = sid
            cid = self._writer.register_channel(key, MESSAGE_ENCODING, sid, {"type": msg_type})
            self._channels[key] = cid
            self._writer.add_metadata(salvage.CHANNEL_METADATA, {
                "id": str(cid), "topic": key, "type": msg_type, "encoding": MESSAGE_ENCODING,
                "crc": str(salvage.channel_metadata_crc(cid, key, msg_type, MESSAGE_ENCODING))})
        return cid

    def add(self, key: str, payload: bytes, log_time_ns: int) -> Message:
        """Record one sample and return it decoded; an invalid one is counted and raises DecodeError."""
        try:
            msg = validate(key, payload)
        except codec.DecodeError:
            self.rejected[key] += 1
            raise
        self.add_decoded(key, msg, payload, log_time_ns, publish_time_ns(msg, log_time_ns))
        return msg

    def add_decoded(self, key: str, msg: Message, payload: bytes, log_time_ns: int, publish_ns: int) -> None:
        cid = self._channel(key, msg.TYPE)
        self._writer.add_message(cid, log_time=log_time_ns, data=bytes(payload), publish_time=publish_ns,
                                 sequence=self._seq[key])
        self._seq[key] += 1
        self.recorded[key] += 1
        self._unflushed += 1
        self.maybe_flush()

    def maybe_flush(self) -> None:
        """Flush if ``flush_period`` has passed since the last flush and something is waiting."""
        if self._unflushed and not self._closed and self._clock() - self._last_flush >= self.flush_period:
            self.flush()

    def flush(self) -> None:
        """Close the chunk in progress and put it on disk (flush + fsync)."""
        self._writer.flush()
        fileno = getattr(self._stream, "fileno", None)
        if fileno is not None:
            try:
                os.fsync(fileno())
            except (OSError, ValueError):  # not a real file (BytesIO), or closed
                pass
        self._last_flush = self._clock()
        self._unflushed = 0
        self.flushes += 1

    def close(self, metadata: dict[str, str] | None = None) -> None:
        """Write the summary section (statistics, indexes); the file is complete after this."""
        if self._closed:
            return
        self._closed = True
        self._writer.add_metadata("recorder", {
            "recorded": json.dumps(dict(self.recorded)), "rejected": json.dumps(dict(self.rejected)),
            **(metadata or {})})
        self._writer.finish()
        if self._file is not None:
            self._file.close()

    def summary_line(self) -> str:
        parts = [f"{k}={n}" for k, n in sorted(self.recorded.items())]
        total_bad = sum(self.rejected.values())
        return (f"recorded {sum(self.recorded.values())} messages on {len(self.recorded)} keys"
                + (": " + ", ".join(parts) if parts else "") + f"; rejected {total_bad}")


# ---------------------------------------------------------------------------- reading


@dataclass(frozen=True)
class Recorded:
    key: str
    msg_type: str
    payload: bytes
    log_time_ns: int
    publish_time_ns: int


def key_matches(pattern: str, key: str) -> bool:
    """Zenoh key-expression matching for the patterns a user types: ``*`` is one chunk, ``**`` any."""
    return _match(pattern.split("/"), key.split("/"))


def _match(pat: list[str], key: list[str]) -> bool:
    if not pat:
        return not key
    head = pat[0]
    if head == "**":
        return any(_match(pat[1:], key[i:]) for i in range(len(key) + 1))
    if not key:
        return False
    return (head == "*" or head == key[0]) and _match(pat[1:], key[1:])


@dataclass(frozen=True)
class ReadReport:
    """What reading a recording found wrong with it (nothing, for a finished and intact file)."""

    path: str
    messages: int
    finished: bool
    torn_bytes: int = 0
    bad_chunks: int = 0
    skipped_messages: int = 0
    unreadable_bytes: int = 0
    no_channel: int = 0
    span_s: float = 0.0
    problems: tuple[str, ...] = ()
    exact: bool = False   # skipped_messages is exact (the summary's statistics held), not a lower bound

    @property
    def torn(self) -> bool:
        return not self.finished

    @property
    def corrupt(self) -> bool:
        return bool(self.bad_chunks or self.skipped_messages or self.unreadable_bytes or self.no_channel)

    def warnings(self) -> list[str]:
        """One line per problem (torn, corrupted), for stderr; empty for a good file."""
        out = []
        if self.torn:
            out.append(f"warning: {self.path} is torn (not finished: was its recorder killed?): read "
                       f"{self.messages} messages, {self.span_s:.1f} s"
                       + (f"; {self.torn_bytes} bytes at the end cut short" if self.torn_bytes else ""))
        if self.corrupt:
            n = f"{self.skipped_messages}" if self.exact else f"at least {self.skipped_messages}"
            parts = [f"{n} messages in {self.bad_chunks} bad chunks" if self.bad_chunks else f"{n} messages"]
            if self.unreadable_bytes:
                parts.append(f"{self.unreadable_bytes} unreadable bytes")
            if self.no_channel:
                parts.append(f"{self.no_channel} messages of an unknown channel")
            out.append(f"warning: {self.path} is corrupted: skipped {', '.join(parts)}; read {self.messages} "
                       "messages whose chunks check out")
        return out


def read_recording(path: str, patterns: Iterable[str] = ()) -> list[Recorded]:
    """Every readable message of a recording in log-time order, optionally only keys matching
    ``patterns`` (torn or corrupted files: what can be read; see :func:`read_recording_report`)."""
    return read_recording_report(path, patterns)[0]


def read_recording_report(path: str, patterns: Iterable[str] = ()) -> tuple[list[Recorded], ReadReport]:
    """:func:`read_recording` plus what was wrong with the file. RecordingError: no file, or nothing
    in it is MCAP."""
    records, report, _ = _read(path, patterns)
    return records, report


def _read(path: str, patterns: Iterable[str] = ()) -> tuple[list[Recorded], ReadReport, salvage.Scan]:
    patterns = list(patterns)
    try:
        with open(path, "rb") as f:
            data = f.read()
    except FileNotFoundError:
        raise RecordingError(f"{path}: no such file") from None
    except IsADirectoryError:
        raise RecordingError(f"{path}: is a directory") from None
    except OSError as e:
        raise RecordingError(f"{path}: cannot read: {e.strerror or e}") from None
    sc = salvage.scan(data)
    if not data.startswith(salvage.MAGIC) and not sc.messages:
        raise RecordingError(f"{path}: not a readable MCAP recording (no MCAP magic, no readable chunk)")
    out = []
    for msg in sorted(sc.messages, key=lambda m: m.log_time_ns):  # stable: file order within a time
        ch = sc.channels[msg.channel_id]
        if patterns and not any(key_matches(p, ch.topic) for p in patterns):
            continue
        out.append(Recorded(ch.topic, ch.schema_name, msg.data, msg.log_time_ns, msg.publish_time_ns))
    times = [m.log_time_ns for m in sc.messages]
    span = (max(times) - min(times)) / 1e9 if times else 0.0
    report = ReadReport(path, len(sc.messages), sc.finished, sc.torn_bytes, sc.bad_chunks, sc.skipped_messages,
                        sc.unreadable_bytes, sc.no_channel, span, tuple(sc.problems), sc.stats_messages is not None)
    return out, report, sc


def recover(src: str, dst: str) -> tuple[ReadReport, McapRecorder]:
    """Write what can be read of ``src`` (torn or corrupted) to ``dst`` as a finished recording:
    the same keys, payloads, log and publish times, in file order. Payloads that do not decode as
    their key's type are counted in the recorder's ``rejected`` and left out."""
    _, report, sc = _read(src)
    rec = McapRecorder(dst, flush_period=float("inf"), chunk_size=1024 * 1024)
    try:
        for msg in sc.messages:
            key = sc.channels[msg.channel_id].topic
            try:
                decoded = validate(key, msg.data)
            except codec.DecodeError:
                rec.rejected[key] += 1
                continue
            rec.add_decoded(key, decoded, msg.data, msg.log_time_ns, msg.publish_time_ns)
    finally:
        rec.close({"recovered_from": os.path.basename(src), "finished": str(report.finished).lower(),
                   "torn_bytes": str(report.torn_bytes), "bad_chunks": str(report.bad_chunks),
                   "skipped_messages": str(report.skipped_messages)})
    return report, rec


# ---------------------------------------------------------------------------- replay timing


def schedule(log_times_ns: list[int], rate: float) -> list[float]:
    """Seconds after the start at which each message is due: original spacing divided by ``rate``."""
    if rate <= 0 or not math.isfinite(rate):
        raise ValueError(f"--rate must be a positive number, not {rate}")
    if not log_times_ns:
        return []
    t0 = log_times_ns[0]
    return [(t - t0) / 1e9 / rate for t in log_times_ns]


def pass_period(due: list[float], min_period: float = 0.1) -> float:
    """Seconds from one loop pass to the next: the pass plus one mean message gap, so a looped
    recording keeps its rhythm across the seam (and never spins faster than ``min_period``)."""
    if not due:
        return min_period
    gap = due[-1] / (len(due) - 1) if len(due) > 1 else 0.0
    return max(due[-1] + gap, min_period)


def replay(records: list[Recorded], rate: float, publish: Callable[[Recorded], None],
           clock: Callable[[], float] = time.monotonic, sleep: Callable[[float], None] = time.sleep,
           loops: int = 1, should_stop: Callable[[], bool] = lambda: False) -> int:
    """Publish ``records`` at their recorded spacing (scaled by ``rate``); ``loops=0`` repeats until
    stopped. Timing is against the start of each pass, so delays do not accumulate. Returns the count."""
    due = schedule([r.log_time_ns for r in records], rate)
    period = pass_period(due)
    sent = 0
    n = 0
    start = clock()
    while records and (loops == 0 or n < loops):
        for rec, t in zip(records, due, strict=True):
            wait = start + t - clock()
            if wait > 0:
                sleep(wait)
            if should_stop():
                return sent
            publish(rec)
            sent += 1
        n += 1
        start = max(start + period, clock())  # the next pass; never in the past
    return sent
