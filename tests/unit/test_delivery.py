"""At-least-once delivery as pure logic: the trainer's (actor, stream, seq) table, the actor's outbox
(time passed in), and the trainer's journal (torn tail, bad record, generations)."""

from __future__ import annotations

import numpy as np
import pytest

from common import codec
from common.messages import ExperienceBatch
from services.trainer.delivery import Outbox, StreamTable
from services.trainer.journal import FRAME, HEADER, Journal, scan


def b(seq: int, actor: str = "a0", stream: int = 7, acked: int = -1, n: int = 2) -> ExperienceBatch:
    z = np.zeros((n, 3), np.float32)
    return ExperienceBatch(actor=actor, algo="oddpg", seq=seq, policy_version=0, obs=z + seq, act=z[:, :2],
                           rew=np.zeros(n, np.float32), next_obs=z, terminated=np.zeros(n, np.uint8),
                           truncated=np.zeros(n, np.uint8), stream=stream, acked=acked)


def test_table_takes_each_seq_once_and_counts_holes_until_filled():
    t = StreamTable()
    assert [t.offer(b(s)) for s in (0, 1, 1, 3, 4, 0)] == [True, True, False, True, True, False]
    assert t.duplicates == 2 and t.lost() == {"a0": 1}  # seq 2 missing so far
    assert t.mark_durable() == [("a0", 7, 1)]  # contiguous: the ack stops below the hole
    assert t.offer(b(2))  # resent: the hole fills, the ack moves past everything
    assert t.lost() == {"a0": 0} and t.mark_durable() == [("a0", 7, 4)]
    assert t.mark_durable() == [] and t.acks() == [("a0", 7, 4)]


def test_table_first_sight_mid_stream_waits_for_older_and_acked_gives_them_up():
    t = StreamTable()
    assert t.offer(b(5))  # a v2 stream starts at 0: 0..4 are still to come (resent by the actor)
    assert t.lost() == {"a0": 5} and t.mark_durable() == []
    # the actor says another trainer session acknowledged up to 3: those never come again
    assert t.offer(b(6, acked=3))
    assert t.lost() == {"a0": 5}  # 0..3 given up (4), seq 4 still a hole (1)
    assert t.offer(b(4))
    assert t.lost() == {"a0": 4} and t.mark_durable() == [("a0", 7, 6)]


def test_table_streams_and_v1_senders():
    t = StreamTable()
    assert t.offer(b(0, stream=1)) and t.offer(b(0, stream=2))  # a restarted actor: a new stream
    assert t.offer(b(10, actor="old", stream=0))  # a v1 sender: starts where it is, no loss counted
    assert t.offer(b(11, actor="old", stream=0)) and not t.offer(b(11, actor="old", stream=0))
    assert t.offer(b(0, actor="old", stream=0))  # a restarted v1 sender starts over
    assert t.lost() == {"a0": 0, "old": 0}
    assert {s for _, s, _ in t.acks()} == {1, 2}  # v1 streams cannot resend: not acknowledged
    back = StreamTable()
    back.load_json(t.to_json())
    assert back.to_json() == t.to_json() and not back.offer(b(0, stream=2))


def test_outbox_acks_resends_and_bounds():
    o = Outbox(stream=9, capacity=3, resend_after=5.0)
    for s in range(3):
        o.add(o.stamp(b(s)), now=0.0)
    assert o.full() and len(o) == 3
    assert o.on_ack("T1", 0, now=1.0)  # first session: resend what it does not have yet
    assert [m.seq for m in o.due(1.0, everything=True)] == [1, 2] and o.resent == 2
    assert not o.full() and o.acked == 0
    assert not o.on_ack("T1", 1, now=2.0) and [m.seq for m in o.due(2.0)] == []  # acks advance: no resend
    assert o.due(6.9) == [] and [m.seq for m in o.due(7.1)] == [2]  # stalled for 5 s: resend
    assert o.due(8.0) == [] and o.due(12.0) == []  # just resent: not again before another 5 s
    assert [m.seq for m in o.due(12.2)] == [2]
    assert o.due(20.0) == [] and [m.seq for m in o.due(22.3)] == [2]  # still stalled: the pause doubles
    assert o.on_ack("T2", 1, now=23.0)  # a restarted trainer: everything held goes again at once
    m = o.due(23.0, everything=True)
    assert [x.seq for x in m] == [2] and m[0].stream == 9 and m[0].acked == 1
    o.on_ack("T2", 2, now=24.0)
    assert len(o) == 0 and not o.on_ack("T3", 2, now=25.0)  # nothing held: nothing to resend
    with pytest.raises(ValueError):
        Outbox(1, capacity=0)


def test_journal_round_trip_torn_tail_and_bad_record(tmp_path):
    p = tmp_path / "journal.bin"
    j = Journal(p)
    assert j.open() is None
    payloads = [codec.encode(b(s)) for s in range(4)]
    for x in payloads:
        j.append(x)
    j.sync()
    j.close()
    found = scan(p)
    assert found.payloads == payloads and found.torn == 0 and not found.bad and found.generation == 0
    with open(p, "ab") as f:  # killed inside a write: half a record
        f.write(FRAME.pack(1000, 0) + b"x" * 10)
    j = Journal(p)
    assert j.open().payloads == payloads and scan(p).torn == 0  # the tail is cut
    j.append(payloads[0])
    j.close()
    assert len(scan(p).payloads) == 5
    data = bytearray(p.read_bytes())
    data[HEADER.size + FRAME.size + len(payloads[0]) + FRAME.size + 5] ^= 0xFF  # inside record 2
    p.write_bytes(bytes(data))
    j = Journal(p)
    got = j.open()
    assert got.payloads == payloads[:1]
    assert (tmp_path / "journal.bin.bad-0").exists() and scan(p).payloads == payloads[:1]
    j.restart(3)
    j.close()
    assert scan(p).generation == 3 and scan(p).payloads == []


def test_check_out_and_the_journal(tmp_path):
    from services.trainer.journal import JOURNAL_FILE
    from services.trainer.service import check_out

    j = Journal(tmp_path / JOURNAL_FILE)
    j.open()
    assert check_out(tmp_path, resume=False) is False  # an empty journal: nothing to lose
    j.append(codec.encode(b(0)))
    j.close()
    with pytest.raises(ValueError, match="holds a journal"):  # a run killed before its first checkpoint
        check_out(tmp_path, resume=False)
    assert check_out(tmp_path, resume=True) is False  # fresh, and the journal is replayed
    (tmp_path / "weights.safetensors").write_bytes(b"x")  # the first checkpoint, cut short by a kill
    assert check_out(tmp_path, resume=True) is False  # the journal (generation 0) still has it all
    Journal(tmp_path / JOURNAL_FILE).restart(1)  # a journal after a checkpoint: that one must be whole
    with pytest.raises(ValueError, match="holds no checkpoint"):
        check_out(tmp_path, resume=True)
