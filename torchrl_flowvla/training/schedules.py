"""Learning-rate schedules."""

from __future__ import annotations

import math

import torch

__all__ = ["warmup_cosine"]


def warmup_cosine(
    optimizer: torch.optim.Optimizer,
    warmup_steps: int,
    total_steps: int,
    *,
    min_lr: float = 0.0,
    final_ratio: float | None = None,
) -> torch.optim.lr_scheduler.LambdaLR:
    """Linear warmup to each group's lr over ``warmup_steps``, then cosine decay to ``min_lr``
    (the same floor for every group), or to ``final_ratio`` times each group's own peak."""
    if total_steps < 1 or not 0 <= warmup_steps <= total_steps:
        raise ValueError(
            f"need 0 <= warmup_steps <= total_steps and total_steps >= 1, got {warmup_steps}, {total_steps}"
        )
    base = [g["lr"] for g in optimizer.param_groups]

    def factor(group_lr):
        if final_ratio is not None:
            floor = float(final_ratio)
        else:
            floor = min_lr / group_lr if group_lr > 0 else 0.0

        def f(step):
            if step < warmup_steps:
                return (step + 1) / warmup_steps
            progress = (step - warmup_steps) / max(1, total_steps - warmup_steps)
            return floor + (1 - floor) * 0.5 * (1 + math.cos(math.pi * min(1.0, progress)))

        return f

    return torch.optim.lr_scheduler.LambdaLR(optimizer, [factor(lr) for lr in base])
