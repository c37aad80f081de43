"""Load on an OpenPI-protocol policy server, from clients on this machine's loopback only.

- :func:`soak`: ``clients`` concurrent well-behaved clients, ``requests`` in all, each
  request one of a pool of distinct observations (its own ``noise``), so a reply can be
  matched to its own request: a lost, duplicated or misrouted reply is counted, not
  missed. Latency percentiles, replies per second, and the server's resident memory when
  the server runs in another process (``pid``).
- :func:`chaos`: slow and broken clients in threads for a ``with`` block: idle
  connections, half frames that stall, clients that drop mid-reply, connections opened and
  dropped; any protocol's, given its handshake. :func:`misbehave` runs a well-behaved OpenPI
  client beside them and returns its latencies, for the caller to compare with its quiet
  ones.

Every request loop is bounded in count and time, and every socket is to ``127.0.0.1``.
Used by ``tests/integrations/test_server_load.py`` and ``benchmarks/serve_soak.py``.
"""

from __future__ import annotations

import contextlib
import socket
import struct
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path

import numpy as np

from torchrl_flowvla.integrations.openpi import packb, unpackb

__all__ = [
    "HOST",
    "report_lines",
    "server_process",
    "load_report",
    "served_checkpoint",
    "chaos",
    "chaos_line",
    "chaos_report",
    "misbehave",
    "per_client",
    "percentiles",
    "request_pool",
    "rss_bytes",
    "serve_process",
    "soak",
]

HOST = "127.0.0.1"  # the only address these clients connect to


def request_pool(size: int, *, image_size: int, H: int, width: int, prompt: str) -> list[dict]:
    """``size`` distinct OpenPI LIBERO requests, each with its own ``noise`` (x0)."""
    pool = []
    for k in range(size):
        rng = np.random.default_rng(k)
        pool.append(
            {
                "observation/image": rng.integers(0, 256, (image_size, image_size, 3), np.uint8),
                "observation/wrist_image": rng.integers(
                    0, 256, (image_size, image_size, 3), np.uint8
                ),
                "observation/state": rng.standard_normal(8).astype(np.float32),
                "prompt": prompt,
                "noise": rng.standard_normal((H, width)).astype(np.float32),
            }
        )
    return pool


@contextlib.contextmanager
def server_process(
    argv: Callable[[int], list[str]], *, timeout: float = 60.0
) -> Iterator[tuple[subprocess.Popen, int]]:
    """The command ``argv(port)`` on a free loopback port, in its own process (so its
    memory is its own): yields ``(process, port)`` once it accepts connections, and stops
    it on exit."""
    with socket.socket() as s:
        s.bind((HOST, 0))
        port = s.getsockname()[1]
    proc = subprocess.Popen(argv(port), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + timeout
        while True:
            with socket.socket() as s:
                if s.connect_ex((HOST, port)) == 0:
                    break
            if proc.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError(f"the server process did not listen on {HOST}:{port}")
            time.sleep(0.1)
        yield proc, port
    finally:
        proc.terminate()
        proc.wait(30)


@contextlib.contextmanager
def serve_process(
    checkpoint: str | Path, *, threads: int = 1, fs: int = 1, timeout: float = 60.0
) -> Iterator[tuple[subprocess.Popen, int]]:
    """``python -m torchrl_flowvla.serve`` of ``checkpoint`` (:func:`server_process`)."""
    with server_process(
        lambda port: [sys.executable, "-m", "torchrl_flowvla.serve", f"checkpoint={checkpoint}",
                      f"host={HOST}", f"port={port}", f"fs={fs}", f"threads={threads}"],
        timeout=timeout,
    ) as served:  # fmt: skip
        yield served


def report_lines(quiet: dict, load: dict) -> list[str]:
    """A soak's printed summary: the quiet client, the load, the server's memory."""
    mb = 1 / 2**20
    growth = load["rss_end"] / load["rss_warm"] - 1
    return [
        f"quiet (1 client, {quiet['requests']} requests): p50 {quiet['p50_ms']:.2f} ms, "
        f"p99 {quiet['p99_ms']:.2f} ms, max {quiet['max_ms']:.2f} ms",
        f"soak ({load['clients']} clients, {load['requests']} requests): "
        f"{load['replies']} replies, {load['wrong_or_missing']} wrong or missing, "
        f"{load['replies_per_s']:.0f} replies/s, p50 {load['p50_ms']:.2f} ms, "
        f"p99 {load['p99_ms']:.2f} ms, max {load['max_ms']:.2f} ms",
        f"server RSS: start {load['rss_start'] * mb:.1f} MB, after 10% "
        f"{load['rss_warm'] * mb:.1f} MB, end {load['rss_end'] * mb:.1f} MB "
        f"({100 * growth:+.2f}% after warm-up)",
    ]


def per_client(requests: int, clients: int) -> list[int]:
    """``requests`` split over ``clients`` (the first ones take the remainder); refused unless
    every client gets at least one."""
    if clients < 1 or requests < clients:
        raise ValueError(f"need clients >= 1 and requests >= clients, got {clients}, {requests}")
    return [requests // clients + (i < requests % clients) for i in range(clients)]


def chaos_report(quiet: dict, load: dict, chaos: dict, rss_after: int | None, again: dict) -> dict:
    """A soak benchmark's report: the quiet, soak and chaos runs, the server's memory after
    the chaos, whether it still served (``again``: a 50-request run after), and the ratios."""
    return {
        "quiet": quiet, "soak": load, "chaos": chaos, "after_chaos_rss": rss_after,
        "serves_after": again["wrong_or_missing"] == 0 and again["replies"] == again["requests"],
        "chaos_p99_over_quiet_p99": chaos["p99_ms"] / quiet["p99_ms"],
        "rss_growth_after_warmup": load["rss_end"] / load["rss_warm"] - 1,
    }  # fmt: skip


def chaos_line(report: dict, who: str, rounds: int | None = None) -> str:
    """The printed line of :func:`chaos_report`'s chaos run (``who``: the good client;
    ``rounds``: how many chaos rounds alternated with quiet ones)."""
    chaos, mb = report["chaos"], 1 / 2**20
    how = f"; {rounds} rounds alternating with quiet ones" if rounds else ""
    return (
        f"chaos ({who} beside idle, half-frame, mid-reply drops, 200 churned{how}): "
        f"p99 {chaos['p99_ms']:.2f} ms = {report['chaos_p99_over_quiet_p99']:.2f}x quiet, "
        f"{chaos['wrong_or_missing']} wrong or missing; RSS after "
        f"{report['after_chaos_rss'] * mb:.1f} MB; serves after: {report['serves_after']}"
    )


def rss_bytes(pid: int) -> int | None:
    """Resident memory of process ``pid`` (Linux ``/proc``), or None where unreadable."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) * 1024
    except OSError:
        return None
    return None


def percentiles(latencies: Sequence[float]) -> dict:
    """p50, p99 and max in milliseconds."""
    ms = np.asarray(latencies) * 1000
    if ms.size == 0:
        return {"p50_ms": None, "p99_ms": None, "max_ms": None}
    return {
        "p50_ms": float(np.percentile(ms, 50)),
        "p99_ms": float(np.percentile(ms, 99)),
        "max_ms": float(ms.max()),
    }


def _client(port: int, timeout: float):
    from websockets.sync.client import connect

    # entered as a context manager is (websockets >= 15 warns otherwise); closed by callers
    ws = connect(f"ws://{HOST}:{port}", max_size=None, open_timeout=timeout).__enter__()
    unpackb(ws.recv(timeout=timeout))  # the metadata
    return ws


def soak(
    port: int,
    pool: Sequence[dict],
    expected: Sequence[np.ndarray],
    *,
    clients: int = 8,
    requests: int = 20_000,
    timeout: float = 30.0,
    pid: int | None = None,
    warmup: float = 0.1,
    progress: Callable[[int], None] | None = None,
) -> dict:
    """``requests`` requests over ``clients`` concurrent connections; each reply is checked
    against ``expected[k]`` for its request ``pool[k]`` (``atol`` 1e-5). Returns counts,
    latency percentiles, replies per second and, with ``pid``, the server's resident memory
    after ``warmup`` of the requests and at the end."""
    per = per_client(requests, clients)
    frames = [packb(obs) for obs in pool]
    lat: list[list[float]] = [[] for _ in range(clients)]
    bad = [0] * clients  # wrong or missing replies
    errors: list[BaseException] = []
    done = [0]
    lock = threading.Lock()
    marks: dict[str, int | None] = {}
    warm_at = max(1, int(warmup * requests))

    def run(i: int) -> None:
        rng = np.random.default_rng(1000 + i)
        try:
            ws = _client(port, timeout)
            try:
                for _ in range(per[i]):
                    k = int(rng.integers(len(frames)))
                    start = time.perf_counter()
                    ws.send(frames[k])
                    reply = ws.recv(timeout=timeout)
                    lat[i].append(time.perf_counter() - start)
                    ok = isinstance(reply, bytes)
                    if ok:
                        actions = np.asarray(unpackb(reply).get("actions"))
                        ok = actions.shape == expected[k].shape and np.allclose(
                            actions, expected[k], atol=1e-5
                        )
                    bad[i] += not ok
                    with lock:
                        done[0] += 1
                        if done[0] == warm_at and pid is not None:
                            marks["rss_warm"] = rss_bytes(pid)
                        if progress is not None:
                            progress(done[0])
            finally:
                ws.close()
        except BaseException as err:  # noqa: BLE001 - reported to the caller
            errors.append(err)

    rss_start = rss_bytes(pid) if pid is not None else None
    t0 = time.perf_counter()
    threads = [threading.Thread(target=run, args=(i,), daemon=True) for i in range(clients)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout * max(per) + 60)
    wall = time.perf_counter() - t0
    if errors:
        raise errors[0]
    return load_report(clients, requests, lat, bad, wall, rss_start, marks.get("rss_warm"), pid)


def load_report(
    clients: int,
    requests: int,
    lat: Sequence[Sequence[float]],
    bad: Sequence[int],
    wall: float,
    rss_start: int | None,
    rss_warm: int | None,
    pid: int | None,
) -> dict:
    """A load run's counts (a missing reply counts as wrong), latency percentiles, replies
    per second and the server's resident memory (its end read now)."""
    flat = [x for xs in lat for x in xs]
    return {
        "clients": clients,
        "requests": requests,
        "replies": len(flat),
        "wrong_or_missing": sum(bad) + (requests - len(flat)),
        "replies_per_s": len(flat) / wall,
        "wall_s": wall,
        **percentiles(flat),
        "rss_start": rss_start,
        "rss_warm": rss_warm,
        "rss_end": rss_bytes(pid) if pid is not None else None,
    }


def served_checkpoint(checkpoint: str | Path | None, tmp: Path, prompts: Sequence[str]):
    """``(policy, checkpoint path)``: ``checkpoint`` loaded, or (None) the served-policy
    tests' small untrained policy (32x32 cameras, H=6) saved under ``tmp``."""
    import torch

    from torchrl_flowvla.components.encoders import WordTokenizer
    from torchrl_flowvla.policies import FlowVLAConfig, FlowVLAPolicy
    from torchrl_flowvla.policies.checkpoint import load_policy

    if checkpoint:
        return load_policy(checkpoint), Path(checkpoint)
    torch.manual_seed(0)
    policy = FlowVLAPolicy(FlowVLAConfig(
        d_model=32, depth=2, heads=2, mlp_dim=64, encoder_width=8, image_size=32, H=6,
        model_action_dim=8, vocab=WordTokenizer.build_vocab(list(prompts))))  # fmt: skip
    policy.save(Path(tmp) / "policy.pt")
    return policy, Path(tmp) / "policy.pt"


# -- slow and broken clients --------------------------------------------------------------
Connect = Callable[[int, float], object]  # (port, timeout) -> an open sync websocket


def _idle(connect: Connect, port: int, stop: threading.Event, timeout: float) -> None:
    ws = connect(port, timeout)
    stop.wait(timeout)
    ws.close()


def _half_frame(connect: Connect, port: int, stop: threading.Event, timeout: float) -> None:
    """A binary frame whose header declares 4096 bytes; 1000 are sent, then nothing."""
    ws = connect(port, timeout)
    mask = b"\x11\x22\x33\x44"
    ws.socket.sendall(b"\x82\xfe" + struct.pack(">H", 4096) + mask + b"\0" * 1000)
    stop.wait(timeout)
    ws.socket.close()


def _drop_mid_reply(connect: Connect, port: int, frame: bytes, timeout: float) -> None:
    """Sends a good request, then closes the TCP socket before reading the reply."""
    ws = connect(port, timeout)
    ws.send(frame)
    ws.socket.shutdown(socket.SHUT_RDWR)
    ws.socket.close()


def _open_and_drop(port: int) -> None:
    with socket.create_connection((HOST, port), timeout=5):
        pass  # no handshake at all


@contextlib.contextmanager
def chaos(
    port: int,
    frame: bytes,
    *,
    connect: Connect = _client,
    idle: int = 20,
    half: int = 20,
    drops: int = 20,
    churn: int = 200,
    timeout: float = 30.0,
) -> Iterator[None]:
    """Slow and broken clients in threads for the ``with`` block: ``idle`` idle connections,
    ``half`` stalled half frames, ``drops`` clients that send the good request ``frame``
    and drop the socket before its reply, ``churn`` connections opened and dropped before
    any handshake. ``connect(port, timeout)`` opens a connection past the protocol's
    handshake (the OpenPI metadata by default). The stalled clients are connected before
    the block starts; on exit they are released and every thread is joined."""
    stop = threading.Event()
    threads = [threading.Thread(target=_idle, args=(connect, port, stop, timeout), daemon=True)
               for _ in range(idle)]  # fmt: skip
    threads += [threading.Thread(target=_half_frame, args=(connect, port, stop, timeout),
                                 daemon=True) for _ in range(half)]  # fmt: skip

    def churner() -> None:
        for k in range(max(churn, drops)):
            if k < drops:
                _drop_mid_reply(connect, port, frame, timeout)
            if k < churn:
                _open_and_drop(port)

    threads.append(threading.Thread(target=churner, daemon=True))
    for t in threads:
        t.start()
    time.sleep(0.2)  # the stalled clients are connected before the timing starts
    try:
        yield
    finally:
        stop.set()
        for t in threads:
            t.join(timeout + 10)


def misbehave(
    port: int,
    good: dict,
    expected: np.ndarray,
    *,
    requests: int = 200,
    timeout: float = 30.0,
    **clients: int,
) -> dict:
    """A well-behaved OpenPI client's ``requests`` queries beside :func:`chaos` (``clients``:
    its ``idle``, ``half``, ``drops`` and ``churn`` counts). Returns its latencies'
    percentiles and how many of its replies were wrong or missing."""
    frame = packb(good)
    lat, wrong = [], 0
    with chaos(port, frame, timeout=timeout, **clients):
        ws = _client(port, timeout)
        try:
            for _ in range(requests):
                start = time.perf_counter()
                ws.send(frame)
                reply = ws.recv(timeout=timeout)
                lat.append(time.perf_counter() - start)
                actions = (
                    np.asarray(unpackb(reply)["actions"]) if isinstance(reply, bytes) else None
                )
                wrong += actions is None or not np.allclose(actions, expected, atol=1e-5)
        finally:
            ws.close()
    return {"requests": requests, "wrong_or_missing": wrong, **percentiles(lat)}
