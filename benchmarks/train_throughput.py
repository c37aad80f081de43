"""Trainer throughput on the cpu-preset FlowVLAPolicy, against a plain PyTorch loop.

Measured side by side in one run (these machines are noisy, so compare the ratios):

- ``plain``: a bare loop with the same model, the same batches (drawn before the clock, so
  it pays no loading) and the same AdamW: ``loss(batch).backward(); clip; step``;
- ``trainer, prefetch on``: :class:`~torchrl_flowvla.training.Trainer` drawing from the
  chunk loader in a background thread (warmup-cosine, clipping and EMA included);
- ``trainer, prefetch off``: the same, drawing each batch in the loop;
- ``loader``: the chunk loader alone (its share of a step without prefetch).

    python benchmarks/train_throughput.py data=/tmp/demos steps=60
"""

from __future__ import annotations

import time

import torch

from torchrl_flowvla.cli import REQUIRED, script_options
from torchrl_flowvla.components.encoders import WordTokenizer
from torchrl_flowvla.data.tabletop_dataset import TabletopDemos
from torchrl_flowvla.policies import FlowVLAConfig, FlowVLAPolicy
from torchrl_flowvla.training.config import TrainerConfig
from torchrl_flowvla.training.trainer import Trainer


def build(demos: TabletopDemos, seed: int = 0):
    vocab = WordTokenizer.build_vocab(list(demos.manifest["instructions"].values()))
    torch.manual_seed(seed)
    policy = FlowVLAPolicy(FlowVLAConfig(vocab=vocab), norm_stats=demos.norm_stats)
    return policy, policy.loss_module()


def plain_loop(demos, batches, steps) -> float:
    policy, loss = build(demos)
    opt = torch.optim.AdamW(policy.parameters(), lr=3e-4, betas=(0.9, 0.95), weight_decay=1e-10)
    for batch in batches[:3]:  # warm-up, as the trainer's first steps
        loss(batch)["loss_flow"].backward()
    start = time.perf_counter()
    for i in range(steps):
        opt.zero_grad(set_to_none=True)
        loss(batches[i % len(batches)])["loss_flow"].backward()
        torch.nn.utils.clip_grad_norm_(policy.parameters(), 1.0)
        opt.step()
    return steps / (time.perf_counter() - start)


class Timed:
    """A chunk loader that records how long each draw took."""

    def __init__(self, loader):
        self.loader, self.seconds = loader, 0.0

    def sample(self):
        start = time.perf_counter()
        batch = self.loader.sample()
        self.seconds += time.perf_counter() - start
        return batch

    def state_dict(self):
        return self.loader.state_dict()

    def load_state_dict(self, state):
        self.loader.load_state_dict(state)


def trainer_loop(demos, batch_size, steps, prefetch) -> tuple[float, float]:
    policy, loss = build(demos)
    source = Timed(demos.chunk_loader(policy.config.H, batch_size, seed=0))
    cfg = TrainerConfig(steps=steps + 3, lr=3e-4, final_lr=3e-5, warmup_steps=3, log_every=10**6)
    trainer = Trainer(
        loss, policy.parameters(), source, cfg, model=policy, prefetch=prefetch, progress=False
    )
    trainer.fit(stop_after=3)  # warm-up
    source.seconds = 0.0
    start = time.perf_counter()
    trainer.fit()
    elapsed = time.perf_counter() - start
    return steps / elapsed, source.seconds / elapsed


def main() -> None:
    # data: a tabletop demo dataset
    args = script_options({"data": REQUIRED, "steps": 60, "batch_size": 64}, __doc__)
    if args.steps < 10:
        raise SystemExit(f"steps must be >= 10, got {args.steps}")
    demos = TabletopDemos(args.data)
    loader = demos.chunk_loader(10, args.batch_size, seed=1)
    batches = [loader.sample() for _ in range(8)]
    start = time.perf_counter()
    for _ in range(20):
        loader.sample()
    load_ms = (time.perf_counter() - start) / 20 * 1e3
    plain = plain_loop(demos, batches, args.steps)
    on, share_on = trainer_loop(demos, args.batch_size, args.steps, prefetch=True)
    off, share_off = trainer_loop(demos, args.batch_size, args.steps, prefetch=False)
    plain2 = plain_loop(demos, batches, args.steps)  # the plain loop again: the machine's drift
    plain_mean = (plain + plain2) / 2
    b = args.batch_size
    print(f"batch {b}, {args.steps} steps each, torch threads {torch.get_num_threads()}")
    print(f"{'measure':30s} {'steps/s':>8s} {'samples/s':>10s}  ratio")
    for name, rate in (("plain loop (run 1)", plain), ("plain loop (run 2)", plain2)):
        print(f"{name:30s} {rate:8.2f} {rate * b:10.0f}")
    print(f"{'trainer, prefetch on':30s} {on:8.2f} {on * b:10.0f}  {on / plain_mean:.2f} of plain")
    print(
        f"{'trainer, prefetch off':30s} {off:8.2f} {off * b:10.0f}  {off / plain_mean:.2f} of plain"
    )
    print(
        f"loader alone: {load_ms:.1f} ms per batch = {load_ms * off / 1e3:.0%} of a step without "
        f"prefetch (measured in the loop: {share_off:.0%}); with prefetch the draw runs beside "
        f"the step ({share_on:.0%} of the wall time, overlapped)"
    )


if __name__ == "__main__":
    main()
