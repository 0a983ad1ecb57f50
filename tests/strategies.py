"""Hypothesis strategies producing valid instances of every wire message."""

from __future__ import annotations

import dataclasses

import numpy as np
from hypothesis import strategies as st

from common import messages as m

finite = st.floats(allow_nan=False, allow_infinity=False, width=64)
ints = st.integers(min_value=-(2**62), max_value=2**62)
text = st.text(max_size=40)


def arrays(dtype: np.dtype, ndim: int, cols: int | None, finite_only: bool, shape=None):
    if shape is None:
        dims = [st.integers(0, 6) for _ in range(ndim)]
        if cols is not None:
            dims[-1] = st.just(cols)
        shape = st.tuples(*dims)
    if dtype.kind == "f":
        elems = st.floats(width=32, allow_nan=not finite_only, allow_infinity=not finite_only)
    else:
        info = np.iinfo(dtype)
        elems = st.integers(int(info.min), int(info.max))

    @st.composite
    def build(draw):
        shp = draw(shape) if not isinstance(shape, tuple) else shape
        n = int(np.prod(shp))
        vals = draw(st.lists(elems, min_size=n, max_size=n))
        return np.array(vals, dtype=dtype).reshape(shp)

    return build()


def field_strategy(f: dataclasses.Field):
    meta = f.metadata
    if "array" in meta:
        dtype, ndim, cols, fin = meta["array"]
        return arrays(dtype, ndim, cols, fin)
    if "choice" in meta:
        return st.sampled_from(sorted(meta["choice"]))
    return {"float": finite, "int": ints, "str": text, "bytes": st.binary(max_size=64)}[f.type]


@st.composite
def experience_batches(draw):
    b = draw(st.integers(0, 5))
    o = draw(st.integers(1, 6))
    a = draw(st.integers(1, 3))
    f32 = np.dtype("<f4")
    u1 = np.dtype("<u1")
    return m.ExperienceBatch(
        actor=draw(text), algo=draw(text), seq=draw(ints), policy_version=draw(ints),
        obs=draw(arrays(f32, 2, None, True, shape=(b, o))), act=draw(arrays(f32, 2, None, True, shape=(b, a))),
        rew=draw(arrays(f32, 1, None, True, shape=(b,))), next_obs=draw(arrays(f32, 2, None, True, shape=(b, o))),
        terminated=draw(arrays(u1, 1, None, True, shape=(b,))), truncated=draw(arrays(u1, 1, None, True, shape=(b,))),
    )


def message_strategy(cls: type[m.Message]):
    if cls is m.ExperienceBatch:
        return experience_batches()
    if cls is m.PoseEstimate:
        return st.builds(cls, stamp=finite, x=finite, y=finite, theta=finite,
                         cov=arrays(np.dtype("<f4"), 2, 3, True, shape=(3, 3)))
    return st.builds(cls, **{f.name: field_strategy(f) for f in dataclasses.fields(cls)})


any_message = st.one_of(*[message_strategy(c) for c in m.ALL_MESSAGES])
