"""Hostile input against the vla-eval model server (issue 35), generated, seeded and shrunk
by hypothesis, through vla-eval's own client and protocol: observations with one field
made wrong (images of another dtype or shape or missing, NaN and infinite states and noise,
states of another width or type, a task description that is no string, fs out of range),
random msgpack trees as observations, and raw frames (random bytes, truncated messages,
depth bombs, 1 GB lengths declared inside msgpack). Each observation gets an ERROR reply and
the session goes on; each raw frame closes its connection; never a crash, a hang past the
timeout, or an action computed from garbage; the server then still answers a good
observation with the in-process chunk.

The default suite runs ``FUZZ_EXAMPLES`` cases per strategy; ``-m slow`` runs
``FUZZ_EXAMPLES_SLOW`` (docs/reliability.md's count)."""

from __future__ import annotations

import os

import anyio
import numpy as np
import pytest

pytest.importorskip("vla_eval")
pytest.importorskip("hypothesis")
import msgpack  # noqa: E402
import websockets  # noqa: E402
from anyio.from_thread import start_blocking_portal  # noqa: E402
from fuzz_strategies import declared, depth_bombs, ints, json_like  # noqa: E402
from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402
from vla_eval.connection import Connection  # noqa: E402
from vla_eval.model_servers.serve import serve_async  # noqa: E402
from vla_eval.protocol.messages import Message, MessageType, pack_message  # noqa: E402

from torchrl_flowvla.integrations.vla_eval import FlowVLAModelServer  # noqa: E402

S, H, D = 32, 6, 8  # conftest.SERVED
FUZZ_EXAMPLES = 40
FUZZ_EXAMPLES_SLOW = 3400  # per strategy: 3 strategies, 10,200 cases
TIMEOUT = 10.0


@pytest.fixture(scope="module", autouse=True)
def raw_images():
    """The client sends images as raw arrays (vla-eval's PNG codec cannot encode a 1x1x1
    image, so a shape the server must refuse would never leave the client)."""
    from vla_eval.protocol import numpy_codec

    before = numpy_codec.get_image_format()
    numpy_codec.set_image_format("raw")
    yield
    numpy_codec.set_image_format(before)


@pytest.fixture(scope="module")
def url(served_policy):
    server = FlowVLAModelServer(policy=served_policy, fs=1, replan=1)
    with start_blocking_portal() as portal:
        future, port = portal.start_task(serve_async, server, "127.0.0.1", 0)
        yield f"ws://127.0.0.1:{port}"
        future.cancel()


def good_observation(seed: int = 0) -> dict:
    rng = np.random.default_rng(seed)
    return {
        "images": {
            "agentview": rng.integers(0, 256, (S, S, 3), dtype=np.uint8),
            "wrist": rng.integers(0, 256, (S, S, 3), dtype=np.uint8),
        },
        "task_description": "put the red block on the plate",
        "states": rng.standard_normal(8),
        "noise": rng.standard_normal((H, D)).astype(np.float32),
    }


async def _act(url: str, obs) -> tuple[str, object]:
    async with Connection(url, max_retries=1, timeout=TIMEOUT) as conn:
        await conn.start_episode({})
        try:
            return "action", await conn.act(obs)
        except RuntimeError as err:  # the server's ERROR reply
            return "error", str(err)


def act(url: str, obs) -> tuple[str, object]:
    return anyio.run(_act, url, obs)


@st.composite
def mutated(draw) -> dict:
    """A good observation with one field made wrong (every case invalid by construction)."""
    obs = good_observation(draw(st.integers(0, 100)))
    field = draw(st.sampled_from(("agentview", "wrist", "states", "noise", "task", "fs")))
    if field in ("agentview", "wrist"):
        how = draw(st.sampled_from(("dtype", "shape", "missing", "type")))
        if how == "missing":
            del obs["images"][field]
        elif how == "type":
            obs["images"][field] = draw(json_like.filter(lambda v: not isinstance(v, dict)))
        elif how == "dtype":
            dtype = draw(st.sampled_from(["float32", "float64", "int64", "int16", "bool"]))
            obs["images"][field] = obs["images"][field].astype(dtype)
        else:
            shape = draw(st.lists(st.integers(1, 40), min_size=1, max_size=4))
            if shape in ([S, S, 3], [3, S, S]):
                shape = [*shape, 2]
            obs["images"][field] = np.zeros(shape, np.uint8)
    elif field in ("states", "noise"):
        good = obs[field]
        how = draw(st.sampled_from(("nonfinite", "width", "type")))
        if how == "nonfinite":
            arr = good.copy()
            arr.reshape(-1)[draw(st.integers(0, arr.size - 1))] = draw(
                st.sampled_from([np.nan, np.inf, -np.inf])
            )
            obs[field] = arr
        elif how == "width":
            shape = draw(st.lists(st.integers(0, 12), min_size=1, max_size=3))
            if tuple(shape) == good.shape:
                shape = [*shape, 2]
            obs[field] = np.zeros(shape, good.dtype)
        else:
            obs[field] = draw(st.text(max_size=8) | st.dictionaries(st.text(max_size=3), ints))
    elif field == "task":
        obs["task_description"] = draw(ints | st.floats() | st.lists(ints, max_size=3) | st.none())
    else:
        obs["fs"] = draw(st.integers(-(2**63), 0) | st.integers(101, 2**63 - 1)
                         | st.floats() | st.text(max_size=4))  # fmt: skip
    return obs


random_observation = st.dictionaries(st.text(max_size=10), json_like, max_size=5)

_good = pack_message(Message(type=MessageType.OBSERVATION, payload=good_observation(0), seq=1))
truncated = st.integers(0, len(_good) - 1).map(lambda cut: _good[:cut])
raw_frames = st.one_of(st.binary(max_size=4096), depth_bombs, declared, truncated)

OBSERVATIONS = {"mutated": mutated(), "random_observation": random_observation}


def _settings(examples: int):
    return settings(
        max_examples=examples,
        deadline=None,
        derandomize=True,  # seeded: the same cases on every run
        database=None,
        suppress_health_check=list(HealthCheck),
    )


def fuzz_observations(url: str, strategy, examples: int) -> None:
    @_settings(examples)
    @given(obs=strategy)
    def check(obs):
        kind, what = act(url, obs)
        assert kind == "error", f"a hostile observation got an action: {what!r}"

    check()


async def _send_raw(url: str, frame: bytes) -> str:
    async with websockets.connect(url, max_size=None, open_timeout=TIMEOUT) as ws:
        hello = Message(type=MessageType.HELLO, payload={}, seq=0)
        await ws.send(pack_message(hello))
        await ws.recv()
        await ws.send(frame)
        try:
            with anyio.fail_after(TIMEOUT):  # a hang fails the test
                reply = await ws.recv()
        except websockets.exceptions.ConnectionClosed:
            return "closed"
        message = msgpack.unpackb(reply, raw=False)
        return "error" if message.get("type") == MessageType.ERROR.value else f"reply {message}"


def fuzz_raw(url: str, examples: int) -> None:
    @_settings(examples)
    @given(frame=raw_frames)
    def check(frame):
        assert anyio.run(_send_raw, url, frame) in ("closed", "error")

    check()


@pytest.mark.parametrize("name", sorted(OBSERVATIONS))
def test_hostile_observations_get_errors_and_the_server_stays_up(url, served_policy, name):
    fuzz_observations(url, OBSERVATIONS[name], int(os.environ.get("FUZZ_EXAMPLES", FUZZ_EXAMPLES)))
    kind, action = act(url, good_observation(5))
    assert kind == "action" and np.isfinite(np.asarray(action["actions"])).all()


def test_raw_frames_close_their_connection_and_the_server_stays_up(url):
    fuzz_raw(url, int(os.environ.get("FUZZ_EXAMPLES", FUZZ_EXAMPLES)))
    kind, action = act(url, good_observation(6))
    assert kind == "action" and np.asarray(action["actions"]).shape == (4,)


@pytest.mark.slow
@pytest.mark.parametrize("name", [*sorted(OBSERVATIONS), "raw"])
def test_hostile_input_at_scale(url, name):
    if name == "raw":
        fuzz_raw(url, FUZZ_EXAMPLES_SLOW)
    else:
        fuzz_observations(url, OBSERVATIONS[name], FUZZ_EXAMPLES_SLOW)
    kind, action = act(url, good_observation(7))
    assert kind == "action" and np.isfinite(np.asarray(action["actions"])).all()
