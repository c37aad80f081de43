"""Serve a saved FlowVLAPolicy over OpenPI's websocket protocol.

    python -m torchrl_flowvla.serve checkpoint=PATH port=8000 fs=1

Any ``openpi_client.WebsocketClientPolicy(host, port)`` can then query it: the server sends
its metadata first, answers each observation dict (OpenPI's LIBERO keys:
``observation/image``, ``observation/wrist_image``, ``observation/state``, ``prompt``) with
``{"actions": [H, action_dim], "server_timing": {...}}``, answers a bad request with its
traceback and closes that connection, and answers ``GET /healthz``. A request may carry
``"fs"`` (Euler steps for that query) and ``"noise"`` (the flow's ``x0``,
``[H, model_action_dim]``).

Options (``key=value``): checkpoint (required; a policy.pt or a Trainer checkpoint), host,
port, fs (default: the checkpoint's), device, threads, noise_scale (the decoding temperature:
queries decode from noise_scale * x0, a request's own "noise" included; 1 by default).
"""

from __future__ import annotations

import logging
import sys
from pathlib import Path

import torch

from torchrl_flowvla._checks import is_int
from torchrl_flowvla.cli import parse_options
from torchrl_flowvla.integrations.openpi import PolicyAdapter, PolicyServer
from torchrl_flowvla.policies.checkpoint import load_policy

OPTIONS = {"checkpoint": None, "host": "0.0.0.0", "port": 8000, "fs": None, "device": "cpu",
           "threads": None, "noise_scale": 1.0}  # fmt: skip


def parse(argv: list[str]) -> dict:
    opts = parse_options(argv, OPTIONS)
    port = opts["port"]
    if not is_int(port) or not 0 <= port < 65536:
        raise SystemExit(f"port must be an integer in [0, 65535], got {port!r}")
    return opts


def main(argv: list[str] | None = None) -> None:
    opts = parse(sys.argv[1:] if argv is None else argv)
    logging.basicConfig(level=logging.INFO, format="[serve] %(message)s")
    if opts["threads"]:
        torch.set_num_threads(int(opts["threads"]))
    policy = load_policy(Path(opts["checkpoint"]), opts["device"])
    adapter = PolicyAdapter(policy, fs=opts["fs"], noise_scale=opts["noise_scale"])
    server = PolicyServer(adapter, opts["host"], opts["port"])
    cfg = policy.config
    print(
        f"[serve] {opts['checkpoint']}: H={cfg.H}, action_dim={cfg.action_dim}, fs={adapter.fs}, "
        f"noise_scale={adapter.noise_scale}, "
        f"images {cfg.image_size}x{cfg.image_size}; ws://{opts['host']}:{opts['port']} "
        "(GET /healthz)",
        flush=True,
    )
    server.serve_forever()


if __name__ == "__main__":
    try:
        main()
    except ValueError as err:  # a bad fs, or a checkpoint that is not a policy (SchemaError)
        raise SystemExit(f"error: {err}") from None
