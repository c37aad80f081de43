"""Training-step speed of FlowVLAPolicy configurations on this CPU, side by side in one run.

For each model configuration (the cpu preset, the competence levers, wider models) and each
numeric mode (fp32; bf16 autocast over the whole step; bf16 over the camera encoders only;
``channels_last`` images; ``compile``: ``torch.compile`` of the policy's tensor-only
submodules in place, as ``train.compile=true`` does; ``compile_loss``: of the whole loss
module, as that flag did before, not in the default ``modes`` because it recompiles on every
new batch's instruction strings; both compile during the warm-up steps), times ``steps``
AdamW steps of ``loss(batch).backward()`` on the same pre-drawn batches at a fixed thread
count, and reports steps/s, the ratio to fp32 of the same configuration, and the mean loss
over the timed steps beside fp32's (an unchanged loss curve is what makes a faster mode admissible);
``batch128`` and ``batch256`` step on batches of 128 and 256 (a larger batch at fewer steps,
judged by samples/s against fp32's; their curve is a training's, not this loss). Each mode is timed in ``rounds``
interleaved rounds and the median is kept, because this machine is noisy.

    python benchmarks/step_speed.py data=/tmp/demos_v2 steps=40 threads=1
    python benchmarks/step_speed.py data=D configs=[cpu] modes=[fp32,compile]   # a subset
"""

from __future__ import annotations

import contextlib
import json
import platform
import statistics
import time

import torch

from torchrl_flowvla.cli import REQUIRED, script_options
from torchrl_flowvla.components.encoders import WordTokenizer
from torchrl_flowvla.data.tabletop_dataset import TabletopDemos
from torchrl_flowvla.policies import FlowVLAConfig, FlowVLAPolicy

CONFIGS = {  # short name (the ``configs`` option) -> FlowVLAConfig overrides
    "cpu": {},
    "film_ssm": {"film": True, "pooling": "spatial_softmax"},
    "wide": {"encoder_width": 32, "d_model": 128, "mlp_dim": 512},
    "wide_deep": {
        "encoder_width": 32,
        "d_model": 128,
        "mlp_dim": 512,
        "depth": 4,
        "tokens_per_camera": 36,
    },
}
MODES = (
    "fp32",
    "bf16",
    "bf16_encoders",
    "channels_last",
    "compile",
    "compile_loss",
    "sdpa_math",  # the head's attention through SDPA's math backend, not CPU flash attention
    "fused_adamw",  # AdamW(fused=True): one kernel over every parameter
    "foreach_adamw",  # AdamW(foreach=True): the multi-tensor path
    "flush_denormal",  # torch.set_flush_denormal(True)
    "batch128",  # 2x the batch (fewer steps at an equal sample count): compare samples/s
    "batch256",  # 4x the batch
)


def batch_size_of(mode: str, base: int) -> int:
    """The batch a mode steps on: ``batch<N>`` its own N, every other mode the base."""
    return int(mode.removeprefix("batch")) if mode.startswith("batch") else base


def build(demos, overrides, seed=0):
    vocab = WordTokenizer.build_vocab(list(demos.manifest["instructions"].values()))
    torch.manual_seed(seed)
    cfg = FlowVLAConfig(vocab=vocab, **overrides)
    policy = FlowVLAPolicy(cfg, norm_stats=demos.norm_stats)
    return policy, policy.loss_module()


def run_mode(demos, overrides, mode, batches, steps):
    policy, loss = build(demos, overrides)
    kind = {"fused_adamw": {"fused": True}, "foreach_adamw": {"foreach": True}}.get(mode, {})
    opt = torch.optim.AdamW(
        policy.parameters(), lr=3e-4, betas=(0.9, 0.95), weight_decay=1e-10, **kind
    )
    torch.set_flush_denormal(mode == "flush_denormal")
    if mode == "channels_last":
        policy.encoder.cameras.to(memory_format=torch.channels_last)
        batches = [
            b.apply(lambda x: x.contiguous(memory_format=torch.channels_last) if x.ndim == 4 else x)
            for b in batches
        ]
    whole = mode == "bf16"
    cams = [m for m in policy.encoder.cameras.values()]
    handles = []
    if mode == "bf16_encoders":  # autocast around each camera encoder's forward only
        for cam in cams:
            fwd = cam.forward

            def wrapped(*a, _fwd=fwd, **k):
                with torch.autocast("cpu", dtype=torch.bfloat16):
                    return _fwd(*a, **k).float()

            cam.forward = wrapped
            handles.append(cam)
    ctx = (lambda: torch.autocast("cpu", dtype=torch.bfloat16)) if whole else contextlib.nullcontext
    if mode == "sdpa_math":
        from torch.nn.attention import SDPBackend, sdpa_kernel

        ctx = lambda: sdpa_kernel(SDPBackend.MATH)  # noqa: E731
    losses = []

    if mode == "compile":
        for module in loss.compile_targets():  # what the Trainer compiles
            module.compile()
    forward = torch.compile(loss) if mode == "compile_loss" else loss

    def step(batch):
        opt.zero_grad(set_to_none=True)
        with ctx():
            out = forward(batch)["loss_flow"]
        out.backward()
        torch.nn.utils.clip_grad_norm_(policy.parameters(), 1.0)
        opt.step()
        return float(out.detach())

    for batch in batches[:3]:
        step(batch)
    start = time.perf_counter()
    for i in range(steps):
        losses.append(step(batches[(3 + i) % len(batches)]))
    rate = steps / (time.perf_counter() - start)
    torch.set_flush_denormal(False)
    return rate, sum(losses) / len(losses), sum(p.numel() for p in policy.parameters())


def main():
    # out: write the table as JSON here
    args = script_options(
        {
            "data": REQUIRED,
            "steps": 40,
            "rounds": 3,
            "threads": 1,
            "batch_size": 64,
            "out": None,
            "configs": list(CONFIGS),
            "modes": [m for m in MODES if m != "compile_loss"],
        },
        __doc__,
    )
    configs = {c: CONFIGS[c] for c in CONFIGS if c in args.configs}
    modes = ["fp32"] + [m for m in MODES if m in args.modes and m != "fp32"]
    unknown = sorted(set(args.configs) - set(CONFIGS)) + sorted(set(args.modes) - set(MODES))
    if unknown:
        raise SystemExit(f"unknown configs/modes {unknown}; {list(CONFIGS)} and {list(MODES)}")
    for name in ("steps", "rounds", "threads"):
        if getattr(args, name) < 1:
            raise SystemExit(f"{name} must be >= 1, got {getattr(args, name)}")
    torch.set_num_threads(args.threads)
    demos = TabletopDemos(args.data)
    batch_sets = {}
    for size in sorted({batch_size_of(m, args.batch_size) for m in modes}):
        loader = demos.chunk_loader(10, size, seed=0)
        batch_sets[size] = [loader.sample() for _ in range(args.steps + 3)]
    rates = {(c, m): [] for c in configs for m in modes}
    info = {}
    for _ in range(args.rounds):  # interleaved rounds: drift hits every mode alike
        for cname, overrides in configs.items():
            for mode in modes:
                batches = batch_sets[batch_size_of(mode, args.batch_size)]
                rate, mean_loss, n = run_mode(demos, overrides, mode, batches, args.steps)
                rates[cname, mode].append(rate)
                info[cname, mode] = (mean_loss, n)
    rows = []
    print(
        f"torch {torch.__version__}, {args.threads} thread(s), batch {args.batch_size}, "
        f"{args.steps} steps x {args.rounds} rounds, {platform.processor() or platform.machine()}"
    )
    print(
        "| config | params | mode | batch | steps/s | vs fp32 | samples/s vs fp32 | mean loss (fp32's) |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for cname in configs:
        base = statistics.median(rates[cname, "fp32"])
        for mode in modes:
            r = statistics.median(rates[cname, mode])
            mean_loss, n = info[cname, mode]
            size = batch_size_of(mode, args.batch_size)
            samples = r * size / (base * args.batch_size)
            rows.append(
                {
                    "config": cname,
                    "mode": mode,
                    "params": n,
                    "steps_per_s": r,
                    "ratio": r / base,
                    "batch_size": size,
                    "samples_ratio": samples,
                    "mean_loss": mean_loss,
                    "fp32_mean_loss": info[cname, "fp32"][0],
                }
            )
            print(
                f"| {cname} | {n / 1e6:.2f}M | {mode} | {size} | {r:.2f} | {r / base:.2f}x | "
                f"{samples:.2f}x | {mean_loss:.4f} ({info[cname, 'fp32'][0]:.4f}) |"
            )
    if args.out:
        with open(args.out, "w") as f:
            json.dump(
                {"threads": args.threads, "torch": torch.__version__, "rows": rows}, f, indent=1
            )


if __name__ == "__main__":
    main()
