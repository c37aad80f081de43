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

``paired=true`` (the design the claims rest on): every mode is built once and the modes are
stepped in turn, one step each on the same batch index, the order rotated every step, so
drift and position hit every mode alike (in the rounds, fp32 always runs first: on one
machine three modes that change nothing computed all read 1.09-1.11x over it). Each mode's
ratio to fp32 is the geometric mean of its paired step-time ratios, with a 95% bootstrap
interval and an exact sign test's p-value; each loss draws from its own seeded generator,
so the mean losses compare. ``rounds`` is not used. A mode may be a stack of modes joined by
``+`` (``bf16_encoders+fused_adamw``): all of them at once. ``flash_fp32`` (not in the
default ``modes``; with ``bf16`` only) runs the head's attention under CPU autocast as fp32
SDPA, as it ran before it was written out (``components/heads.py``). ``tune_malloc=true``
(the default, as in the Trainer) fixes glibc's malloc thresholds first
(``benchmarks/malloc_speed.py`` measures what that does).

    python benchmarks/step_speed.py data=/tmp/demos_v2 steps=40 threads=1
    python benchmarks/step_speed.py data=D configs=[cpu] modes=[fp32,compile]   # a subset
    python benchmarks/step_speed.py data=D configs=[cpu] steps=60 threads=1 paired=true
"""

from __future__ import annotations

import contextlib
import json
import math
import platform
import statistics
import time

import torch

from torchrl_flowvla.cli import REQUIRED, script_options
from torchrl_flowvla.components import heads
from torchrl_flowvla.components.encoders import WordTokenizer
from torchrl_flowvla.data.tabletop_dataset import TabletopDemos
from torchrl_flowvla.evaluation.statistics import mcnemar_exact, paired_bootstrap
from torchrl_flowvla.policies import FlowVLAConfig, FlowVLAPolicy
from torchrl_flowvla.training.host import tune_malloc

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
    "flash_fp32",  # under CPU autocast, the head's attention as fp32 SDPA (before 2026-12-24)
    "fused_adamw",  # AdamW(fused=True): one kernel over every parameter
    "foreach_adamw",  # AdamW(foreach=True): the multi-tensor path
    "flush_denormal",  # torch.set_flush_denormal(True)
    "batch128",  # 2x the batch (fewer steps at an equal sample count): compare samples/s
    "batch256",  # 4x the batch
)


def batch_size_of(mode: str, base: int) -> int:
    """The batch a mode steps on: ``batch<N>`` its own N, every other mode the base."""
    sizes = [int(m.removeprefix("batch")) for m in mode.split("+") if m.startswith("batch")]
    return sizes[0] if sizes else base


def build(demos, overrides, seed=0, *, own_draws=False):
    """The policy (seeded) and its loss; ``own_draws``: the loss draws its noise and times
    from its own seeded generator, not the global one, so modes stepped in turn see the
    same draws."""
    vocab = WordTokenizer.build_vocab(list(demos.manifest["instructions"].values()))
    torch.manual_seed(seed)
    cfg = FlowVLAConfig(vocab=vocab, **overrides)
    policy = FlowVLAPolicy(cfg, norm_stats=demos.norm_stats)
    generator = torch.Generator().manual_seed(seed) if own_draws else None
    return policy, policy.loss_module(generator=generator)


def make_mode(demos, overrides, mode, batches, *, own_draws=False):
    """One mode's model and step: ``(step, batches, params)``. ``step(batch)`` runs one AdamW
    step (clipped) and returns its loss; ``batches`` are the mode's own (``channels_last``:
    its images in that layout). The global settings a mode needs (flush-denormal) are set by
    ``step`` itself, so modes can be stepped in any order."""
    policy, loss = build(demos, overrides, own_draws=own_draws)
    parts = set(mode.split("+"))  # a stack of modes: "fused_adamw+channels_last"
    kind = {"fused": True} if "fused_adamw" in parts else {}
    kind = {"foreach": True} if "foreach_adamw" in parts else kind
    opt = torch.optim.AdamW(
        policy.parameters(), lr=3e-4, betas=(0.9, 0.95), weight_decay=1e-10, **kind
    )
    if "channels_last" in parts:
        policy.encoder.cameras.to(memory_format=torch.channels_last)
        batches = [
            b.apply(lambda x: x.contiguous(memory_format=torch.channels_last) if x.ndim == 4 else x)
            for b in batches
        ]
    whole = "bf16" in parts
    cams = [m for m in policy.encoder.cameras.values()]
    if "bf16_encoders" in parts:  # autocast around each camera encoder's forward only
        for cam in cams:
            fwd = cam.forward

            def wrapped(*a, _fwd=fwd, **k):
                with torch.autocast("cpu", dtype=torch.bfloat16):
                    return _fwd(*a, **k).float()

            cam.forward = wrapped
    ctx = (lambda: torch.autocast("cpu", dtype=torch.bfloat16)) if whole else contextlib.nullcontext
    if "sdpa_math" in parts:
        from torch.nn.attention import SDPBackend, sdpa_kernel

        ctx = lambda: sdpa_kernel(SDPBackend.MATH)  # noqa: E731

    if "compile" in parts:
        for module in loss.compile_targets():  # what the Trainer compiles
            module.compile()
    forward = torch.compile(loss) if "compile_loss" in parts else loss
    flush = "flush_denormal" in parts
    attention = _fp32_sdpa if "flash_fp32" in parts else LIBRARY_ATTENTION

    def step(batch):
        torch.set_flush_denormal(flush)
        heads._attention = attention
        opt.zero_grad(set_to_none=True)
        with ctx():
            out = forward(batch)["loss_flow"]
        out.backward()
        torch.nn.utils.clip_grad_norm_(policy.parameters(), 1.0)
        opt.step()
        return float(out.detach())

    return step, batches, sum(p.numel() for p in policy.parameters())


LIBRARY_ATTENTION = heads._attention


def _fp32_sdpa(q, k, v, mask, dropout_p):
    """The head's attention as it ran under CPU autocast before it was written out: SDPA
    (CPU flash attention) on fp32 copies of q, k and v."""
    sdpa = torch.nn.functional.scaled_dot_product_attention
    if q.device.type != "cpu" or not torch.is_autocast_enabled("cpu"):
        return sdpa(q, k, v, attn_mask=mask, dropout_p=dropout_p)
    with torch.autocast("cpu", enabled=False):
        return sdpa(q.float(), k.float(), v.float(), attn_mask=mask, dropout_p=dropout_p)


def run_mode(demos, overrides, mode, batches, steps):
    """``steps`` timed steps of one mode after 3 warm-up steps: ``(steps/s, mean loss,
    params)``."""
    step, batches, n = make_mode(demos, overrides, mode, batches)
    losses = []
    for batch in batches[:3]:
        step(batch)
    start = time.perf_counter()
    for i in range(steps):
        losses.append(step(batches[(3 + i) % len(batches)]))
    rate = steps / (time.perf_counter() - start)
    torch.set_flush_denormal(False)
    heads._attention = LIBRARY_ATTENTION
    return rate, sum(losses) / len(losses), n


def run_paired(demos, overrides, modes, batch_sets, base, steps):
    """Every mode built once and stepped in turn, one step each on the same batch index,
    the order rotated every step (each mode runs first, second, ... equally often), so
    drift and order hit every mode alike. Returns ``{mode: (step times, losses, params)}``
    over the ``steps`` timed steps (after 3 warm-up steps each)."""
    built = {
        m: make_mode(demos, overrides, m, batch_sets[batch_size_of(m, base)], own_draws=True)
        for m in modes
    }
    for step, batches, _ in built.values():
        for batch in batches[:3]:
            step(batch)
    times = {m: [] for m in modes}
    losses = {m: [] for m in modes}
    for i in range(steps):
        for k in range(len(modes)):
            mode = modes[(i + k) % len(modes)]
            step, batches, _ = built[mode]
            t0 = time.perf_counter()
            loss = step(batches[(3 + i) % len(batches)])
            times[mode].append(time.perf_counter() - t0)
            losses[mode].append(loss)
    torch.set_flush_denormal(False)
    heads._attention = LIBRARY_ATTENTION
    return {m: (times[m], losses[m], built[m][2]) for m in modes}


def paired_row(t_base, t_mode, size_ratio):
    """A mode against fp32 over paired steps: the geometric mean of the paired step-time
    ratios ``t_fp32 / t_mode`` (times the batch ratio: samples/s) with its 95% bootstrap
    interval, and the exact sign test's two-sided p-value (steps where the mode was faster
    against slower than its fp32 pair)."""
    diff = [math.log(a) - math.log(b) for a, b in zip(t_base, t_mode, strict=True)]
    boot = paired_bootstrap([0.0] * len(diff), diff)
    faster = [b < a for a, b in zip(t_base, t_mode, strict=True)]
    slower = [b > a for a, b in zip(t_base, t_mode, strict=True)]
    sign = mcnemar_exact(slower, faster)  # discordant pairs: faster (b01) against slower (b10)
    return {
        "ratio": math.exp(boot["mean"]) * size_ratio,
        "low": math.exp(boot["low"]) * size_ratio,
        "high": math.exp(boot["high"]) * size_ratio,
        "faster_steps": sign["b01"],
        "slower_steps": sign["b10"],
        "p_value": sign["p_value"],
    }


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
            "modes": [m for m in MODES if m not in ("compile_loss", "flash_fp32")],
            "paired": False,
            "tune_malloc": True,  # as the Trainer does by default (training/host.py)
        },
        __doc__,
    )
    configs = {c: CONFIGS[c] for c in CONFIGS if c in args.configs}
    stacks = [m for m in args.modes if "+" in m]  # after the single modes, in their order
    modes = ["fp32"] + [m for m in MODES if m in args.modes and m != "fp32"] + stacks
    parts = {p for m in args.modes for p in m.split("+")}
    unknown = sorted(set(args.configs) - set(CONFIGS)) + sorted(parts - set(MODES))
    if unknown:
        raise SystemExit(f"unknown configs/modes {unknown}; {list(CONFIGS)} and {list(MODES)}")
    for name in ("steps", "rounds", "threads"):
        if getattr(args, name) < 1:
            raise SystemExit(f"{name} must be >= 1, got {getattr(args, name)}")
    torch.set_num_threads(args.threads)
    malloc = tune_malloc() if args.tune_malloc else False
    print(f"glibc malloc thresholds fixed (TrainerConfig.tune_malloc): {malloc}")
    demos = TabletopDemos(args.data)
    batch_sets = {}
    for size in sorted({batch_size_of(m, args.batch_size) for m in modes}):
        loader = demos.chunk_loader(10, size, seed=0)
        batch_sets[size] = [loader.sample() for _ in range(args.steps + 3)]
    if args.paired:
        paired(args, demos, configs, modes, batch_sets)
        return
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


def paired(args, demos, configs, modes, batch_sets) -> None:
    """The paired design (``paired=true``): per config, every mode stepped in turn on the
    same batch index (:func:`run_paired`), each mode's ratio to fp32 from the paired steps."""
    print(
        f"torch {torch.__version__}, {args.threads} thread(s), batch {args.batch_size}, "
        f"{args.steps} paired steps per mode, order rotated every step, "
        f"{platform.processor() or platform.machine()}"
    )
    print(
        "| config | params | mode | batch | steps/s | vs fp32 (95% CI) | samples/s vs fp32 | "
        "faster / slower steps | sign test p | mean loss (fp32's) |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|")
    rows = []
    for cname, overrides in configs.items():
        runs = run_paired(demos, overrides, modes, batch_sets, args.batch_size, args.steps)
        t_base, base_losses, _ = runs["fp32"]
        base_loss = sum(base_losses) / len(base_losses)
        for mode in modes:
            times, losses, n = runs[mode]
            size = batch_size_of(mode, args.batch_size)
            row = paired_row(t_base, times, 1.0)
            samples = row["ratio"] * size / args.batch_size  # the batch-128 modes' measure
            mean_loss = sum(losses) / len(losses)
            rows.append({"config": cname, "mode": mode, "params": n, "batch_size": size,
                         "steps_per_s": 1 / statistics.median(times), "samples_ratio": samples,
                         "mean_loss": mean_loss, "fp32_mean_loss": base_loss, **row})  # fmt: skip
            print(
                f"| {cname} | {n / 1e6:.2f}M | {mode} | {size} | {1 / statistics.median(times):.2f} "
                f"| {row['ratio']:.3f}x ({row['low']:.3f}-{row['high']:.3f}) | {samples:.2f}x | "
                f"{row['faster_steps']} / {row['slower_steps']} | {row['p_value']:.2g} | "
                f"{mean_loss:.4f} ({base_loss:.4f}) |"
            )
    if args.out:
        with open(args.out, "w") as f:
            json.dump({"threads": args.threads, "torch": torch.__version__, "design": "paired",
                       "rows": rows}, f, indent=1)  # fmt: skip


if __name__ == "__main__":
    main()
