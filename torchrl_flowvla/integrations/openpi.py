"""Serve a :class:`FlowVLAPolicy` over OpenPI's websocket protocol.

The protocol is OpenPI's (``openpi.serving.websocket_policy_server``, client
``openpi_client.WebsocketClientPolicy``): on connect the server sends a msgpack metadata
dict; then each binary frame in is one observation dict, and each frame out is
``{"actions": [H, action_dim] float32, "server_timing": {"infer_ms", "prev_total_ms"}}``.
A bad request is answered with a text frame holding the traceback (the client raises it as
``RuntimeError``), and the connection is closed with code 1011; the server keeps serving
other clients. ``GET /healthz`` answers ``200 OK``.

Observations use OpenPI's LIBERO keys by default (:data:`OPENPI_LIBERO_KEYS`): images are
uint8 ``[S, S, 3]`` (HWC, as OpenPI sends them) or ``[3, S, S]``, with ``S`` the policy's
``image_size`` (the server does not resize: a policy sees what it was trained on). Two
optional request keys go beyond OpenPI: ``"fs"`` (Euler steps for this query) and
``"noise"`` (``[H, model_action_dim]``, the flow's ``x0`` at ``t = 0``, for paired or
reproducible queries).

Arrays travel in openpi-client's msgpack-numpy layout (:func:`packb`, :func:`unpackb`),
which never unpickles anything.
"""

from __future__ import annotations

import asyncio
import contextlib
import functools
import http
import logging
import threading
import time
import traceback
from collections.abc import Iterator, Mapping

import msgpack
import numpy as np
import torch
from tensordict import NonTensorData, TensorDict

from torchrl_flowvla.components.keys import NOISE
from torchrl_flowvla.components.samplers import check_flow_steps, check_noise_scale
from torchrl_flowvla.policies.config import CAMERA_KEYS
from torchrl_flowvla.policies.flow_vla import FlowVLAPolicy
from torchrl_flowvla.policies.modules import INSTRUCTION_KEY, STATE_KEY

__all__ = [
    "OPENPI_LIBERO_KEYS",
    "RequestError",
    "PolicyAdapter",
    "PolicyServer",
    "packb",
    "unpackb",
    "serve_in_thread",
]

logger = logging.getLogger(__name__)

#: request key -> canonical key, as OpenPI's LIBERO client (examples/libero/main.py) sends
OPENPI_LIBERO_KEYS = {
    "observation/image": CAMERA_KEYS["image"],
    "observation/wrist_image": CAMERA_KEYS["wrist_image"],
    "observation/state": STATE_KEY,
    "prompt": INSTRUCTION_KEY,
}


class RequestError(ValueError):
    """A request the policy cannot answer: a missing key, a wrong shape or dtype."""


#: the most Euler steps a request may name (``PolicyAdapter(max_fs=...)``)
MAX_FS = 100
#: the largest frame the server reads (``PolicyServer(max_message_bytes=...)``): two
#: 224x224 uint8 cameras, a state and an x0 take under 0.4 MB
MAX_MESSAGE_BYTES = 16 * 2**20


def _finite(name: str, value) -> np.ndarray:
    """``value`` as a float32 array, or a :class:`RequestError` when it is not numeric or
    holds a NaN or an infinity (a reply computed from it would be garbage)."""
    if isinstance(value, np.ndarray | np.generic) and value.dtype.kind not in "iuf":
        raise RequestError(f"{name!r} is {value.dtype}; it must be a real number array")
    try:
        array = np.asarray(value, dtype=np.float32)
    except (TypeError, ValueError, OverflowError) as err:
        raise RequestError(f"{name!r} must be numeric: {err}") from None
    if not np.isfinite(array).all():
        raise RequestError(f"{name!r} holds a NaN or an infinity")
    return array


# ---------------------------------------------------------------- msgpack-numpy (openpi's)
def _pack_array(obj):
    if isinstance(obj, np.ndarray | np.generic) and obj.dtype.kind in ("V", "O", "c"):
        raise ValueError(f"unsupported dtype {obj.dtype}")
    if isinstance(obj, np.ndarray):
        return {b"__ndarray__": True, b"data": obj.tobytes(), b"dtype": obj.dtype.str,
                b"shape": obj.shape}  # fmt: skip
    if isinstance(obj, np.generic):
        return {b"__npgeneric__": True, b"data": obj.item(), b"dtype": obj.dtype.str}
    return obj


def _unpack_array(obj):
    if b"__ndarray__" in obj:
        dtype, shape, data = np.dtype(obj[b"dtype"]), obj[b"shape"], obj[b"data"]
        if dtype.kind in ("V", "O") or dtype.hasobject:
            raise ValueError(f"unsupported dtype {dtype}")
        if not isinstance(shape, list | tuple) or not all(isinstance(d, int) for d in shape):
            raise ValueError(f"an array's shape is a list of integers, got {shape!r}")
        if not isinstance(data, bytes) or len(data) != dtype.itemsize * int(np.prod(shape)):
            raise ValueError(
                f"an array of dtype {dtype} and shape {tuple(shape)} needs "
                f"{dtype.itemsize * int(np.prod(shape))} bytes, the frame holds "
                f"{len(data) if isinstance(data, bytes) else type(data).__name__}"
            )  # numpy would read a longer buffer's prefix and ignore the rest
        return np.ndarray(buffer=data, dtype=dtype, shape=shape)
    if b"__npgeneric__" in obj:
        return np.dtype(obj[b"dtype"]).type(obj[b"data"])
    return obj


packb = functools.partial(msgpack.packb, default=_pack_array)
unpackb = functools.partial(msgpack.unpackb, object_hook=_unpack_array)


# ---------------------------------------------------------------- observation -> chunk
class PolicyAdapter:
    """One request dict -> one action chunk, on the policy's canonical keys.

    Args:
        policy: the policy (queried in eval mode, under ``no_grad``).
        fs: Euler steps when a request names none (default: the policy's ``fs``).
        key_map: request key -> canonical key (default :data:`OPENPI_LIBERO_KEYS`).
        resize: resize images of another square size to ``image_size`` (bilinear,
            antialiased); by default such an image is refused, since a policy should see
            what it was trained on.
        seed: seeds the decoding noise of requests that carry none (default: torch's
            global generator).
        noise_scale: the decoding temperature: every query decodes from ``noise_scale * x0``
            (1, the paper's ``N(0, I)``, by default; 0: deterministic chunks).
        max_fs: the most Euler steps a request may ask for (a request's ``"fs"`` is a loop
            count; an unbounded one would hold the server for as long as it names).
    """

    def __init__(
        self,
        policy: FlowVLAPolicy,
        *,
        fs: int | None = None,
        key_map: Mapping[str, str | tuple] | None = None,
        resize: bool = False,
        seed: int | None = None,
        noise_scale: float = 1.0,
        max_fs: int = MAX_FS,
    ) -> None:
        self.policy = policy
        self.noise_scale = check_noise_scale(noise_scale)
        self.max_fs = check_flow_steps(max_fs)
        self.resize = bool(resize)
        self.generator = None if seed is None else torch.Generator().manual_seed(int(seed))
        self.fs = check_flow_steps(policy.fs if fs is None else fs)
        self.key_map = dict(OPENPI_LIBERO_KEYS if key_map is None else key_map)
        needed = {tuple(k) if isinstance(k, list) else k for k in policy.encoder.in_keys}
        mapped = {tuple(v) if isinstance(v, list) else v for v in self.key_map.values()}
        missing = sorted(map(str, needed - mapped))
        if missing:
            raise ValueError(f"key_map maps nothing to {missing}, which the policy reads")
        cfg = policy.config
        self.metadata = {
            "policy": type(policy).__name__,
            "protocol": "openpi-websocket",
            "fs": self.fs,
            "noise_scale": self.noise_scale,
            "H": cfg.H,
            "action_dim": cfg.action_dim,
            "model_action_dim": cfg.model_action_dim,
            "image_size": cfg.image_size,
            "state_dim": cfg.state_dim,
            "keys": {k: str(v) for k, v in self.key_map.items()},
            "config": cfg.to_dict(),
        }

    def _needed(self) -> dict[str, str | tuple]:
        needed = set(self.policy.encoder.in_keys)
        return {k: v for k, v in self.key_map.items() if v in needed}

    def observation(self, obs: Mapping) -> TensorDict:
        """The request as a batch-less TensorDict of canonical keys; raises
        :class:`RequestError` naming a missing key or a wrong shape or dtype."""
        if not isinstance(obs, Mapping):
            raise RequestError(f"a request is a dict of observations, got {type(obs).__name__}")
        cfg = self.policy.config
        out = TensorDict({}, [])
        for name, key in self._needed().items():
            if name not in obs:
                raise RequestError(
                    f"the request lacks {name!r}; the policy reads {sorted(self._needed())}"
                )
            value = obs[name]
            if key == INSTRUCTION_KEY:
                if isinstance(value, bytes):
                    value = value.decode()
                if not isinstance(value, str):
                    raise RequestError(f"{name!r} must be a string, got {type(value).__name__}")
                out.set(key, NonTensorData(value))
            elif key == STATE_KEY:
                state = _finite(name, value)
                if state.shape != (cfg.state_dim,):  # a vector, not 8 numbers in any shape
                    width = state.shape[0] if state.ndim == 1 else state.shape
                    raise RequestError(
                        f"{name!r} has width {width}; the policy expects a vector of "
                        f"state_dim={cfg.state_dim}"
                    )
                out.set(key, torch.from_numpy(state.copy()))
            else:  # a camera
                out.set(key, self._image(name, value))
        if obs.get("noise") is not None:
            noise = _finite("noise", obs["noise"])
            if noise.shape != (cfg.H, cfg.model_action_dim):
                raise RequestError(
                    f"'noise' is {noise.shape}; the flow's x0 is (H, model_action_dim) = "
                    f"{(cfg.H, cfg.model_action_dim)}"
                )
            out.set(NOISE, torch.from_numpy(noise.copy()))
        return out

    def _image(self, name: str, value) -> torch.Tensor:
        image = np.asarray(value)
        size = self.policy.config.image_size
        if image.dtype != np.uint8:
            raise RequestError(f"{name!r} is {image.dtype}; images are uint8")
        square = image.ndim == 3 and image.shape[0] == image.shape[1]
        if image.ndim == 3 and image.shape[-1] == 3 and square:
            image = image.transpose(2, 0, 1)
        elif not (image.ndim == 3 and image.shape[0] == 3 and image.shape[1] == image.shape[2]):
            raise RequestError(
                f"{name!r} has shape {image.shape}; the policy expects ({size}, {size}, 3) or "
                f"(3, {size}, {size}) (image_size={size})"
            )
        out = torch.from_numpy(np.array(image, copy=True))  # contiguous and writable
        if out.shape[-1] != size:
            if not self.resize:
                raise RequestError(
                    f"{name!r} has shape {tuple(np.asarray(value).shape)}; the policy expects "
                    f"({size}, {size}, 3) or (3, {size}, {size}) (image_size={size}; "
                    "resize=True resizes)"
                )
            out = torch.nn.functional.interpolate(
                out[None].float(), size=(size, size), mode="bilinear", antialias=True
            )[0]
            out = out.round().clamp(0, 255).to(torch.uint8)
        return out

    def request_fs(self, obs: Mapping) -> int:
        """The request's ``"fs"``, or the adapter's."""
        fs = obs.get("fs") if isinstance(obs, Mapping) else None
        if fs is None:
            return self.fs
        if (
            isinstance(fs, bool)
            or not isinstance(fs, int | np.integer)
            or not 1 <= fs <= self.max_fs
        ):
            raise RequestError(f"'fs' must be an integer in [1, {self.max_fs}], got {fs!r}")
        return int(fs)

    def infer(self, obs: Mapping) -> dict:
        """``{"actions": [H, action_dim] float32}`` for one request."""
        return self.infer_batch([obs])[0]

    def infer_batch(self, batch: list[Mapping]) -> list[dict]:
        """One batched policy query per ``fs`` in ``batch``; a reply per request, in order."""
        tds = [self.observation(obs) for obs in batch]
        fss = [self.request_fs(obs) for obs in batch]
        replies: list[dict | None] = [None] * len(batch)
        device = self.policy.action_low.device
        for fs in dict.fromkeys(fss):
            idx = [i for i, f in enumerate(fss) if f == fs]
            group = [tds[i] for i in idx]
            with_noise = [NOISE in td.keys(True) for td in group]
            if any(with_noise) and not all(with_noise):  # draw the missing x0 here
                shape = (self.policy.config.H, self.policy.config.model_action_dim)
                for td in group:
                    if NOISE not in td.keys(True):
                        td.set(NOISE, torch.randn(shape, generator=self.generator))
            td = torch.stack(group).to(device)
            out = self.policy(td, fs=fs, generator=self.generator, noise_scale=self.noise_scale)
            chunks = out.get(("vla_action", "chunk")).float().cpu().numpy()
            for j, i in enumerate(idx):
                replies[i] = {"actions": chunks[j]}
        return replies


# ---------------------------------------------------------------- the websocket server
class PolicyServer:
    """OpenPI's websocket policy server around a :class:`PolicyAdapter`.

    Queries run one at a time on the event loop, as in OpenPI's server: the policy is not
    shared between threads. A frame larger than ``max_message_bytes`` closes its connection
    (code 1009) before it is read in full (OpenPI's server reads any size).
    """

    def __init__(
        self,
        adapter: PolicyAdapter,
        host: str = "0.0.0.0",
        port: int = 8000,
        *,
        max_message_bytes: int = MAX_MESSAGE_BYTES,
    ) -> None:
        if (
            isinstance(max_message_bytes, bool)
            or not isinstance(max_message_bytes, int)
            or max_message_bytes < 1
        ):
            raise ValueError(
                f"max_message_bytes must be an integer >= 1, got {max_message_bytes!r}"
            )
        self.max_message_bytes = max_message_bytes
        self.adapter = adapter
        self.host, self.port = host, int(port)
        self._ready = threading.Event()
        self._stop: asyncio.Future | None = None
        self._loop: asyncio.AbstractEventLoop | None = None

    def serve_forever(self) -> None:
        asyncio.run(self._run())

    async def _run(self) -> None:
        from websockets.asyncio.server import serve

        self._loop = asyncio.get_running_loop()
        self._stop = self._loop.create_future()
        async with serve(
            self._handler,
            self.host,
            self.port,
            compression=None,
            max_size=self.max_message_bytes,
            process_request=_health_check,
        ) as server:
            self.port = server.sockets[0].getsockname()[1]  # the real port when port=0
            self._ready.set()
            await self._stop

    def stop(self) -> None:
        if self._loop is not None and self._stop is not None and not self._stop.done():
            self._loop.call_soon_threadsafe(self._stop.set_result, None)

    async def _handler(self, websocket) -> None:
        import websockets
        from websockets.frames import CloseCode

        await websocket.send(packb(self.adapter.metadata))
        prev_total = None
        while True:
            try:
                message = await websocket.recv()
            except websockets.ConnectionClosed:
                return
            try:
                start = time.monotonic()
                if not isinstance(message, bytes):
                    raise RequestError("requests are binary msgpack frames, got a text frame")
                try:
                    obs = unpackb(message)
                except Exception as err:  # noqa: BLE001 - any malformed payload
                    raise RequestError(f"the request is not msgpack-numpy: {err}") from err
                infer_start = time.monotonic()
                reply = self.adapter.infer(obs)
                timing = {"infer_ms": 1000 * (time.monotonic() - infer_start)}
                if prev_total is not None:
                    timing["prev_total_ms"] = 1000 * prev_total
                reply["server_timing"] = timing
                await websocket.send(packb(reply))
                prev_total = time.monotonic() - start
            except websockets.ConnectionClosed:
                return
            except Exception:  # noqa: BLE001 - reported to the client, the server stays up
                logger.warning("bad request from %s:\n%s", websocket.remote_address,
                               traceback.format_exc())  # fmt: skip
                with contextlib.suppress(websockets.ConnectionClosed):
                    await websocket.send(traceback.format_exc())
                    await websocket.close(
                        code=CloseCode.INTERNAL_ERROR,
                        reason="Internal server error. Traceback included in previous frame.",
                    )
                return


def _health_check(connection, request):
    if request.path == "/healthz":
        return connection.respond(http.HTTPStatus.OK, "OK\n")
    return None


@contextlib.contextmanager
def serve_in_thread(
    adapter: PolicyAdapter, host: str = "127.0.0.1", port: int = 0, timeout: float = 30.0
) -> Iterator[PolicyServer]:
    """Runs a :class:`PolicyServer` in a daemon thread (``port=0``: a free port, read it from
    ``server.port``); stops it on exit. For tests, benchmarks and notebooks."""
    server = PolicyServer(adapter, host, port)
    errors: list[BaseException] = []

    def run():
        try:
            server.serve_forever()
        except BaseException as err:  # noqa: BLE001 - re-raised in the caller
            errors.append(err)
            server._ready.set()

    thread = threading.Thread(target=run, name="flowvla-policy-server", daemon=True)
    thread.start()
    if not server._ready.wait(timeout):
        raise TimeoutError(f"the policy server did not start on {host}:{port} in {timeout} s")
    if errors:
        raise errors[0]
    try:
        yield server
    finally:
        server.stop()
        thread.join(timeout)
