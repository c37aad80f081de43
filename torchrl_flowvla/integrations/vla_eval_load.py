"""Load on the vla-eval model server, from vla-eval's own client on this machine's loopback
(the vla-eval rows of ``docs/reliability.md``).

- :func:`serve_vla_eval_process`: ``python -m torchrl_flowvla.integrations.vla_eval`` in
  its own process on a free loopback port (so its memory is its own).
- :func:`vla_eval_soak`: ``clients`` concurrent vla-eval sessions, ``requests`` observations
  in all, each one of a pool of distinct observations (its own ``noise``), every action
  checked against its own observation's (``replan=1``: each observation is one query), so
  a lost or misrouted reply is counted. Latency percentiles, replies per second and the
  server's resident memory after ``warmup`` of the requests and at the end.

Used by ``tests/integrations/test_vla_eval_load.py`` and ``benchmarks/vla_eval_soak.py``.
"""

from __future__ import annotations

import contextlib
import subprocess
import sys
import time
from collections.abc import Iterator, Sequence
from pathlib import Path

import numpy as np

from torchrl_flowvla.integrations.loadtest import HOST, load_report, rss_bytes, server_process

__all__ = ["observation_pool", "serve_vla_eval_process", "vla_eval_soak"]


def observation_pool(size: int, *, image_size: int, H: int, width: int, task: str) -> list[dict]:
    """``size`` distinct vla-eval LIBERO observations, each with its own ``noise`` (x0)."""
    pool = []
    for k in range(size):
        rng = np.random.default_rng(k)
        pool.append(
            {
                "images": {
                    "agentview": rng.integers(0, 256, (image_size, image_size, 3), np.uint8),
                    "wrist": rng.integers(0, 256, (image_size, image_size, 3), np.uint8),
                },
                "task_description": task,
                "states": rng.standard_normal(8),
                "noise": rng.standard_normal((H, width)).astype(np.float32),
            }
        )
    return pool


@contextlib.contextmanager
def serve_vla_eval_process(
    checkpoint: str | Path, *, fs: int = 1, timeout: float = 60.0
) -> Iterator[tuple[subprocess.Popen, str]]:
    """The vla-eval model server of ``checkpoint`` (``replan=1``) in its own process;
    yields ``(process, url)`` once it accepts connections, and stops it on exit."""
    with server_process(
        lambda port: [sys.executable, "-m", "torchrl_flowvla.integrations.vla_eval",
                      f"--args.checkpoint={checkpoint}", f"--args.fs={fs}", "--args.replan=1",
                      f"--host={HOST}", f"--port={port}"],
        timeout=timeout,
    ) as (proc, port):  # fmt: skip
        yield proc, f"ws://{HOST}:{port}"


def vla_eval_soak(
    url: str,
    pool: Sequence[dict],
    expected: Sequence[np.ndarray],
    *,
    clients: int = 8,
    requests: int = 20_000,
    timeout: float = 30.0,
    pid: int | None = None,
    warmup: float = 0.1,
) -> dict:
    """``requests`` observations over ``clients`` concurrent vla-eval sessions (one
    connection and episode each); each action is checked against ``expected[k]`` for its
    observation ``pool[k]`` (``atol`` 1e-5)."""
    import anyio
    from vla_eval.connection import Connection

    if clients < 1 or requests < clients:
        raise ValueError(f"need clients >= 1 and requests >= clients, got {clients}, {requests}")
    per = [requests // clients + (i < requests % clients) for i in range(clients)]
    lat: list[list[float]] = [[] for _ in range(clients)]
    bad = [0] * clients
    done, marks = [0], {}
    warm_at = max(1, int(warmup * requests))

    async def session(i: int) -> None:
        rng = np.random.default_rng(1000 + i)
        async with Connection(url, max_retries=2, timeout=timeout) as conn:
            await conn.start_episode({})
            for _ in range(per[i]):
                k = int(rng.integers(len(pool)))
                start = time.perf_counter()
                try:
                    action = np.asarray((await conn.act(pool[k]))["actions"])
                    ok = action.shape == expected[k].shape and np.allclose(
                        action, expected[k], atol=1e-5
                    )
                except RuntimeError:  # an ERROR reply to a good observation
                    ok = False
                lat[i].append(time.perf_counter() - start)
                bad[i] += not ok
                done[0] += 1
                if done[0] == warm_at and pid is not None:
                    marks["rss_warm"] = rss_bytes(pid)

    async def run() -> None:
        async with anyio.create_task_group() as tg:
            for i in range(clients):
                tg.start_soon(session, i)

    rss_start = rss_bytes(pid) if pid is not None else None
    t0 = time.perf_counter()
    anyio.run(run)
    wall = time.perf_counter() - t0
    return load_report(clients, requests, lat, bad, wall, rss_start, marks.get("rss_warm"), pid)
