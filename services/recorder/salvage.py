"""Reading an MCAP recording record by record, whatever state it is in (no zenoh, no mcap reader).

A finished recording ends with a summary, a footer and the magic; one whose recorder was killed
(SIGKILL, power loss) ends wherever the last write stopped: *torn*. A recording can also be
*corrupted*: bytes changed on disk or in transfer. :func:`scan` walks the data section itself, so
neither stops it:

- each chunk's CRC-32 is checked; a chunk that fails (or does not parse) is skipped whole, and the
  messages in it are counted from the message index records that follow it (or from the summary's
  statistics, when the file is finished and its summary's own CRC holds);
- a record that makes no sense (an unknown opcode, a length past the end) starts a search for the
  next chunk whose CRC holds; the bytes in between are counted as unreadable;
- at the end, a record cut short is the torn tail.

Channels are known from the chunks (where a recording first defines them), from the summary, and,
for our own recordings, from the ``agvnav.channel`` metadata records the recorder writes outside any
chunk (with their own CRC), so a message whose defining chunk was lost still has its key.
"""

from __future__ import annotations

import struct
import zlib
from dataclasses import dataclass, field

MAGIC = b"\x89MCAP0\r\n"
OP_HEADER, OP_FOOTER, OP_SCHEMA, OP_CHANNEL, OP_MESSAGE, OP_CHUNK, OP_MESSAGE_INDEX = 1, 2, 3, 4, 5, 6, 7
OP_STATISTICS, OP_METADATA, OP_DATA_END = 0x0B, 0x0C, 0x0F
KNOWN_OPS = frozenset(range(0x01, 0x10))
CHANNEL_METADATA = "agvnav.channel"  # name of the recorder's per-channel metadata record


class _Bad(Exception):
    """A record body that does not parse."""


class _Body:
    """Bounds-checked little-endian reads from one record body."""

    def __init__(self, data: bytes | memoryview, start: int = 0, end: int | None = None) -> None:
        self.d, self.p, self.end = data, start, len(data) if end is None else end

    def take(self, n: int) -> bytes:
        if n < 0 or self.p + n > self.end:
            raise _Bad("record body too short")
        out = bytes(self.d[self.p:self.p + n])
        self.p += n
        return out

    def u16(self) -> int:
        return struct.unpack("<H", self.take(2))[0]

    def u32(self) -> int:
        return struct.unpack("<I", self.take(4))[0]

    def u64(self) -> int:
        return struct.unpack("<Q", self.take(8))[0]

    def string(self) -> str:
        try:
            return self.take(self.u32()).decode()
        except UnicodeDecodeError:
            raise _Bad("a string that is not UTF-8") from None

    def bytes32(self) -> bytes:
        return self.take(self.u32())

    def str_map(self) -> dict[str, str]:
        n = self.u32()
        end = self.p + n
        if end > self.end:
            raise _Bad("map past the record")
        out = {}
        while self.p < end:
            k = self.string()
            out[k] = self.string()
        if self.p != end:
            raise _Bad("map length does not match its entries")
        return out


@dataclass(frozen=True)
class ScannedMessage:
    channel_id: int
    sequence: int
    log_time_ns: int
    publish_time_ns: int
    data: bytes


@dataclass(frozen=True)
class ScannedChannel:
    id: int
    topic: str
    message_encoding: str
    schema_name: str      # the message type
    metadata: dict[str, str] = field(default_factory=dict)


@dataclass
class Scan:
    """What a recording holds, and what was wrong with it."""

    size: int = 0
    messages: list[ScannedMessage] = field(default_factory=list)
    channels: dict[int, ScannedChannel] = field(default_factory=dict)
    schemas: dict[int, tuple[str, str, bytes]] = field(default_factory=dict)  # id -> (name, encoding, data)
    finished: bool = False        # the footer and the closing magic are there
    torn_bytes: int = 0           # bytes of the cut-short record at the end (or trailing garbage)
    bad_chunks: int = 0           # chunks skipped: CRC mismatch, or they did not parse
    skipped_messages: int = 0     # messages known to be in what was skipped
    unreadable_bytes: int = 0     # bytes passed over while looking for the next good chunk
    no_channel: int = 0           # messages of a channel defined nowhere readable (skipped)
    problems: list[str] = field(default_factory=list)
    stats_messages: int | None = None  # the summary's message count, when its CRC holds

    @property
    def torn(self) -> bool:
        return not self.finished

    @property
    def corrupt(self) -> bool:
        return bool(self.bad_chunks or self.skipped_messages or self.unreadable_bytes or self.no_channel)

    def note(self, what: str) -> None:
        if len(self.problems) < 20:
            self.problems.append(what)


def _parse_schema(b: _Body) -> tuple[int, tuple[str, str, bytes]]:
    sid = b.u16()
    name = b.string()
    enc = b.string()
    return sid, (name, enc, b.bytes32())


def _parse_channel(b: _Body) -> tuple[int, int, str, str, dict[str, str]]:
    cid, sid = b.u16(), b.u16()
    topic, enc = b.string(), b.string()
    return cid, sid, topic, enc, b.str_map()


def _parse_message(body: bytes | memoryview, start: int, end: int) -> ScannedMessage:
    if end - start < 22:
        raise _Bad("message record too short")
    cid, seq, log_t, pub_t = struct.unpack_from("<HIQQ", body, start)
    return ScannedMessage(cid, seq, log_t, pub_t, bytes(body[start + 22:end]))


def _chunk_records(data: memoryview, start: int, length: int) -> bytes | None:
    """The uncompressed records of a chunk record whose body is data[start:start+length] if its
    header is consistent and its CRC holds; None otherwise (raises _Bad for structure, returns None
    for a CRC mismatch)."""
    b = _Body(data, start, start + length)
    b.u64(), b.u64()  # message start / end time
    size, crc = b.u64(), b.u32()
    comp = b.string()
    n = b.u64()
    if b.p + n != start + length:
        raise _Bad("chunk length does not match its records")
    raw = data[b.p:b.p + n]
    if comp == "":
        records = bytes(raw)
    elif comp == "zstd":
        try:
            import zstandard
        except ImportError:
            raise _Bad("zstd chunk and no zstandard module") from None
        records = zstandard.ZstdDecompressor().decompress(bytes(raw), max_output_size=size)
    elif comp == "lz4":
        try:
            import lz4.frame
        except ImportError:
            raise _Bad("lz4 chunk and no lz4 module") from None
        records = lz4.frame.decompress(bytes(raw))
    else:
        raise _Bad(f"unknown chunk compression {comp[:20]!r}")
    if len(records) != size:
        raise _Bad("chunk size does not match its header")
    if crc and zlib.crc32(records) != crc:
        return None
    return records


def _plausible_chunk(data: memoryview, pos: int, size: int) -> bool:
    """Whether a good (CRC-checked) chunk record starts at ``pos``."""
    if pos + 9 > size or data[pos] != OP_CHUNK:
        return False
    (length,) = struct.unpack_from("<Q", data, pos + 1)
    if length < 40 or pos + 9 + length > size:
        return False
    try:
        return _chunk_records(data, pos + 9, length) is not None
    except Exception:  # _Bad, or a decompressor's own error
        return False


class _Scanner:
    def __init__(self, data: bytes) -> None:
        self.raw = data
        self.data = memoryview(data)
        self.size = len(data)
        self.s = Scan(size=self.size)
        self.fallback: dict[int, ScannedChannel] = {}  # from agvnav.channel metadata
        self.raw_channels: dict[int, tuple[int, str, str, dict[str, str]]] = {}  # id -> (schema id, topic, enc, meta)
        self.trusted: set[int] = set()   # channel ids defined inside a CRC-checked chunk
        self.pending: list[ScannedMessage] = []
        self.chunks_seen = False
        self.in_summary = False          # past the DataEnd record
        self.footer_at = self.size       # where the footer of a finished file starts

    # ---- records -------------------------------------------------------------------------
    def _channel(self, body: _Body, trusted: bool) -> None:
        cid, sid, topic, enc, meta = _parse_channel(body)
        if cid in self.trusted and not trusted:
            return
        self.raw_channels[cid] = (sid, topic, enc, meta)
        if trusted:
            self.trusted.add(cid)

    def _schema(self, body: _Body, trusted: bool) -> None:
        sid, sch = _parse_schema(body)
        if trusted or sid not in self.s.schemas:
            self.s.schemas[sid] = sch

    def _chunk(self, pos: int, length: int) -> bool:
        """Take a chunk's records; False if it was bad (skipped, counted)."""
        try:
            records = _chunk_records(self.data, pos + 9, length)
            if records is None:
                raise _Bad("CRC mismatch")
            msgs: list[ScannedMessage] = []
            rp, rend = 0, len(records)
            while rp < rend:
                if rp + 9 > rend:
                    raise _Bad("a record cut short inside the chunk")
                op = records[rp]
                (n,) = struct.unpack_from("<Q", records, rp + 1)
                start, end = rp + 9, rp + 9 + n
                if end > rend:
                    raise _Bad("a record past the chunk's end")
                if op == OP_SCHEMA:
                    self._schema(_Body(records, start, end), True)
                elif op == OP_CHANNEL:
                    self._channel(_Body(records, start, end), True)
                elif op == OP_MESSAGE:
                    msgs.append(_parse_message(records, start, end))
                rp = end
        except _Bad as e:
            self.s.bad_chunks += 1
            self.s.note(f"chunk at byte {pos}: {e}")
            self.s.skipped_messages += max(self._indexed_messages(pos + 9 + length),
                                           self._walk_messages(pos + 9, length))
            return False
        self.pending.extend(msgs)
        return True

    def _walk_messages(self, start: int, length: int) -> int:
        """Message records a bad chunk seems to hold (as far as its structure still reads)."""
        try:
            b = _Body(self.data, start, start + length)
            b.u64(), b.u64(), b.u64(), b.u32()
            b.string()
            n = b.u64()
        except _Bad:
            return 0
        p, end, count = b.p, min(b.p + n, start + length), 0
        while p + 9 <= end:
            op = self.data[p]
            (ln,) = struct.unpack_from("<Q", self.data, p + 1)
            if op not in (OP_SCHEMA, OP_CHANNEL, OP_MESSAGE) or p + 9 + ln > end:
                break
            count += op == OP_MESSAGE
            p += 9 + ln
        return count

    def _indexed_messages(self, pos: int) -> int:
        """Messages listed by the message index records right after a chunk (0 if none readable)."""
        n = 0
        while pos + 9 <= self.size and self.data[pos] == OP_MESSAGE_INDEX:
            (length,) = struct.unpack_from("<Q", self.data, pos + 1)
            if length < 6 or pos + 9 + length > self.size:
                break
            (entries,) = struct.unpack_from("<I", self.data, pos + 9 + 2)
            if entries % 16 or 6 + entries != length:
                break
            n += entries // 16
            pos += 9 + length
        return n

    def _metadata(self, body: _Body) -> None:
        name = body.string()
        meta = body.str_map()
        if name != CHANNEL_METADATA:
            return
        try:
            cid = int(meta["id"])
            want = channel_metadata_crc(cid, meta["topic"], meta["type"], meta.get("encoding", ""))
            if int(meta["crc"]) != want:
                raise ValueError("crc")
        except (KeyError, ValueError):
            self.s.note("a channel metadata record that does not check out")
            return
        self.fallback[cid] = ScannedChannel(cid, meta["topic"], meta.get("encoding", ""), meta["type"])

    def _footer(self, pos: int, length: int) -> bool:
        """A footer followed by the magic at the very end: the file was finished."""
        end = pos + 9 + length
        if length != 20 or end + len(MAGIC) != self.size or bytes(self.data[end:]) != MAGIC:
            return False
        summary_start, offset_start, crc = struct.unpack_from("<QQI", self.data, pos + 9)
        if summary_start and summary_start < pos and crc:
            got = zlib.crc32(bytes(self.data[pos:pos + 9 + 16]), zlib.crc32(bytes(self.data[summary_start:pos])))
            if got == crc:
                self._summary_stats(summary_start, pos)
            else:
                self.s.note("the summary's CRC does not hold (its statistics are not used)")
        return True

    def _summary_stats(self, start: int, end: int) -> None:
        p = start
        while p + 9 <= end:
            op = self.data[p]
            (n,) = struct.unpack_from("<Q", self.data, p + 1)
            if op == OP_STATISTICS and n >= 8:
                (self.s.stats_messages,) = struct.unpack_from("<Q", self.data, p + 9)
                return
            p += 9 + n

    # ---- the walk ------------------------------------------------------------------------
    def _resync(self, pos: int) -> int:
        """The offset of the next good chunk after ``pos`` (or of a finished file's footer, or the end)."""
        p = pos + 1
        while True:
            p = self.raw.find(b"\x06", p, self.footer_at)
            if p < 0:
                return self.footer_at
            if _plausible_chunk(self.data, p, self.size):
                return p
            p += 1

    def run(self) -> Scan:
        s, data, size = self.s, self.data, self.size
        finished_file = size >= 2 * len(MAGIC) + 29 and bytes(data[size - 8:]) == MAGIC
        if finished_file and data[size - 8 - 29] == OP_FOOTER:
            self.footer_at = size - 8 - 29
        if size >= 8 and bytes(data[:8]) == MAGIC:
            pos = 8
        else:
            s.note("the file does not start with the MCAP magic")
            pos = self._resync(-1)
            s.unreadable_bytes += pos
        while pos < size:
            if pos + 9 > size:
                s.torn_bytes = size - pos
                break
            op = data[pos]
            (length,) = struct.unpack_from("<Q", data, pos + 1)
            end = pos + 9 + length
            if op not in KNOWN_OPS or end > size:
                nxt = self._resync(pos)
                if nxt >= size and not finished_file:  # nothing good after it: the torn tail
                    s.torn_bytes = size - pos
                    break
                if self.in_summary:  # the summary is only an index of what was read already
                    s.note(f"the summary does not read from byte {pos}")
                else:
                    s.unreadable_bytes += nxt - pos
                    s.note(f"unreadable bytes {pos}..{nxt}")
                pos = nxt
                continue
            try:
                if op == OP_CHUNK:
                    self.chunks_seen = True
                    self._chunk(pos, length)
                elif op == OP_MESSAGE and self.chunks_seen:  # chunked files have none outside chunks
                    s.unreadable_bytes += end - pos
                    s.note(f"a stray message record at byte {pos}")
                elif op == OP_MESSAGE:  # an unchunked file
                    self.pending.append(_parse_message(data, pos + 9, end))
                elif op == OP_DATA_END:
                    self.in_summary = True
                elif op == OP_SCHEMA:
                    self._schema(_Body(data, pos + 9, end), False)
                elif op == OP_CHANNEL:
                    self._channel(_Body(data, pos + 9, end), False)
                elif op == OP_METADATA:
                    self._metadata(_Body(data, pos + 9, end))
                elif op == OP_FOOTER and self._footer(pos, length):
                    s.finished = True
                    break
            except _Bad as e:
                s.note(f"record {op:#x} at byte {pos}: {e}")
            pos = end
        self._finish(finished_file)
        return s

    def _finish(self, finished_file: bool) -> None:
        s = self.s
        for cid, (sid, topic, enc, meta) in self.raw_channels.items():
            name = s.schemas.get(sid, ("", "", b""))[0]
            fb = self.fallback.get(cid)
            if not name and fb is not None and fb.topic == topic:
                name = fb.schema_name
            s.channels[cid] = ScannedChannel(cid, topic, enc, name, meta)
        for cid, fb in self.fallback.items():
            s.channels.setdefault(cid, fb)
        for msg in self.pending:
            if msg.channel_id in s.channels:
                s.messages.append(msg)
            else:
                s.no_channel += 1
        if s.no_channel:
            s.note(f"{s.no_channel} messages of channels defined nowhere readable")
        if s.stats_messages is not None:
            # a finished file says how many messages it holds: anything short of that was skipped
            s.skipped_messages = max(s.skipped_messages, s.stats_messages - len(s.messages) - s.no_channel)
        if finished_file and not s.finished:
            s.note("the file ends with the MCAP magic but its footer does not read")


def channel_metadata_crc(cid: int, topic: str, msg_type: str, encoding: str) -> int:
    return zlib.crc32(f"{cid}\0{topic}\0{msg_type}\0{encoding}".encode())


def scan(data: bytes) -> Scan:
    """Everything readable in an MCAP file's bytes (see the module docstring)."""
    return _Scanner(data).run()
