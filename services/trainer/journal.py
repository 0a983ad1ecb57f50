"""The trainer's experience journal: an append-only, checksummed log of the messages it took.

``{out}/journal.bin`` is the 8-byte magic ``AGVJRNL1``, the journal's generation (u64 little endian),
then records: payload length (u32 LE), CRC-32 of the payload (u32 LE), payload (the message's wire
bytes: a msgpack envelope, ExperienceBatch or EpisodeSummary). No pickle.

The trainer appends every batch it takes, fsyncs at least every ``journal_sync`` seconds and only
then acknowledges those batches as durable. A checkpoint holds everything the journal held, says so
(``journal_next`` = the next generation) and the journal starts over with that generation; on resume
a journal of an older generation is already in the checkpoint and is skipped, one of the next
generation is replayed (duplicates are dropped by (actor, stream, seq) anyway). A torn tail (the
process died inside a write) is cut off when the journal is opened; a record whose checksum fails
ends the readable part, and the file is kept aside as ``journal.bin.bad-<n>`` for a look.
"""

from __future__ import annotations

import logging
import os
import struct
import zlib
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

MAGIC = b"AGVJRNL1"
HEADER = struct.Struct("<8sQ")
FRAME = struct.Struct("<II")
MAX_RECORD = 64 * 1024 * 1024  # common.codec.MAX_PAYLOAD_BYTES
JOURNAL_FILE = "journal.bin"

log = logging.getLogger("agv.trainer")


@dataclass(frozen=True)
class JournalScan:
    generation: int
    payloads: list[bytes]
    end: int          # offset just past the last good record
    size: int         # file size
    bad: bool         # a checksum or framing error before the end (not just a torn tail)

    @property
    def torn(self) -> int:
        """Bytes after the last good record."""
        return self.size - self.end


def _records(data: bytes, start: int) -> Iterator[tuple[int, bytes | None]]:
    """(offset after the record, payload) for each good record; payload None at a bad one (then stop)."""
    pos = start
    while pos + FRAME.size <= len(data):
        n, crc = FRAME.unpack_from(data, pos)
        body_at = pos + FRAME.size
        if n > MAX_RECORD or body_at + n > len(data):
            return  # torn (or a length no writer of ours would write): the readable part ends here
        body = data[body_at:body_at + n]
        if zlib.crc32(body) != crc:
            yield pos, None
            return
        pos = body_at + n
        yield pos, body


def generation_of(path: Path) -> int | None:
    """The generation in a journal's header (None: no journal, or not one of ours)."""
    try:
        with open(path, "rb") as f:
            head = f.read(HEADER.size)
    except OSError:
        return None
    if len(head) < HEADER.size or head[:8] != MAGIC:
        return None
    return HEADER.unpack(head)[1]


def scan(path: Path) -> JournalScan | None:
    """What a journal holds (None: no journal, or not one of ours: too short or wrong magic)."""
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        return None
    if len(data) < HEADER.size:
        return None
    magic, gen = HEADER.unpack_from(data, 0)
    if magic != MAGIC:
        return None
    payloads, end, bad = [], HEADER.size, False
    for pos, body in _records(data, HEADER.size):
        if body is None:
            bad = True
            break
        payloads.append(body)
        end = pos
    return JournalScan(gen, payloads, end, len(data), bad)


class Journal:
    """Appends records to ``path``; ``sync()`` makes them durable; ``restart(gen)`` after a checkpoint."""

    def __init__(self, path: Path, generation: int = 0) -> None:
        self.path = path
        self.generation = generation
        self.records = 0          # records since the last restart (replayed ones included)
        self.transitions = 0      # transitions in them (set by the caller)
        self.dirty = False
        self._f = None

    def open(self) -> JournalScan | None:
        """Open for appending, keeping what is readable (returned, to replay) and cutting a torn tail.

        A journal that is not ours, or of a bad tail, is moved aside rather than overwritten."""
        found = scan(self.path)
        if found is None and self.path.exists() and self.path.stat().st_size > 0:
            self._aside("not a trainer journal")
        if found is not None and found.bad:
            self._aside(f"a bad record at byte {found.end} of {found.size}; {len(found.payloads)} records before "
                        "it are replayed")
            found = JournalScan(found.generation, found.payloads, found.end, found.end, False)
            self._write_fresh(found.generation, found.payloads)
        elif found is not None:
            self.generation = found.generation
            if found.torn:
                log.warning("journal %s: cut a torn tail of %d bytes (the trainer died inside a write)",
                            self.path, found.torn)
                with open(self.path, "r+b") as f:
                    f.truncate(found.end)
                    f.flush()
                    os.fsync(f.fileno())
        if found is None:
            self._write_fresh(self.generation, [])
        self._f = open(self.path, "ab")
        self.records = len(found.payloads) if found else 0
        return found

    def _aside(self, why: str) -> None:
        n = 0
        while self.path.with_name(f"{self.path.name}.bad-{n}").exists():
            n += 1
        dst = self.path.with_name(f"{self.path.name}.bad-{n}")
        os.replace(self.path, dst)
        log.warning("journal %s: %s; kept as %s", self.path, why, dst)

    def _write_fresh(self, generation: int, payloads: list[bytes]) -> None:
        tmp = self.path.with_name(self.path.name + ".tmp")
        with open(tmp, "wb") as f:
            f.write(HEADER.pack(MAGIC, generation))
            for p in payloads:
                f.write(FRAME.pack(len(p), zlib.crc32(p)) + p)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, self.path)
        _fsync_dir(self.path.parent)
        self.generation = generation

    def append(self, payload: bytes) -> None:
        assert self._f is not None, "open() first"
        self._f.write(FRAME.pack(len(payload), zlib.crc32(payload)) + payload)
        self.records += 1
        self.dirty = True

    def sync(self) -> None:
        """Everything appended is on disk when this returns."""
        if self._f is None or not self.dirty:
            return
        self._f.flush()
        os.fsync(self._f.fileno())
        self.dirty = False

    def restart(self, generation: int) -> None:
        """Start over, empty, as ``generation`` (after a checkpoint that holds everything so far)."""
        if self._f is not None:
            self._f.close()
        self._write_fresh(generation, [])
        self._f = open(self.path, "ab")
        self.records = self.transitions = 0
        self.dirty = False

    def close(self) -> None:
        if self._f is not None:
            self.sync()
            self._f.close()
            self._f = None


def _fsync_dir(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)
