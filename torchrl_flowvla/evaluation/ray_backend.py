"""The evaluator's Ray backend: TorchRL's ``RayCollector`` runs the env workers (and a policy
copy each) as Ray actors, on this machine or a cluster.

Jobs are claimed exactly as in the local collector backend, one per episode at each reset,
from the same :class:`~torchrl_flowvla.envs.jobs.EpisodeQueue`; here the queue lives inside
one Ray actor (:class:`RayEpisodeQueue`), so workers on other nodes claim from it without a
shared filesystem. Each episode's init state and noise depend on its job only, so the
per-episode outcomes equal those of the local backends.

Pointing it at a cluster: start one (``ray start --head`` on the head node, ``ray start
--address=HEAD:6379`` on the others) and pass ``ray_address="HEAD:6379"`` (or
``"ray://HEAD:10001"`` for Ray Client). Every node needs this package and its env
importable. ``ray_address=None`` starts a local instance with ``workers`` CPUs.
"""

from __future__ import annotations

import socket
from collections.abc import Sequence
from urllib.parse import urlparse

__all__ = ["RayEpisodeQueue", "connect_ray", "check_ray_address"]


def check_ray_address(address: str, timeout: float = 5.0) -> None:
    """Fails fast, naming ``address``, when nothing listens there (``ray.init`` would retry
    for minutes). ``"auto"`` and ``"local"`` are Ray's own and are not probed."""
    if address in ("auto", "local"):
        return
    parsed = urlparse(address if "://" in address else f"ray://{address}")
    if parsed.hostname is None or parsed.port is None:
        raise ValueError(f"ray_address must be HOST:PORT or ray://HOST:PORT, got {address!r}")
    try:
        with socket.create_connection((parsed.hostname, parsed.port), timeout=timeout):
            pass
    except OSError as err:
        raise ConnectionError(
            f"cannot reach the Ray cluster at {address!r} ({err}); start it with "
            "`ray start --head` or pass ray_address=None for a local instance"
        ) from err


def connect_ray(address: str | None, num_cpus: int) -> None:
    """Joins the cluster at ``address`` (checked first), or starts a local instance with
    ``num_cpus`` CPUs; reuses a connection already made."""
    import ray

    if ray.is_initialized():
        return
    if address is None:
        ray.init(num_cpus=num_cpus, include_dashboard=False, log_to_driver=False)
    else:
        check_ray_address(address)
        ray.init(address=address, log_to_driver=False)


class RayEpisodeQueue:
    """An :class:`EpisodeQueue` held by one Ray actor; this handle pickles into workers.

    Args:
        root: the queue's directory, on the node that runs the actor.
        jobs: the jobs to load.
    """

    def __init__(self, root: str, jobs: Sequence) -> None:
        import ray

        from torchrl_flowvla.envs.jobs import EpisodeQueue

        self.root = str(root)
        self._actor = ray.remote(num_cpus=0)(EpisodeQueue).remote(self.root, list(jobs))
        ray.get(self._actor.__len__.remote())  # raises here if the jobs are bad

    def _call(self, name: str, *args):
        import ray

        return ray.get(getattr(self._actor, name).remote(*args))

    def load(self, jobs: Sequence) -> None:
        self._call("load", list(jobs))

    def claim(self):
        return self._call("claim")

    def claimed(self) -> int:
        return self._call("claimed")

    def peek(self):
        return self._call("peek")

    def __len__(self) -> int:
        return self._call("__len__")

    def close(self) -> None:
        import ray

        ray.kill(self._actor)
