"""Per-query latency over OpenPI's websocket protocol against the in-process policy.

One run times, round-robin (so a slow moment of a noisy machine hits every measure alike),
at fs=1 and fs=10:

- ``in-process``: ``policy(td, fs=...)`` on the canonical keys, as the evaluator calls it;
- ``socket``: ``openpi_client.WebsocketClientPolicy.infer`` against
  ``torchrl_flowvla.serve``'s server in a thread of the same process, over localhost, with
  OpenPI's LIBERO observation dict (HWC uint8 images, state, prompt);
- ``server infer_ms``: the server's own timing of the query (``server_timing``).

It prints the socket over in-process ratio and the socket overhead in ms.

    python benchmarks/serve_latency.py [checkpoint=PATH] [reps=50] [threads=1]
"""

from __future__ import annotations

import statistics
import time

import numpy as np
import torch
from tensordict import NonTensorData, TensorDict

from torchrl_flowvla.cli import script_options
from torchrl_flowvla.components.encoders import WordTokenizer
from torchrl_flowvla.envs import SUITES, suite_tasks
from torchrl_flowvla.integrations.openpi import PolicyAdapter, serve_in_thread
from torchrl_flowvla.policies import FlowVLAConfig, FlowVLAPolicy
from torchrl_flowvla.policies.checkpoint import load_policy

INSTRUCTIONS = [t.instruction for s in SUITES for t in suite_tasks(s)]


def main() -> None:
    # checkpoint: a policy.pt (null: untrained, cpu size)
    args = script_options({"checkpoint": None, "reps": 50, "threads": 1}, __doc__)
    if args.reps < 5:
        raise SystemExit(f"reps must be >= 5, got {args.reps}")
    from openpi_client.websocket_client_policy import WebsocketClientPolicy

    torch.set_num_threads(args.threads)
    if args.checkpoint:
        policy = load_policy(args.checkpoint)
    else:
        torch.manual_seed(0)
        policy = FlowVLAPolicy(FlowVLAConfig(vocab=WordTokenizer.build_vocab(INSTRUCTIONS)))
    cfg = policy.config
    rng = np.random.default_rng(0)
    s = cfg.image_size
    obs = {
        "observation/image": rng.integers(0, 256, (s, s, 3), dtype=np.uint8),
        "observation/wrist_image": rng.integers(0, 256, (s, s, 3), dtype=np.uint8),
        "observation/state": rng.standard_normal(cfg.state_dim).astype(np.float32),
        "prompt": INSTRUCTIONS[0],
    }
    td = TensorDict(
        {
            "observation": {
                "image": torch.from_numpy(obs["observation/image"]).permute(2, 0, 1).contiguous(),
                "wrist_image": torch.from_numpy(obs["observation/wrist_image"])
                .permute(2, 0, 1)
                .contiguous(),
                "state": torch.from_numpy(obs["observation/state"]),
            },
            "language_instruction": NonTensorData(obs["prompt"]),
        },
        [],
    )
    with serve_in_thread(PolicyAdapter(policy)) as server:
        client = WebsocketClientPolicy("127.0.0.1", server.port)
        times = {k: [] for k in ("in1", "sock1", "srv1", "in10", "sock10", "srv10")}
        for fs in (1, 10):
            for _ in range(3):
                policy(td.clone(), fs=fs)
                client.infer({**obs, "fs": fs})
        for _ in range(args.reps):
            for fs in (1, 10):
                start = time.perf_counter()
                policy(td.clone(), fs=fs)
                times[f"in{fs}"].append(time.perf_counter() - start)
                start = time.perf_counter()
                reply = client.infer({**obs, "fs": fs})
                times[f"sock{fs}"].append(time.perf_counter() - start)
                times[f"srv{fs}"].append(reply["server_timing"]["infer_ms"] / 1e3)
    med = {k: 1e3 * statistics.median(v) for k, v in times.items()}
    print(
        f"{policy.num_parameters() / 1e6:.2f}M params, {s}x{s} images, torch threads "
        f"{args.threads}; median of {args.reps} interleaved rounds; ms per query"
    )
    print("  fs   in-process   socket   server infer_ms   socket / in-process   overhead")
    for fs in (1, 10):
        i, k, v = med[f"in{fs}"], med[f"sock{fs}"], med[f"srv{fs}"]
        print(f"  {fs:2d}   {i:10.2f}   {k:6.2f}   {v:15.2f}   {k / i:19.2f}   {k - i:8.2f}")


if __name__ == "__main__":
    main()
