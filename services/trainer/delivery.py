"""At-least-once experience delivery, as pure logic (no zenoh, time passed in; DESIGN.md section 7).

An actor process draws a random ``stream`` id at start and numbers its batches 0, 1, 2, ... in it.

- :class:`Outbox` (actor side) keeps every published batch until the trainer's
  :class:`~common.messages.ExperienceAck` says it is durable. It resends what it holds when a new
  trainer session appears (the trainer restarted) or when acknowledgements stop advancing for
  ``resend_after`` seconds (a lost batch leaves a hole the contiguous ack cannot pass). It is
  bounded: when it is full the actor waits instead of stepping on, so nothing is dropped.
- :class:`StreamTable` (trainer side) knows, per (actor, stream), which seqs it has taken, so a
  resent batch is taken once (duplicates are counted and dropped). Its ``next`` is contiguous: every
  seq below it has been taken; ``durable`` is ``next`` at the last journal sync, and ``durable - 1``
  is what the trainer acknowledges. ``lost`` is true across restarts: the table goes into the
  checkpoint and is rebuilt from the journal, and a batch's ``acked`` field tells it which older seqs
  another trainer session acknowledged (those it lacks are lost, not awaited).
"""

from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass, field, replace
from typing import Any

from common.messages import ExperienceBatch

MAX_STREAMS_PER_ACTOR = 8   # older streams (dead actor processes) are forgotten; their holes stay lost
MAX_OUT_OF_ORDER = 100_000  # seqs held above a hole; beyond this the hole is given up as lost
MAX_RESEND_WAIT = 30.0      # s: stalled resends back off (doubling) up to this (or resend_after)


@dataclass
class Stream:
    next: int = 0                          # every seq < next is taken
    above: set[int] = field(default_factory=set)  # taken seqs > next (out of order, above a hole)
    durable: int = 0                       # every seq < durable is journaled (or checkpointed)
    given_up: int = 0                      # seqs that will never come (acknowledged elsewhere, or forgotten)

    def holes(self) -> int:
        if not self.above:
            return 0
        return max(self.above) + 1 - self.next - len(self.above)

    def lost(self) -> int:
        return self.given_up + self.holes()

    def _advance(self) -> None:
        while self.next in self.above:
            self.above.discard(self.next)
            self.next += 1

    def skip_to(self, seq: int) -> None:
        """Seqs below ``seq`` will not come: count the ones not taken as lost."""
        if seq <= self.next:
            return
        taken = sum(1 for s in self.above if s < seq)
        self.given_up += seq - self.next - taken
        self.above = {s for s in self.above if s >= seq}
        self.next = seq
        self._advance()

    def take(self, seq: int) -> bool:
        """True for a seq not taken before (then it is taken), False for a duplicate."""
        if seq < self.next or seq in self.above:
            return False
        if seq == self.next:
            self.next += 1
            self._advance()
        else:
            self.above.add(seq)
            if len(self.above) > MAX_OUT_OF_ORDER:
                self.skip_to(min(self.above))
        return True

    def to_json(self) -> dict[str, Any]:
        return {"next": self.next, "above": sorted(self.above), "durable": self.durable, "given_up": self.given_up}

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> Stream:
        return cls(int(d["next"]), {int(s) for s in d.get("above", [])}, int(d.get("durable", d["next"])),
                   int(d.get("given_up", 0)))


class StreamTable:
    """Per (actor, stream): what the trainer has taken and made durable."""

    def __init__(self) -> None:
        self.streams: dict[str, OrderedDict[int, Stream]] = {}
        self.forgotten_lost: dict[str, int] = {}   # lost seqs of streams dropped from the table
        self.duplicates = 0

    def offer(self, msg: ExperienceBatch) -> bool:
        """Whether ``msg`` is new (take it) or a duplicate (drop it; counted)."""
        per = self.streams.setdefault(msg.actor, OrderedDict())
        st = per.get(msg.stream)
        if st is None:
            # a v2 stream starts at seq 0, so a first sight at seq k leaves 0..k-1 to come (resent);
            # a v1 sender (stream 0) may have run long before this trainer: start where it is
            st = per[msg.stream] = Stream(next=msg.seq if msg.stream == 0 else 0)
            st.durable = st.next
            while len(per) > MAX_STREAMS_PER_ACTOR:
                _, old = per.popitem(last=False)
                self.forgotten_lost[msg.actor] = self.forgotten_lost.get(msg.actor, 0) + old.lost()
        elif msg.stream == 0 and msg.seq == 0 and st.next > 1:  # a restarted v1 sender
            self.forgotten_lost[msg.actor] = self.forgotten_lost.get(msg.actor, 0) + st.lost()
            st = per[msg.stream] = Stream()
        per.move_to_end(msg.stream)
        if msg.acked >= st.next:  # acknowledged by another trainer session: what we lack never comes
            st.skip_to(msg.acked + 1)
        if st.take(msg.seq):
            return True
        self.duplicates += 1
        return False

    def mark_durable(self) -> list[tuple[str, int, int]]:
        """Everything taken so far is durable now; returns (actor, stream, durable seq) that advanced."""
        moved = []
        for actor, per in self.streams.items():
            for sid, st in per.items():
                if st.durable != st.next:
                    st.durable = st.next
                    moved.append((actor, sid, st.next - 1))
        return moved

    def acks(self) -> list[tuple[str, int, int]]:
        """(actor, stream, highest durable seq) of every stream known (v1 streams: they cannot resend)."""
        return [(a, sid, st.durable - 1) for a, per in self.streams.items() for sid, st in per.items() if sid != 0]

    def lost(self) -> dict[str, int]:
        out = dict(self.forgotten_lost)
        for actor, per in self.streams.items():
            out[actor] = out.get(actor, 0) + sum(st.lost() for st in per.values())
        return out

    def to_json(self) -> dict[str, Any]:
        return {"duplicates": self.duplicates, "forgotten_lost": dict(self.forgotten_lost),
                "streams": {a: {str(sid): st.to_json() for sid, st in per.items()} for a, per in self.streams.items()}}

    def load_json(self, d: dict[str, Any]) -> None:
        self.duplicates = int(d.get("duplicates", 0))
        self.forgotten_lost = {str(k): int(v) for k, v in d.get("forgotten_lost", {}).items()}
        self.streams = {str(a): OrderedDict((int(sid), Stream.from_json(st)) for sid, st in per.items())
                        for a, per in d.get("streams", {}).items()}


# ------------------------------------------------------------------------------- actor side


class Outbox:
    """One actor stream's published batches not yet acknowledged as durable, oldest first."""

    def __init__(self, stream: int, capacity: int = 256, resend_after: float = 5.0) -> None:
        if capacity <= 0 or resend_after <= 0:
            raise ValueError("outbox capacity and resend_after must be positive")
        self.stream, self.capacity, self.resend_after = int(stream), int(capacity), float(resend_after)
        self._items: OrderedDict[int, tuple[ExperienceBatch, float]] = OrderedDict()  # seq -> (batch, last sent)
        self.acked = -1              # highest seq acknowledged as durable
        self.trainer: str | None = None  # the trainer session whose acks came last
        self.sessions = 0            # trainer sessions seen
        self.resent = 0
        self._progress = 0.0         # when acks last advanced (or the outbox last went from empty to not)
        self._wait = self.resend_after  # the stall resends back off while nothing is acknowledged
        self._next_try = 0.0

    def __len__(self) -> int:
        return len(self._items)

    def full(self) -> bool:
        return len(self._items) >= self.capacity

    def transitions(self) -> int:
        return sum(len(b.rew) for b, _ in self._items.values())

    def stamp(self, msg: ExperienceBatch) -> ExperienceBatch:
        """The batch as sent: this stream, and what it knows is acknowledged."""
        return replace(msg, stream=self.stream, acked=self.acked)

    def add(self, msg: ExperienceBatch, now: float) -> None:
        """A batch just published (it must be ``stamp``ed)."""
        if not self._items:
            self._progress = now
        self._items[msg.seq] = (msg, now)

    def on_ack(self, trainer: str, durable: int, now: float) -> bool:
        """Take one acknowledgement; True when it comes from a trainer session not seen before
        (then everything still held should be resent at once)."""
        new_session = trainer != self.trainer
        if new_session:
            self.trainer = trainer
            self.sessions += 1
        if durable > self.acked:
            self.acked = durable
            self._progress = now
            self._wait, self._next_try = self.resend_after, 0.0
            while self._items and next(iter(self._items)) <= durable:
                self._items.popitem(last=False)
        return new_session and bool(self._items)

    def due(self, now: float, everything: bool = False) -> list[ExperienceBatch]:
        """Batches to send again: all (a new trainer session) or, when acks have not advanced for
        ``resend_after`` s, those sent longer ago than that; while acks stay stalled (no trainer at
        all) the pause between such resends doubles, up to MAX_RESEND_WAIT. Marked as sent now."""
        if not self._items:
            return []
        if not everything and (now - self._progress < self.resend_after or now < self._next_try):
            return []
        if not everything:
            self._next_try = now + self._wait
            self._wait = min(2 * self._wait, max(MAX_RESEND_WAIT, self.resend_after))
        out = []
        for seq, (msg, sent) in self._items.items():
            if everything or now - sent >= self.resend_after:
                msg = self.stamp(msg)
                self._items[seq] = (msg, now)
                out.append(msg)
        self.resent += len(out)
        return out
