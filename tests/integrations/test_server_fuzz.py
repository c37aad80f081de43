"""Hostile bytes against the OpenPI-protocol server, generated, seeded and shrunk by
hypothesis: random bytes, truncated and mutated requests, wrong dtypes and shapes, NaN and
infinite states and noise, nested depth bombs, a 1 GB length declared inside msgpack and in
the websocket frame header. Every frame gets an error reply and a clean close, never a
crash, a hang past the timeout, or a reply; the server then still answers a good request.

The default suite runs ``FUZZ_EXAMPLES`` frames per strategy; ``-m slow`` runs
``FUZZ_EXAMPLES_SLOW`` (docs/reliability.md's count)."""

from __future__ import annotations

import os
import struct

import numpy as np
import pytest

from torchrl_flowvla.integrations.openpi import PolicyAdapter, packb, serve_in_thread, unpackb

hypothesis = pytest.importorskip("hypothesis")
websockets_sync = pytest.importorskip("websockets.sync.client")
from fuzz_strategies import declared, depth_bombs, ints, json_like  # noqa: E402
from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402
from websockets.exceptions import ConnectionClosed  # noqa: E402

S, H, D = 32, 6, 8  # conftest.SERVED: the served policy's image size, H, padded width
FUZZ_EXAMPLES = 60
FUZZ_EXAMPLES_SLOW = 2000  # per strategy: 5 strategies, 10,000 frames
TIMEOUT = 10.0  # seconds a frame may take to be answered (an untrained policy: ~5 ms)


@pytest.fixture(scope="module")
def server(served_policy):
    with serve_in_thread(PolicyAdapter(served_policy, fs=1, seed=0)) as srv:
        yield srv


def good_request(seed: int = 0) -> dict:
    rng = np.random.default_rng(seed)
    return {
        "observation/image": rng.integers(0, 256, (S, S, 3), dtype=np.uint8),
        "observation/wrist_image": rng.integers(0, 256, (S, S, 3), dtype=np.uint8),
        "observation/state": rng.standard_normal(8).astype(np.float32),
        "prompt": "put the red block on the plate",
        "noise": rng.standard_normal((H, D)).astype(np.float32),
    }


def _raw_array(data: bytes, dtype: str, shape) -> dict:
    """An openpi msgpack-numpy array with any bytes, dtype string and shape."""
    return {b"__ndarray__": True, b"data": data, b"dtype": dtype, b"shape": shape}


def send_frame(port: int, frame) -> tuple[str, object]:
    """Sends one frame on a fresh connection: ``("error", text)`` for a text reply followed
    by a close, ``("closed", code)`` for a close without a reply, ``("reply", obj)`` for a
    binary reply (which no hostile frame may get)."""
    with websockets_sync.connect(
        f"ws://127.0.0.1:{port}", max_size=None, open_timeout=TIMEOUT, close_timeout=TIMEOUT
    ) as ws:
        unpackb(ws.recv(timeout=TIMEOUT))  # the metadata
        ws.send(frame)
        try:
            reply = ws.recv(timeout=TIMEOUT)  # TimeoutError: a hang, the test fails
        except ConnectionClosed as err:
            return "closed", err.rcvd.code if err.rcvd else None
        if isinstance(reply, bytes):
            return "reply", unpackb(reply)
        with pytest.raises(ConnectionClosed) as closed:
            ws.recv(timeout=TIMEOUT)
        assert closed.value.rcvd.code == 1011, f"closed with {closed.value.rcvd}"
        return "error", reply


def assert_refused(port: int, frame) -> None:
    kind, what = send_frame(port, frame)
    assert kind in ("error", "closed"), f"a hostile frame got a reply: {what!r}"
    if kind == "error":
        assert "Error" in what  # the traceback of a refusal, for the client to raise


# -- the strategies: each frame is invalid by construction -----------------------------------
random_bytes = st.binary(min_size=0, max_size=4096)

truncated = st.builds(
    lambda seed, cut: packb(good_request(seed))[: max(0, cut)],
    st.integers(0, 1000),
    st.integers(0, len(packb(good_request(0))) - 1),
)

random_msgpack = json_like.map(packb)

KEYS = ("observation/image", "observation/wrist_image", "observation/state", "noise")


@st.composite
def mutated(draw) -> bytes:
    """A good request with one field made wrong: a hostile dtype, shape or byte count, a
    NaN or an infinity, a missing key, or a wrong type."""
    obs = good_request(draw(st.integers(0, 100)))
    key = draw(st.sampled_from(KEYS + ("prompt", "fs")))
    how = draw(st.sampled_from(("dtype", "shape", "bytes", "nonfinite", "missing", "type")))
    if key == "prompt":
        obs[key] = draw(st.one_of(ints, st.floats(), st.lists(ints, max_size=3)))
    elif key == "fs":
        obs[key] = draw(st.one_of(st.integers(-(2**63), 0), st.integers(101, 2**64 - 1),
                                  st.floats(), st.text(max_size=4)))  # fmt: skip
    elif how == "missing" and key != "noise":
        del obs[key]
    elif how == "type":
        obs[key] = draw(st.one_of(st.text(max_size=10), st.dictionaries(st.text(max_size=3),
                                                                        ints, max_size=2)))  # fmt: skip
    elif how == "nonfinite" and key in ("observation/state", "noise"):
        arr = obs[key].copy()
        idx = draw(st.integers(0, arr.size - 1))
        arr.reshape(-1)[idx] = draw(st.sampled_from([np.nan, np.inf, -np.inf]))
        obs[key] = arr
    elif how == "shape":
        shape = draw(st.lists(st.integers(0, 70), min_size=0, max_size=4))
        good = obs[key].shape
        if list(good) == shape or (key.startswith("observation/image") and shape == [3, S, S]):
            shape = [*shape, 2]
        data = np.zeros(int(np.prod(shape)) if shape else 1, obs[key].dtype).tobytes()
        obs[key] = _raw_array(data, obs[key].dtype.str, shape)
    elif how == "bytes":  # a byte count that does not fit the declared shape
        arr = obs[key]
        extra = draw(st.integers(1, 64))
        cut = draw(st.booleans())
        data = arr.tobytes()[:-extra] if cut else arr.tobytes() + b"\0" * extra
        obs[key] = _raw_array(data, arr.dtype.str, list(arr.shape))
    else:  # a hostile or wrong dtype string for these bytes
        bad = ["|O", "<U4", "|V8", "<c8", "|b1", "<i8", "<f2", "?", "not-a-dtype", "|S3"]
        if key.startswith("observation/image") or key == "observation/wrist_image":
            bad += ["<f4"]
        dtype = draw(st.sampled_from(bad))
        obs[key] = _raw_array(obs[key].tobytes(), dtype, list(obs[key].shape))
        if key in ("observation/state", "noise") and dtype in ("<i8", "<f2", "|b1", "?", "<c8"):
            # numeric dtypes a state could be read as: make the byte count wrong too
            obs[key][b"data"] = obs[key][b"data"] + b"\0"
    return packb(obs)


other = st.one_of(depth_bombs, declared, random_msgpack)

STRATEGIES = {"random_bytes": random_bytes, "truncated": truncated, "mutated": mutated(),
              "other": other, "text": st.text(max_size=200)}  # fmt: skip


def _fuzz(port: int, strategy, examples: int) -> None:
    @settings(
        max_examples=examples,
        deadline=None,
        derandomize=True,  # seeded: the same frames on every run
        database=None,
        suppress_health_check=list(HealthCheck),
    )
    @given(frame=strategy)
    def check(frame):
        assert_refused(port, frame)

    check()


@pytest.mark.parametrize("name", sorted(STRATEGIES))
def test_hostile_frames_are_refused_and_the_server_stays_up(server, name):
    _fuzz(server.port, STRATEGIES[name], int(os.environ.get("FUZZ_EXAMPLES", FUZZ_EXAMPLES)))
    kind, reply = send_frame(server.port, packb(good_request(5)))
    assert kind == "reply" and np.asarray(reply["actions"]).shape == (H, 4)


@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(STRATEGIES))
def test_hostile_frames_at_scale(server, name):
    _fuzz(server.port, STRATEGIES[name], FUZZ_EXAMPLES_SLOW)
    kind, reply = send_frame(server.port, packb(good_request(6)))
    assert kind == "reply" and np.isfinite(np.asarray(reply["actions"])).all()


def test_a_frame_header_declaring_1_gb_closes_that_connection_only(server):
    """The websocket layer: a binary frame whose header declares 2**30 bytes is refused
    before it is read (close 1009, message too big); the server keeps serving."""
    with websockets_sync.connect(f"ws://127.0.0.1:{server.port}", max_size=None) as ws:
        unpackb(ws.recv(timeout=TIMEOUT))
        mask = b"\x01\x02\x03\x04"
        ws.socket.sendall(b"\x82\xff" + struct.pack(">Q", 2**30) + mask + b"\0" * 64)
        with pytest.raises(ConnectionClosed) as closed:
            ws.recv(timeout=TIMEOUT)
        assert closed.value.rcvd is None or closed.value.rcvd.code == 1009
    kind, reply = send_frame(server.port, packb(good_request(7)))
    assert kind == "reply"


def test_a_good_request_still_gets_the_in_process_chunk(server, served_policy):
    obs = good_request(9)
    kind, reply = send_frame(server.port, packb(obs))
    want = PolicyAdapter(served_policy, fs=1).infer(obs)["actions"]  # the same x0: no draw
    np.testing.assert_allclose(np.asarray(reply["actions"]), want, atol=1e-6)


def test_a_state_of_the_right_size_in_another_shape_is_refused(server):
    """Found by the vla-eval fuzzing: a (2, 4) or (2, 2, 2) state (8 numbers, as the policy
    reads) was flattened and answered; a state is a vector."""
    for shape in ((2, 4), (2, 2, 2), (1, 8)):
        obs = good_request(3)
        obs["observation/state"] = np.zeros(shape, np.float32)
        kind, what = send_frame(server.port, packb(obs))
        assert kind == "error" and "has width" in what, (shape, kind, what)
