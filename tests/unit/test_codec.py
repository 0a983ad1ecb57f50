import math

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from common import codec
from common import messages as m
from tests.strategies import any_message, message_strategy


@pytest.mark.parametrize("cls", m.ALL_MESSAGES, ids=lambda c: c.TYPE)
@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=st.data())
def test_round_trip_every_type(cls, data):
    msg = data.draw(message_strategy(cls))
    payload = codec.encode(msg)
    assert payload == pack(codec._to_map_generic(msg))  # msgspec's encoder writes msgpack's bytes
    assert codec.decode(payload, cls) == msg
    assert codec.decode_any(payload) == msg


def scan(**over):
    base = dict(stamp=1.5, seq=3, angle_min=-math.pi / 2, angle_max=math.pi / 2,
                angle_increment=math.pi / 360, range_min=0.05, range_max=10.0,
                ranges=np.array([1.0, np.inf, np.nan], np.float32))
    base.update(over)
    return m.LaserScan(**base)


def raw(msg: m.Message) -> dict:
    return codec.to_map(msg)


def pack(d: dict) -> bytes:
    return msgpack.packb(d, use_bin_type=True)


def test_envelope_is_the_documented_map():
    d = msgpack.unpackb(codec.encode(m.Odometry(1.0, 2.0, 3.0, 0.5, 0.1, -0.2)))
    assert d == {"_type": "Odometry", "_v": 1, "stamp": 1.0, "x": 2.0, "y": 3.0, "theta": 0.5,
                 "v": 0.1, "w": -0.2}
    a = msgpack.unpackb(codec.encode(scan()))["ranges"]
    assert a["dtype"] == "<f4" and a["shape"] == [3] and len(a["data"]) == 12


def test_ints_are_accepted_for_floats():
    d = raw(m.Goal(0.0, "g", 1.0, 2.0))
    d["x"] = 1
    assert codec.decode(pack(d), m.Goal).x == 1.0


@pytest.mark.parametrize("mutate, why", [
    (lambda d: d.update(_type="Odometry"), "expected LaserScan"),
    (lambda d: d.update(_v=2), "version"),
    (lambda d: d.pop("_v"), "version"),
    (lambda d: d.pop("seq"), "lacks field 'seq'"),
    (lambda d: d.update(seq=1.5), "integer"),
    (lambda d: d.update(seq=True), "integer"),
    (lambda d: d.update(stamp="now"), "number"),
    (lambda d: d.update(stamp=float("inf")), "not finite"),
    (lambda d: d.update(range_max=float("nan")), "not finite"),
    (lambda d: d["ranges"].update(dtype="<f8"), "dtype"),
    (lambda d: d["ranges"].update(shape=[4]), "length"),
    (lambda d: d["ranges"].update(shape=[3, 1]), "dimensions"),
    (lambda d: d["ranges"].update(shape=[-3]), "shape"),
    (lambda d: d["ranges"].update(data=d["ranges"]["data"][:-1]), "length"),
    (lambda d: d["ranges"].update(shape=[10**9], data=b""), "bound"),
    (lambda d: d.update(ranges=[1.0, 2.0]), "array map"),
])
def test_invalid_fields_raise_decode_error(mutate, why):
    d = raw(scan())
    mutate(d)
    with pytest.raises(codec.DecodeError, match=why):
        codec.decode(pack(d), m.LaserScan)


def test_nonfinite_rejected_where_values_must_be_finite():
    d = raw(m.Path(0.0, "g", "sac", "ok", np.zeros((2, 2), np.float32)))
    d["points"]["data"] = np.array([[0, 0], [np.nan, 1]], "<f4").tobytes()
    with pytest.raises(codec.DecodeError, match="non-finite"):
        codec.decode(pack(d), m.Path)


def test_choices_and_cross_field_checks():
    d = raw(m.Path(0.0, "g", "sac", "ok", np.zeros((2, 2), np.float32)))
    d["status"] = "maybe"
    with pytest.raises(codec.DecodeError, match="one of"):
        codec.decode(pack(d), m.Path)
    e = raw(m.ExperienceBatch("a", "ddpg", 0, 0, np.zeros((2, 3), np.float32), np.zeros((2, 1), np.float32),
                              np.zeros(2, np.float32), np.zeros((2, 3), np.float32), np.zeros(2, np.uint8),
                              np.zeros(2, np.uint8)))
    e["rew"] = {"dtype": "<f4", "shape": [3], "data": bytes(12)}
    with pytest.raises(codec.DecodeError, match="batch size"):
        codec.decode(pack(e), m.ExperienceBatch)


def test_oversized_and_non_msgpack_payloads():
    with pytest.raises(codec.DecodeError, match="over the bound"):
        codec.decode(b"\x00" * (codec.MAX_PAYLOAD_BYTES + 1), m.Odometry)
    for bad in (b"", b"\xc1", b"\x93\x01\x02\x03", codec.encode(scan())[:-5], b"\x81\xa1a"):
        with pytest.raises(codec.DecodeError):
            codec.decode(bad, m.LaserScan)
    with pytest.raises(codec.DecodeError, match="unknown _type"):
        codec.decode_any(pack({"_type": "Nope", "_v": 1}))


@settings(max_examples=400, deadline=None)
@given(st.binary(max_size=300))
def test_random_bytes_raise_only_decode_error(blob):
    for cls in m.ALL_MESSAGES:
        try:
            codec.decode(blob, cls)
        except codec.DecodeError:
            pass


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(msg=any_message, data=st.data())
def test_mutated_valid_payloads_raise_only_decode_error(msg, data):
    payload = bytearray(codec.encode(msg))
    for _ in range(data.draw(st.integers(1, 4))):
        op = data.draw(st.sampled_from(["flip", "cut", "insert"]))
        i = data.draw(st.integers(0, max(len(payload) - 1, 0)))
        if op == "flip" and payload:
            payload[i] ^= data.draw(st.integers(1, 255))
        elif op == "cut":
            del payload[i:]
        else:
            payload[i:i] = data.draw(st.binary(min_size=1, max_size=4))
    try:
        out = codec.decode(bytes(payload), type(msg))
        assert isinstance(out, type(msg))
    except codec.DecodeError:
        pass


def test_a_v3_reader_accepts_v1_and_v2_twists_and_checks_the_field_v2_added():
    # a v1 sender (another client, an old recording) has no ``source``: it reads as "" (not said)
    v1 = {"_type": "Twist", "_v": 1, "stamp": 1.0, "v": 0.2, "w": -0.1, "seq": 7}
    assert codec.decode(pack(v1), m.Twist) == m.Twist(1.0, 0.2, -0.1, 7, source="")
    d = raw(m.Twist(1.0, 0.2, -0.1, 7, source="pid"))
    assert d["_v"] == 3 and d["source"] == "pid"
    assert codec.decode(pack(d), m.Twist).source == "pid"
    assert codec.decode(pack({**d, "_v": 2}), m.Twist).source == "pid"  # a v2 sender reads as it was
    # v3 adds the source "teleop" (agv teleop), no field
    assert codec.decode(pack(raw(m.Twist(1.0, 0.2, 0.0, source="teleop"))), m.Twist).source == "teleop"
    with pytest.raises(codec.DecodeError, match="version 4"):
        codec.decode(pack({**d, "_v": 4}), m.Twist)
    with pytest.raises(codec.DecodeError, match="lacks field 'source'"):  # v2 must carry it
        codec.decode(pack({**v1, "_v": 2}), m.Twist)
    with pytest.raises(codec.DecodeError, match="source"):
        codec.decode(pack({**d, "source": "someone"}), m.Twist)
    with pytest.raises(codec.DecodeError, match="lacks field 'seq'"):  # v1 fields stay required
        codec.decode(pack({k: x for k, x in v1.items() if k != "seq"}), m.Twist)


def _outcome(fn, *args):
    try:
        return "ok", fn(*args)
    except codec.DecodeError as e:
        return "error", str(e)


_ODD_VALUES = st.one_of(st.none(), st.booleans(), st.integers(-3, 2**40), st.floats(allow_nan=True),
                        st.text(max_size=5), st.binary(max_size=8), st.lists(st.integers(-1, 4), max_size=3),
                        st.sampled_from(["<f4", "<f8", "|u1", "teleop", "pid", "reached", "idle"]),
                        st.dictionaries(st.sampled_from(["dtype", "shape", "data", "x"]),
                                        st.one_of(st.sampled_from(["<f4", "|u1"]), st.lists(st.integers(-1, 4), max_size=2),
                                                  st.binary(max_size=16)), max_size=4))


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(msg=any_message, data=st.data())
def test_compiled_codec_paths_match_the_generic_ones(msg, data):
    # the same bytes out, and for a map with odd fields the same message or the same error
    assert pack(codec.to_map(msg)) == pack(codec._to_map_generic(msg))
    d = codec.to_map(msg)
    for _ in range(data.draw(st.integers(1, 3))):
        name = data.draw(st.sampled_from(sorted(d)))
        if data.draw(st.booleans()):
            d.pop(name, None)
        else:
            d[name] = data.draw(_ODD_VALUES)
    cls = type(msg)
    fast, slow = _outcome(codec._BUILD[cls], dict(d)), _outcome(codec._build, cls, dict(d))
    assert fast == slow
    # the decoder subscribers run (msgspec, falling back to the msgpack path) gives the same outcome
    assert _outcome(codec.decoder(cls), pack(d)) == _outcome(codec._SLOW_DECODERS[cls], pack(d))


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(msg=any_message, data=st.data())
def test_msgspec_decoder_matches_the_msgpack_one_on_mutated_bytes(msg, data):
    payload = bytearray(codec.encode(msg))
    for _ in range(data.draw(st.integers(1, 3))):
        i = data.draw(st.integers(0, max(len(payload) - 1, 0)))
        if data.draw(st.booleans()) and payload:
            payload[i] ^= data.draw(st.integers(1, 255))
        else:
            payload[i:i] = data.draw(st.binary(min_size=1, max_size=3))
    cls = type(msg)
    assert _outcome(codec.decoder(cls), bytes(payload)) == _outcome(codec._SLOW_DECODERS[cls], bytes(payload))


def test_msgspec_decoder_on_maps_msgspec_refuses_or_msgpack_reads_otherwise():
    good = raw(scan())
    d = codec.decoder(m.LaserScan)
    head, body = pack(good)[0], pack(good)[1:]  # a fixmap: its header, its entries
    cases = [
        {**good, "extra": 1},  # an unknown key: ignored, as the msgpack path does
        {**good, "extra": {1: 2}},  # an unknown key holding what msgpack's strict_map_key refuses
        {**good, "ranges": {**good["ranges"], "x": 1}},  # an array map with a fourth key
        {**good, "stamp": 2},  # an int for a float
        {**good, "seq": 2**64 - 1},
        {**good, "angle_min": 1e308 * 10},
    ]
    more = bytes([head + 1])  # one entry more
    raws = [more + body + pack("seq") + pack(9),  # a key twice: the last one wins, as in msgpack
            more + body + pack("_type") + pack("Odometry"),  # _type twice: the last one read
            more + body + pack(b"seq") + pack(9),  # a binary key
            pack(good) + b"\x00"]  # trailing bytes
    for payload in [pack(c) for c in cases] + raws:
        assert _outcome(d, payload) == _outcome(codec._SLOW_DECODERS[m.LaserScan], payload)
    assert _outcome(d, raws[0])[1].seq == 9


def test_compiled_encoder_takes_numpy_scalars_and_unusual_arrays_as_the_generic_one():
    msgs = [m.Odometry(np.float32(1.5), np.float64(2.0), 3, 0.5, 0.1, -0.2),
            scan(seq=np.int64(4), ranges=np.arange(6, dtype=np.float64)[::2]),  # float64, strided
            scan(ranges=[1.0, 2.0]),  # a list
            scan(ranges=np.arange(8, dtype=np.float32)[::2]),  # the right dtype, strided
            m.Path(0.0, "g", "astar", "ok", np.asfortranarray(np.arange(8, dtype=np.float32).reshape(4, 2)))]
    for msg in msgs:
        assert pack(codec.to_map(msg)) == pack(codec._to_map_generic(msg))
        assert codec.decode(codec.encode(msg), type(msg)) == codec.decode(pack(codec._to_map_generic(msg)), type(msg))
        assert codec.encode(msg) == pack(codec._to_map_generic(msg))


def test_an_encode_that_fails_leaves_nothing_behind_for_the_next():
    # encode keeps one msgpack Packer per thread: a failed pack must not leak into the next payload
    good = m.Twist(1.0, 0.1, 0.2, 3, "pid")
    for bad in (m.Twist(1.0, 0.1, 0.2, 2**70, "pid"), m.Goal(1.0, "g\ud800", 0.0, 0.0)):
        with pytest.raises((OverflowError, UnicodeEncodeError)):
            codec.encode(bad)
        assert codec.encode(good) == pack(codec._to_map_generic(good))


def test_one_encoder_and_decoder_serve_every_thread():
    # msgspec's Encoder and the per-class Decoders are shared by all threads (a node's publishers and
    # subscriber workers): concurrent calls must give every thread its own bytes and messages
    import threading

    msgs = [scan(seq=i, ranges=np.full(i + 1, float(i), np.float32)) for i in range(8)]
    want = [pack(codec._to_map_generic(x)) for x in msgs]
    bad = []

    def work(k: int) -> None:
        for j in range(1500):
            i = (j + k) % len(msgs)
            b = codec.encode(msgs[i])
            if b != want[i] or codec.decode(b, m.LaserScan) != msgs[i]:
                bad.append((k, i))

    threads = [threading.Thread(target=work, args=(k,)) for k in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not bad
