"""The OpenPI-protocol policy server, queried with the real ``openpi-client`` over localhost:
replies equal the in-process policy for the same noise, bad requests get an error reply and
the server keeps serving."""

from __future__ import annotations

import http.client

import numpy as np
import pytest
import torch
from tensordict import NonTensorData, TensorDict

from torchrl_flowvla.components.keys import NOISE
from torchrl_flowvla.envs import suite_tasks
from torchrl_flowvla.integrations.openpi import (
    PolicyAdapter,
    RequestError,
    packb,
    serve_in_thread,
    unpackb,
)

openpi_client = pytest.importorskip("openpi_client.websocket_client_policy")
websockets_sync = pytest.importorskip("websockets.sync.client")

INSTRUCTIONS = [s.instruction for s in suite_tasks("goal")]
S, H, D = 32, 6, 8


@pytest.fixture(scope="module")
def policy(served_policy):
    return served_policy


def request(seed=0, **extra):
    rng = np.random.default_rng(seed)
    return {
        "observation/image": rng.integers(0, 256, (S, S, 3), dtype=np.uint8),
        "observation/wrist_image": rng.integers(0, 256, (S, S, 3), dtype=np.uint8),
        "observation/state": rng.standard_normal(8).astype(np.float32),
        "prompt": INSTRUCTIONS[seed % len(INSTRUCTIONS)],
        "noise": rng.standard_normal((H, D)).astype(np.float32),
        **extra,
    }


def in_process(policy, obs, fs):
    td = TensorDict(
        {
            "observation": {
                "image": torch.from_numpy(obs["observation/image"]).permute(2, 0, 1),
                "wrist_image": torch.from_numpy(obs["observation/wrist_image"]).permute(2, 0, 1),
                "state": torch.from_numpy(obs["observation/state"]),
            },
            "language_instruction": NonTensorData(obs["prompt"]),
        },
        [],
    )
    td.set(NOISE, torch.from_numpy(obs["noise"]))
    return policy(td, fs=fs).get(("vla_action", "chunk")).numpy()


@pytest.fixture(scope="module")
def server(policy):
    with serve_in_thread(PolicyAdapter(policy, fs=1)) as srv:
        yield srv


def test_replies_equal_the_in_process_policy_for_the_same_noise(policy, server):
    client = openpi_client.WebsocketClientPolicy("127.0.0.1", server.port)
    meta = client.get_server_metadata()
    assert (meta["H"], meta["action_dim"], meta["fs"]) == (H, 4, 1)
    for seed in range(3):
        for fs in (None, 1, 10):
            obs = request(seed) if fs is None else request(seed, fs=fs)
            reply = client.infer(obs)
            assert reply["actions"].shape == (H, 4) and reply["actions"].dtype == np.float32
            np.testing.assert_allclose(
                reply["actions"], in_process(policy, obs, fs or 1), rtol=0, atol=1e-6
            )
            assert reply["server_timing"]["infer_ms"] > 0
    assert "prev_total_ms" in reply["server_timing"]  # from the second reply on
    one = client.infer(request(5, fs=1))["actions"]
    ten = client.infer(request(5, fs=10))["actions"]
    assert not np.allclose(one, ten)  # fs reaches the sampler


def test_channel_first_images_are_accepted(policy, server):
    client = openpi_client.WebsocketClientPolicy("127.0.0.1", server.port)
    obs = request(1)
    chw = {**obs, "observation/image": obs["observation/image"].transpose(2, 0, 1).copy()}
    np.testing.assert_array_equal(client.infer(chw)["actions"], client.infer(obs)["actions"])


def test_healthz(server):
    conn = http.client.HTTPConnection("127.0.0.1", server.port, timeout=10)
    conn.request("GET", "/healthz")
    response = conn.getresponse()
    assert (response.status, response.read()) == (200, b"OK\n")


@pytest.mark.parametrize(
    "change, needle",
    [
        ({"observation/image": None}, "lacks 'observation/image'"),
        ({"observation/image": np.zeros((64, 64, 3), np.uint8)}, r"has shape \(64, 64, 3\)"),
        ({"observation/image": np.zeros((S, S, 3), np.float32)}, "images are uint8"),
        ({"observation/state": np.zeros(5, np.float32)}, "state_dim=8"),
        ({"fs": 0}, r"'fs' must be an integer in \[1, 100\], got 0"),
        ({"fs": 10**9}, r"'fs' must be an integer in \[1, 100\], got 1000000000"),  # no hang
        ({"fs": 2.5}, "'fs' must be an integer"),
        ({"noise": np.zeros((2, 2), np.float32)}, "x0 is"),
        ({"observation/state": np.full(8, np.nan, np.float32)}, "holds a NaN or an infinity"),
        ({"noise": np.full((H, D), np.inf, np.float32)}, "'noise' holds a NaN or an infinity"),
        ({"observation/state": ["a"] * 8}, "'observation/state' must be numeric"),
    ],
)
def test_bad_requests_get_an_error_reply_and_the_server_stays_up(server, change, needle):
    obs = {k: v for k, v in {**request(0), **change}.items() if v is not None}
    client = openpi_client.WebsocketClientPolicy("127.0.0.1", server.port)
    with pytest.raises(RuntimeError, match=needle):
        client.infer(obs)
    fresh = openpi_client.WebsocketClientPolicy("127.0.0.1", server.port)
    assert fresh.infer(request(0))["actions"].shape == (H, 4)


@pytest.mark.parametrize("payload", [b"\xc1garbage", "a text frame", packb([1, 2, 3])])
def test_garbage_frames_get_an_error_reply_and_a_clean_close(server, payload):
    with websockets_sync.connect(f"ws://127.0.0.1:{server.port}", max_size=None) as ws:
        assert unpackb(ws.recv())["protocol"] == "openpi-websocket"
        ws.send(payload)
        reply = ws.recv()
        assert isinstance(reply, str) and "RequestError" in reply
        with pytest.raises(Exception) as closed:
            ws.recv()
        assert closed.value.rcvd.code == 1011
    fresh = openpi_client.WebsocketClientPolicy("127.0.0.1", server.port)
    assert fresh.infer(request(2))["actions"].shape == (H, 4)


def test_adapter_refuses_a_key_map_that_misses_a_policy_input(policy):
    with pytest.raises(ValueError, match="maps nothing to"):
        PolicyAdapter(policy, key_map={"observation/image": ("observation", "image")})
    with pytest.raises(RequestError, match="a dict of observations"):
        PolicyAdapter(policy).observation([1, 2])


def test_cli_refuses_bad_options(tmp_path):
    from torchrl_flowvla.serve import parse

    with pytest.raises(SystemExit, match="checkpoint=PATH is required"):
        parse([])
    with pytest.raises(SystemExit, match="does not exist"):
        parse([f"checkpoint={tmp_path / 'nope.pt'}"])
    (tmp_path / "p.pt").write_bytes(b"")
    with pytest.raises(SystemExit, match="port must be"):
        parse([f"checkpoint={tmp_path / 'p.pt'}", "port=70000"])
    with pytest.raises(SystemExit, match="unknown option"):
        parse([f"checkpoint={tmp_path / 'p.pt'}", "bogus=1"])


def test_noise_scale_is_a_server_option(policy):
    """The adapter decodes every request from ``noise_scale * x0``: at 0 two requests that
    differ only in their noise get one chunk; its metadata says the scale."""
    adapter = PolicyAdapter(policy, fs=10, noise_scale=0.0)
    assert adapter.metadata["noise_scale"] == 0.0
    a = adapter.infer(request(seed=2))["actions"]
    other = request(seed=2)
    other["noise"] = other["noise"] + 1.0
    np.testing.assert_array_equal(a, adapter.infer(other)["actions"])
    half = PolicyAdapter(policy, fs=10, noise_scale=0.5).infer(request(seed=2))["actions"]
    scaled = request(seed=2)
    scaled["noise"] = 0.5 * scaled["noise"]
    np.testing.assert_allclose(half, in_process(policy, scaled, 10), rtol=0, atol=1e-6)
    with pytest.raises(ValueError, match="noise_scale must be a finite number >= 0"):
        PolicyAdapter(policy, noise_scale=-0.5)
