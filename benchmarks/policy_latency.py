"""FlowVLAPolicy per-query latency: fs in {1, 2, 5, 10}, with and without the prefix cache.

Measured side by side in one run (these machines are noisy, so compare the ratios). For
each model size and batch size it times, as bare modules under ``torch.no_grad()``:

- ``enc``: the condition encoder (cameras, instruction, state -> prefix tokens);
- ``prefix``: the SimVLA head's prefix pass that computes the cached keys and values;
- ``step``: one Euler step over the action tokens with the cache;

and the full ``policy(td, fs=...)`` query (key checks, tensordict plumbing, Euler loop,
unnormalization), cached and uncached. It prints two ratios:

- (a) plumbing: the 1-step query over ``enc + prefix + step`` (target <= 1.10);
- (b) the 10-step over the 1-step cached query, against the ideal
  ``(enc + prefix + 10 step) / (enc + prefix + step)`` (target: within 10%).

    python benchmarks/policy_latency.py            # cpu and paper sizes, batch 1 and 8
    python benchmarks/policy_latency.py sizes=[paper_tiny]   # the SigLIP + Gemma backbone
"""

from __future__ import annotations

import statistics
import time

import torch
from tensordict import NonTensorStack, TensorDict

from torchrl_flowvla.cli import script_options
from torchrl_flowvla.components.encoders import WordTokenizer
from torchrl_flowvla.envs import SUITES, suite_tasks
from torchrl_flowvla.policies import FlowVLAConfig, FlowVLAPolicy
from torchrl_flowvla.policies.modules import PREFIX_MASK, PREFIX_TOKENS

INSTRUCTIONS = [t.instruction for s in SUITES for t in suite_tasks(s)]
PAPER_HEAD = {"d_model": 768, "depth": 4, "heads": 12, "mlp_dim": 3072}
SIZES = {
    "cpu": {},
    "paper": PAPER_HEAD,
    # the paper's tiny model: a 4-layer SigLIP-So400m slice at 224 px, a 4-layer Gemma of
    # width 512 (random weights; preset paper_tiny), under the same head
    "paper_tiny": {
        **PAPER_HEAD,
        "backbone": "siglip_gemma",
        "vlm": {"siglip_layers": 4, "gemma_layers": 4, "image_size": 224},
    },
}
FS = (1, 2, 5, 10)


def _batch(cfg: FlowVLAConfig, b: int) -> TensorDict:
    s = cfg.image_size
    g = torch.Generator().manual_seed(0)
    return TensorDict(
        {
            "observation": {
                "image": torch.randint(0, 256, (b, 3, s, s), dtype=torch.uint8, generator=g),
                "wrist_image": torch.randint(0, 256, (b, 3, s, s), dtype=torch.uint8, generator=g),
                "state": torch.randn(b, cfg.state_dim, generator=g),
            },
            "language_instruction": NonTensorStack(*INSTRUCTIONS[:b]),
        },
        [b],
    )


def _interleaved_medians(fns: dict, reps: int) -> dict[str, float]:
    """Median ms of each callable, timed round-robin (one call of each per round), so slow
    moments of a noisy machine hit every measure alike."""
    for fn in fns.values():
        for _ in range(3):
            fn()
    times = {name: [] for name in fns}
    for _ in range(reps):
        for name, fn in fns.items():
            start = time.perf_counter()
            fn()
            times[name].append(time.perf_counter() - start)
    return {name: 1e3 * statistics.median(v) for name, v in times.items()}


@torch.no_grad()
def measure(size: str, b: int, reps: int) -> dict:
    cfg = FlowVLAConfig(vocab=WordTokenizer.build_vocab(INSTRUCTIONS), **SIZES[size])
    torch.manual_seed(0)
    policy = FlowVLAPolicy(cfg).eval()
    uncached = FlowVLAPolicy(cfg.replace(prefix_cache=False)).eval()
    uncached.load_state_dict(policy.state_dict())
    td = _batch(cfg, b)
    enc_in = td.select(*policy.encoder.in_keys)
    prefix_td = policy.encoder(enc_in.clone())
    tokens, mask = prefix_td[PREFIX_TOKENS], prefix_td[PREFIX_MASK]
    keys, values = policy.head.encode_prefix(tokens, mask)
    x = torch.randn(b, cfg.H, cfg.model_action_dim)
    t = torch.zeros(b)
    fns = {
        "enc": lambda: policy.encoder(enc_in.clone()),
        "prefix": lambda: policy.head.encode_prefix(tokens, mask),
        "step": lambda: policy.head.cached_velocity(x, t, keys, values, mask),
        "step_uncached": lambda: policy.head.velocity(x, t, tokens, mask),
    }
    for fs in FS:
        fns[f"query_fs{fs}"] = lambda fs=fs: policy(td.clone(), fs=fs)
        fns[f"uncached_fs{fs}"] = lambda fs=fs: uncached(td.clone(), fs=fs)
    row = {
        "size": size,
        "batch": b,
        "params": policy.num_parameters(),
        "prefix_tokens": tokens.shape[1],
        **_interleaved_medians(fns, reps),
    }
    bare = row["enc"] + row["prefix"] + row["step"]
    row["ratio_plumbing"] = row["query_fs1"] / bare
    row["ratio_10_over_1"] = row["query_fs10"] / row["query_fs1"]
    row["ideal_10_over_1"] = (row["enc"] + row["prefix"] + 10 * row["step"]) / bare
    row["marginal_step"] = (row["query_fs10"] - row["query_fs1"]) / 9  # per extra Euler step
    return row


def main() -> None:
    args = script_options(
        {
            "sizes": ["cpu", "paper"],
            "batches": [1, 8],
            "reps": 30,
            "threads": torch.get_num_threads(),
        },
        __doc__,
    )
    sizes = [str(s) for s in args.sizes]
    for s in sizes:
        if s not in SIZES:
            raise SystemExit(f"sizes: unknown size {s!r}; known: {sorted(SIZES)}")
    if args.reps < 5:
        raise SystemExit(f"reps must be >= 5, got {args.reps}")
    torch.set_num_threads(args.threads)
    print(f"torch threads {args.threads}; median of {args.reps} interleaved rounds; times in ms")
    for size in sizes:
        for b in (int(v) for v in args.batches):
            r = measure(size, b, args.reps)
            print(
                f"\n{size} ({r['params'] / 1e6:.2f}M params, {r['prefix_tokens']} prefix tokens), "
                f"batch {b}: enc {r['enc']:.2f}, prefix {r['prefix']:.2f}, "
                f"step {r['step']:.2f} (uncached step {r['step_uncached']:.2f})"
            )
            print("  fs   query(cache)  query(no cache)")
            for fs in FS:
                print(f"  {fs:2d}   {r[f'query_fs{fs}']:11.2f}  {r[f'uncached_fs{fs}']:14.2f}")
            print(
                f"  (a) plumbing: query fs=1 / (enc + prefix + step) = {r['ratio_plumbing']:.2f} "
                f"(target <= 1.10)"
            )
            print(
                f"  (b) fs=10 / fs=1 with cache = {r['ratio_10_over_1']:.2f}; ideal "
                f"{r['ideal_10_over_1']:.2f}; measured / ideal = "
                f"{r['ratio_10_over_1'] / r['ideal_10_over_1']:.2f} (target within 10%); "
                f"an extra Euler step inside the query costs {r['marginal_step']:.2f} "
                f"(the bare step: {r['step']:.2f})"
            )


if __name__ == "__main__":
    main()
