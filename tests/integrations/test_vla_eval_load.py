"""The vla-eval model server under load, through vla-eval's own client on loopback: every
action matches its own observation's (each carries its own noise), none is lost; idle
sessions, stalled half frames, sessions that drop before their action and 200 connections
opened and dropped do not stop a well-behaved session; the 20,000-observation soak in a
server process keeps its resident memory. Latencies are the
benchmark's (``benchmarks/vla_eval_soak.py``), never asserted here."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("vla_eval")
from anyio.from_thread import start_blocking_portal  # noqa: E402
from vla_eval.model_servers.serve import serve_async  # noqa: E402

from torchrl_flowvla.integrations.loadtest import rss_bytes  # noqa: E402
from torchrl_flowvla.integrations.vla_eval import (  # noqa: E402
    FlowVLAModelServer,
    flatten_observation,
)
from torchrl_flowvla.integrations.vla_eval_load import (  # noqa: E402
    observation_pool,
    serve_vla_eval_process,
    vla_eval_misbehave,
    vla_eval_soak,
)

TASK = "put the red block on the plate"


@pytest.fixture(scope="module")
def pool(served_policy):
    cfg = served_policy.config
    observations = observation_pool(8, image_size=cfg.image_size, H=cfg.H,
                                    width=cfg.model_action_dim, task=TASK)  # fmt: skip
    server = FlowVLAModelServer(policy=served_policy, fs=1, replan=1)
    expected = [server.adapter.infer(flatten_observation(o))["actions"][0] for o in observations]
    return observations, expected


def test_concurrent_sessions_each_get_their_own_actions(served_policy, pool):
    observations, expected = pool
    assert not np.allclose(expected[0], expected[1])  # distinct observations, distinct actions
    server = FlowVLAModelServer(policy=served_policy, fs=1, replan=1)
    with start_blocking_portal() as portal:
        future, port = portal.start_task(serve_async, server, "127.0.0.1", 0)
        try:
            report = vla_eval_soak(f"ws://127.0.0.1:{port}", observations, expected, clients=4,
                                   requests=200)  # fmt: skip
        finally:
            future.cancel()
    assert report["replies"] == 200 and report["wrong_or_missing"] == 0


def test_slow_and_broken_clients_do_not_stop_a_good_session(served_policy, pool):
    observations, expected = pool
    server = FlowVLAModelServer(policy=served_policy, fs=1, replan=1)
    with start_blocking_portal() as portal:
        future, port = portal.start_task(serve_async, server, "127.0.0.1", 0)
        url = f"ws://127.0.0.1:{port}"
        try:
            report = vla_eval_misbehave(url, observations[0], expected[0], requests=40, idle=5,
                                        half=5, drops=5, churn=200)  # fmt: skip
            after = vla_eval_soak(url, observations, expected, clients=2, requests=20)
        finally:
            future.cancel()
    assert report["replies"] == 40 and report["wrong_or_missing"] == 0
    assert after["replies"] == 20 and after["wrong_or_missing"] == 0


@pytest.mark.slow
def test_soak_20000_observations_in_a_server_process(served_policy, pool, tmp_path):
    observations, expected = pool
    checkpoint = tmp_path / "policy.pt"
    served_policy.save(checkpoint)
    with serve_vla_eval_process(checkpoint) as (proc, url):
        report = vla_eval_soak(url, observations, expected, clients=8, requests=20_000,
                               pid=proc.pid)  # fmt: skip
        assert report["wrong_or_missing"] == 0 and report["replies"] == 20_000
        assert report["rss_end"] < 1.05 * report["rss_warm"], report
        chaos = vla_eval_misbehave(url, observations[0], expected[0])
        assert chaos["wrong_or_missing"] == 0 and chaos["replies"] == 200
        assert rss_bytes(proc.pid) < 1.05 * report["rss_warm"]
