"""The hypothesis strategies both servers' fuzz tests draw hostile input from."""

from __future__ import annotations

import struct

from hypothesis import strategies as st

ints = st.integers(-(2**63), 2**64 - 1)  # what msgpack can encode
json_like = st.recursive(
    st.none() | st.booleans() | ints | st.floats() | st.text(max_size=20)
    | st.binary(max_size=20),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=8), inner, max_size=4),
    max_leaves=20,
)  # fmt: skip
depth_bombs = st.integers(600, 200_000).map(lambda d: b"\x91" * d + b"\xc0")  # [[[...nil]]]
declared = st.sampled_from([
    b"\xc6" + struct.pack(">I", 2**30) + b"x" * 16,  # bin32 of 1 GB, 16 bytes sent
    b"\xdb" + struct.pack(">I", 2**30) + b"y" * 16,  # str32 of 1 GB
    b"\xdd" + struct.pack(">I", 2**30),  # array32 of 2**30 items, none sent
    b"\xdf" + struct.pack(">I", 2**30),  # map32 of 2**30 pairs, none sent
])  # fmt: skip
