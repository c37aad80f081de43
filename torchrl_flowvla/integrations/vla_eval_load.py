"""Load on the vla-eval model server, from vla-eval's own client on this machine's loopback
(the vla-eval rows of ``docs/reliability.md``).

- :func:`serve_vla_eval_process`: ``python -m torchrl_flowvla.integrations.vla_eval`` in
  its own process on a free loopback port (so its memory is its own).
- :func:`vla_eval_soak`: ``clients`` concurrent vla-eval sessions, ``requests`` observations
  in all, each one of a pool of distinct observations (its own ``noise``), every action
  checked against its own observation's (``replan=1``: each observation is one query), so
  a lost or misrouted reply is counted. Latency percentiles, replies per second and the
  server's resident memory after ``warmup`` of the requests and at the end.
- :func:`vla_eval_misbehave`: one well-behaved vla-eval session beside the slow and broken
  clients of :func:`~torchrl_flowvla.integrations.loadtest.chaos`, speaking vla-eval's
  handshake (HELLO, then EPISODE_START): idle sessions, stalled half frames, sessions that
  drop the socket before their action, connections opened and dropped.

Used by ``tests/integrations/test_vla_eval_load.py`` and ``benchmarks/vla_eval_soak.py``.
"""

from __future__ import annotations

import contextlib
import subprocess
import sys
import time
from collections.abc import Iterator, Sequence
from pathlib import Path
from urllib.parse import urlsplit

import numpy as np

from torchrl_flowvla.integrations.loadtest import (
    HOST,
    chaos,
    load_report,
    per_client,
    rss_bytes,
    server_process,
)

__all__ = [
    "observation_pool",
    "serve_vla_eval_process",
    "vla_eval_client",
    "vla_eval_misbehave",
    "vla_eval_soak",
]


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
    raw: bool = False,
) -> dict:
    """``requests`` observations over ``clients`` concurrent vla-eval sessions (one
    connection and episode each); each action is checked against ``expected[k]`` for its
    observation ``pool[k]`` (``atol`` 1e-5). With ``raw``, the report keeps every latency
    (``latencies_ms``), for percentiles pooled over several runs."""
    import anyio
    from vla_eval.connection import Connection

    per = per_client(requests, clients)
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
    report = load_report(clients, requests, lat, bad, wall, rss_start, marks.get("rss_warm"), pid)
    if raw:
        report["latencies_ms"] = [1000 * x for xs in lat for x in xs]
    return report


def vla_eval_client(port: int, timeout: float):
    """A sync websocket to the vla-eval server on ``port``, past vla-eval's handshake: HELLO
    sent and answered, then EPISODE_START (which has no reply). The next message it sends
    may be an OBSERVATION with ``seq`` 2."""
    from vla_eval.protocol.messages import (
        Message,
        MessageType,
        make_hello_payload,
        pack_message,
        unpack_message,
    )
    from websockets.sync.client import connect

    ws = connect(f"ws://{HOST}:{port}", max_size=None, open_timeout=timeout).__enter__()
    ws.send(pack_message(Message(type=MessageType.HELLO, payload=make_hello_payload(), seq=0)))
    reply = unpack_message(ws.recv(timeout=timeout))
    if reply.type != MessageType.HELLO:
        ws.close()
        raise RuntimeError(f"expected the server's HELLO, got {reply.type}")
    ws.send(pack_message(Message(type=MessageType.EPISODE_START, payload={}, seq=1)))
    return ws


def vla_eval_misbehave(
    url: str,
    good: dict,
    expected: np.ndarray,
    *,
    requests: int = 200,
    timeout: float = 30.0,
    raw: bool = False,
    **clients: int,
) -> dict:
    """One well-behaved vla-eval session's ``requests`` observations (``good``, whose action
    is ``expected``) beside :func:`~torchrl_flowvla.integrations.loadtest.chaos`'s clients
    in vla-eval's protocol (``clients``: its ``idle`` sessions, ``half`` stalled half
    frames, ``drops`` sessions that send ``good`` and drop the socket before its action,
    ``churn`` connections opened and dropped). Returns :func:`vla_eval_soak`'s report of
    the one session (``raw``: with every latency): its latencies' percentiles and how many actions were wrong or
    missing."""
    from vla_eval.protocol.messages import Message, MessageType, pack_message

    port = urlsplit(url).port
    frame = pack_message(Message(type=MessageType.OBSERVATION, payload=good, seq=2))
    with chaos(port, frame, connect=vla_eval_client, timeout=timeout, **clients):
        return vla_eval_soak(url, [good], [expected], clients=1, requests=requests,
                             timeout=timeout, raw=raw)  # fmt: skip
