"""The OpenPI-protocol server under load and beside slow and broken clients, on loopback:
every reply matches its own request (each carries its own noise), none is lost; idle
connections, stalled half frames, clients that drop mid-reply and 200 connections opened
and dropped do not stop a well-behaved client's replies; the server serves afterwards.
Latency ratios are the benchmark's (``benchmarks/serve_soak.py``), never asserted here."""

from __future__ import annotations

import numpy as np
import pytest

from torchrl_flowvla.integrations.loadtest import (
    misbehave,
    request_pool,
    rss_bytes,
    serve_process,
    soak,
)
from torchrl_flowvla.integrations.openpi import PolicyAdapter, serve_in_thread

pytest.importorskip("websockets")
PROMPT = "put the red block on the plate"


@pytest.fixture(scope="module")
def pool(served_policy):
    cfg = served_policy.config
    requests = request_pool(8, image_size=cfg.image_size, H=cfg.H, width=cfg.model_action_dim,
                            prompt=PROMPT)  # fmt: skip
    adapter = PolicyAdapter(served_policy, fs=1)
    return requests, [adapter.infer(obs)["actions"] for obs in requests]


def test_concurrent_clients_each_get_their_own_replies(served_policy, pool):
    requests, expected = pool
    assert not np.allclose(expected[0], expected[1])  # distinct requests, distinct replies
    with serve_in_thread(PolicyAdapter(served_policy, fs=1)) as server:
        report = soak(server.port, requests, expected, clients=4, requests=200)
    assert report["replies"] == 200 and report["wrong_or_missing"] == 0


def test_slow_and_broken_clients_do_not_stop_a_good_one(served_policy, pool):
    requests, expected = pool
    with serve_in_thread(PolicyAdapter(served_policy, fs=1)) as server:
        report = misbehave(server.port, requests[0], expected[0], requests=40, idle=5, half=5,
                           drops=5, churn=200)  # fmt: skip
        assert report["wrong_or_missing"] == 0
        after = soak(server.port, requests, expected, clients=2, requests=20)
    assert after["wrong_or_missing"] == 0


@pytest.mark.slow
def test_soak_20000_requests_in_a_server_process(served_policy, pool, tmp_path):
    """8 clients, 20,000 requests against ``python -m torchrl_flowvla.serve``: no reply
    lost or misrouted, and resident memory grows under 5% after the first 10%."""
    requests, expected = pool
    checkpoint = tmp_path / "policy.pt"
    served_policy.save(checkpoint)
    with serve_process(checkpoint) as (proc, port):
        report = soak(port, requests, expected, clients=8, requests=20_000, pid=proc.pid)
        assert report["wrong_or_missing"] == 0 and report["replies"] == 20_000
        assert report["rss_end"] < 1.05 * report["rss_warm"], report
        chaos = misbehave(port, requests[0], expected[0])
        assert chaos["wrong_or_missing"] == 0
        assert rss_bytes(proc.pid) < 1.05 * report["rss_warm"]
