"""The evaluator's Ray backend on a local Ray instance (``ray.init(num_cpus=2)``): the same
per-episode outcomes as the local evaluator, and an unreachable cluster refused at once."""

from __future__ import annotations

import socket

import pytest
from test_closed_loop import quick_config, tiny_policy

from torchrl_flowvla.evaluation.closed_loop import Evaluator
from torchrl_flowvla.evaluation.ray_backend import check_ray_address

ray = pytest.importorskip("ray")


@pytest.fixture(scope="module")
def local_ray():
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield
    ray.shutdown()


def test_ray_workers_run_the_same_episodes_as_the_local_evaluator(local_ray, tmp_path):
    policy = tiny_policy()
    config = quick_config(fs=[1], init_states=3)
    local = Evaluator(policy, config, tmp_path / "local", backend="batched").run()
    distributed = Evaluator(
        policy, quick_config(fs=[1], init_states=3, workers=2), tmp_path / "ray", backend="ray"
    ).run()
    key = lambda r: (r["fs"], r["suite"], r["task"], r["init_index"], r["steps"], r["success"])  # noqa: E731
    assert [key(r) for r in distributed] == [key(r) for r in local]
    for a, b in zip(distributed, local, strict=True):
        assert a["final_state"] == pytest.approx(b["final_state"], abs=1e-3)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_an_unreachable_ray_address_fails_fast_naming_it(tmp_path):
    address = f"127.0.0.1:{_free_port()}"
    with pytest.raises(ConnectionError, match=f"cannot reach the Ray cluster at '{address}'"):
        Evaluator(tiny_policy(), quick_config(), tmp_path, backend="ray", ray_address=address)
    with pytest.raises(ValueError, match="ray_address must be HOST:PORT"):
        check_ray_address("nonsense")
    with pytest.raises(ValueError, match="needs backend='ray'"):
        Evaluator(tiny_policy(), quick_config(), tmp_path, ray_address="127.0.0.1:1")
