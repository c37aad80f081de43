"""A roofline of the cpu preset's training step on this CPU, measured side by side in one run.

1. **The machine's measured peak**, at each thread count of ``threads``: fp32 GEMM of the
   policy's own linear shapes (its largest token matmul), an fp32 conv of its camera
   encoder's first conv, bf16 GEMM (AMX where the CPU has it) and memory bandwidth (a large
   tensor copy).
2. **The step's work**: FLOPs of forward plus backward (torch's ``flop_registry``, as
   ``FlopCounterMode`` counts: matmuls, convs, attention), plus AdamW's and the EMA's (12 and 3 FLOPs a parameter); bytes moved, estimated
   as every aten op's input and output bytes (an upper bound: no cache reuse); the step's
   median time, the achieved GFLOP/s and its share of the fp32 GEMM peak at the same
   thread count.
3. **Where the time goes**: ``torch.profiler`` over ``steps`` steps with a region per part
   (data, camera encoders, word and state encoders, head, loss, backward, optimizer, EMA),
   each region's wall share, the top operators by self time, and the time in no kernel
   at all (Python and dispatch: the step's wall time minus every operator's self time).

    python benchmarks/roofline.py data=/tmp/demos_s2 threads=[1,2] steps=30
"""

from __future__ import annotations

import collections
import statistics
import time

import torch
from torch.profiler import ProfilerActivity, profile, record_function
from torch.utils._python_dispatch import TorchDispatchMode
from torch.utils.flop_counter import flop_registry

from torchrl_flowvla.cli import REQUIRED, script_options
from torchrl_flowvla.components.encoders import WordTokenizer
from torchrl_flowvla.data.tabletop_dataset import TabletopDemos
from torchrl_flowvla.policies import FlowVLAConfig, FlowVLAPolicy

ADAMW_FLOPS, EMA_FLOPS = 12, 3  # per parameter and step


def best_time(fn, reps: int, warmup: int = 3) -> float:
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(reps):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


def peaks(threads: int, gemm: tuple[int, int, int], conv: dict) -> dict:
    torch.set_num_threads(threads)
    m, k, n = gemm
    a, b = torch.randn(m, k), torch.randn(k, n)
    fp32 = 2 * m * k * n / best_time(lambda: a @ b, 50) / 1e9
    big = 1024  # a square GEMM: the machine's own best case
    x, y = torch.randn(big, big), torch.randn(big, big)
    square = 2 * big**3 / best_time(lambda: x @ y, 10) / 1e9
    xb, yb = x.bfloat16(), y.bfloat16()
    bf16 = 2 * big**3 / best_time(lambda: xb @ yb, 10) / 1e9
    layer = torch.nn.Conv2d(conv["in"], conv["out"], conv["k"], stride=conv["stride"],
                            padding=conv["padding"])  # fmt: skip
    image = torch.randn(*conv["input"])
    with torch.no_grad():
        out = layer(image)
    conv_flops = 2 * out.numel() * conv["in"] * conv["k"] ** 2
    with torch.no_grad():
        conv_gflops = conv_flops / best_time(lambda: layer(image), 20) / 1e9
    src = torch.empty(64 * 2**20 // 4)  # 64 MiB
    dst = torch.empty_like(src)
    bandwidth = 2 * src.numel() * 4 / best_time(lambda: dst.copy_(src), 10) / 1e9
    return {"threads": threads, "gemm_policy_gflops": fp32, "gemm_square_gflops": square,
            "gemm_bf16_gflops": bf16, "conv_gflops": conv_gflops, "copy_gbs": bandwidth}  # fmt: skip


class WorkCounter(TorchDispatchMode):
    """Sums every aten op's FLOPs (torch's own formulas: ``flop_registry``, as
    ``FlopCounterMode`` counts them, without its module tracker, which TensorDict modules
    trip) and the bytes of its tensor inputs and outputs."""

    def __init__(self):
        super().__init__()
        self.flops, self.bytes = 0, 0

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        out = func(*args, **kwargs)
        formula = flop_registry.get(func._overloadpacket)
        if formula is not None:
            self.flops += formula(*args, **kwargs, out_val=out)
        for t in torch.utils._pytree.tree_leaves((args, kwargs, out)):
            if isinstance(t, torch.Tensor):
                self.bytes += t.numel() * t.element_size()
        return out


def main() -> None:
    args = script_options({"data": REQUIRED, "threads": [1, 2], "steps": 30, "batch": 64},
                          __doc__)  # fmt: skip
    demos = TabletopDemos(args.data)
    vocab = WordTokenizer.build_vocab(list(demos.manifest["instructions"].values()))
    torch.manual_seed(0)
    policy = FlowVLAPolicy(FlowVLAConfig(vocab=vocab), norm_stats=demos.norm_stats)
    loss = policy.loss_module(generator=torch.Generator().manual_seed(0))
    opt = torch.optim.AdamW(policy.parameters(), lr=1e-3, weight_decay=1e-10, foreach=True)
    ema = torch.optim.swa_utils.AveragedModel(
        policy, multi_avg_fn=torch.optim.swa_utils.get_ema_multi_avg_fn(0.999)
    )
    loader = demos.chunk_loader(policy.config.H, args.batch, seed=0)
    n_params = sum(p.numel() for p in policy.parameters())

    # the shapes the peaks are measured at: the head's widest matmul, the first camera conv
    shapes = {}

    def grab(name):
        def hook(module, inputs, output):
            shapes.setdefault(name, (module, tuple(inputs[0].shape)))

        return hook

    hooks = []
    for name, module in policy.named_modules():
        if isinstance(module, torch.nn.Linear | torch.nn.Conv2d):
            hooks.append(module.register_forward_hook(grab(name)))
    batch = loader.sample()
    loss(batch)["loss_flow"].backward()
    opt.zero_grad(set_to_none=True)
    for h in hooks:
        h.remove()
    linears = [(m, s) for m, s in shapes.values() if isinstance(m, torch.nn.Linear)]
    lin, lin_shape = max(linears, key=lambda ms: ms[0].in_features * ms[0].out_features)
    rows = int(torch.tensor(lin_shape[:-1]).prod())
    conv, conv_shape = next((m, s) for m, s in shapes.values() if isinstance(m, torch.nn.Conv2d))
    conv_spec = {"in": conv.in_channels, "out": conv.out_channels, "k": conv.kernel_size[0],
                 "stride": conv.stride[0], "padding": conv.padding[0], "input": conv_shape}  # fmt: skip

    def step(b):
        out = loss(b)
        out["loss_flow"].backward()
        opt.step()
        opt.zero_grad(set_to_none=True)
        ema.update_parameters(policy)

    # -- the step's work: FLOPs and bytes of forward + backward, analytic optimizer + EMA
    counter = WorkCounter()
    with counter:
        out = loss(batch)
        out["loss_flow"].backward()
    opt.zero_grad(set_to_none=True)
    fwd_bwd_flops = counter.flops
    step_flops = fwd_bwd_flops + (ADAMW_FLOPS + EMA_FLOPS) * n_params
    step_bytes = counter.bytes + (4 * 4 + 2 * 4) * n_params  # AdamW: p, g, m, v; EMA

    batches = [loader.sample() for _ in range(args.steps)]
    print(f"cpu preset: {n_params / 1e6:.2f}M parameters, batch {args.batch}; "
          f"{step_flops / 1e9:.2f} GFLOP and ~{step_bytes / 1e9:.2f} GB per step "
          f"(fwd+bwd {fwd_bwd_flops / 1e9:.2f} GFLOP by torch's flop formulas)")  # fmt: skip
    print("| threads | step ms (median) | steps/s | achieved GFLOP/s | fp32 GEMM peak "
          "(policy shape / 1024^2) | % of peak | bf16 GEMM | conv | copy GB/s | "
          "achieved GB/s |")  # fmt: skip
    print("|---|---|---|---|---|---|---|---|---|---|")
    for threads in args.threads:
        peak = peaks(threads, (rows, lin.in_features, lin.out_features), conv_spec)
        torch.set_num_threads(threads)
        for b in batches[:3]:
            step(b)
        times = []
        for b in batches:
            t0 = time.perf_counter()
            step(b)
            times.append(time.perf_counter() - t0)
        t = statistics.median(times)
        achieved = step_flops / t / 1e9
        print(f"| {threads} | {1000 * t:.1f} | {1 / t:.2f} | {achieved:.1f} | "
              f"{peak['gemm_policy_gflops']:.1f} / {peak['gemm_square_gflops']:.1f} | "
              f"{100 * achieved / peak['gemm_square_gflops']:.1f} | "
              f"{peak['gemm_bf16_gflops']:.1f} | {peak['conv_gflops']:.1f} | "
              f"{peak['copy_gbs']:.1f} | {step_bytes / t / 1e9:.1f} |")  # fmt: skip

    # -- where the time goes (at the last thread count)
    parts = {f"camera_{k}": cam for k, cam in policy.encoder.cameras.items()}
    parts |= {"language": policy.encoder.language, "state": policy.encoder.state}
    # the head runs through its velocity() method, not __call__: time its submodules
    parts |= {f"head.{k}": child for k, child in policy.head.named_children()}
    handles = []
    for name, module in parts.items():
        if module is None:
            continue
        ctx = {}

        def pre(_m, _i, name=name, ctx=ctx):
            ctx["r"] = record_function(f"part::{name}")
            ctx["r"].__enter__()

        def post(_m, _i, _o, ctx=ctx):
            ctx["r"].__exit__(None, None, None)

        handles += [module.register_forward_pre_hook(pre), module.register_forward_hook(post)]
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        wall0 = time.perf_counter()
        for _ in range(min(10, args.steps)):
            with record_function("part::data"):
                b = loader.sample()
            with record_function("part::loss_forward"):
                out = loss(b)
            with record_function("part::backward"):
                out["loss_flow"].backward()
            with record_function("part::optimizer"):
                opt.step()
                opt.zero_grad(set_to_none=True)
            with record_function("part::ema"):
                ema.update_parameters(policy)
        wall = time.perf_counter() - wall0
    for h in handles:
        h.remove()
    events = prof.key_averages()
    regions = {e.key: e.cpu_time_total for e in events if e.key.startswith("part::")}
    kernels = [e for e in events if not e.key.startswith("part::")]
    in_ops = sum(e.self_cpu_time_total for e in kernels) / 1e6
    print(f"\nwhere the time goes ({args.threads[-1]} threads, {min(10, args.steps)} steps "
          f"with data, {1000 * wall / min(10, args.steps):.1f} ms a step):")  # fmt: skip
    for key, us in sorted(regions.items(), key=lambda kv: -kv[1]):
        print(f"  {key[6:]:<14} {100 * us / 1e6 / wall:5.1f}% of the wall time")
    encoders = sum(
        us
        for k, us in regions.items()
        if k.startswith(("part::camera_", "part::language", "part::state"))
    )
    head = regions.get("part::loss_forward", 0.0) - encoders
    print(
        f"  head blocks and loss math (loss_forward less the encoders) {100 * head / 1e6 / wall:5.1f}%"
    )
    print(f"  in no operator (Python, dispatch, hooks): {100 * max(0.0, 1 - in_ops / wall):.1f}%")
    top = collections.Counter({e.key: e.self_cpu_time_total for e in kernels}).most_common(12)
    print("  top operators by self time:")
    for key, us in top:
        print(f"    {key:<40} {100 * us / 1e6 / wall:5.1f}%")


if __name__ == "__main__":
    main()
