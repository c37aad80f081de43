"""The 8-mode ring toy of the paper's Section 3 (Figure 1).

The target ``x1`` (``[N, 2]``) is an isotropic Gaussian mixture with ``n_modes`` equal-weight
modes on a circle of radius ``radius`` and per-dimension std ``std``. Three conditions:

- ``"none"``: one condition value; ``x1 | c`` is the whole ring.
- ``"group"``: adjacent two-mode groups (modes ``2g`` and ``2g + 1``); ``n_modes / 2`` values.
- ``"mode"``: the exact mode identity; ``n_modes`` values.
"""

from __future__ import annotations

import math

import torch
from tensordict import TensorDict

__all__ = ["RING_CONDITIONS", "RingToy"]

RING_CONDITIONS = ("none", "group", "mode")


class RingToy:
    """A ring mixture under one condition. ``weights`` is ``[C, K]``: ``p(mode | c)``."""

    def __init__(self, condition: str, *, n_modes: int = 8, radius: float = 4.0, std: float = 0.5):
        if condition not in RING_CONDITIONS:
            raise ValueError(
                f"unknown ring condition {condition!r}; known: {list(RING_CONDITIONS)}"
            )
        if n_modes < 2 or n_modes % 2:
            raise ValueError(f"n_modes must be an even integer >= 2, got n_modes={n_modes!r}")
        if not radius > 0:
            raise ValueError(f"radius must be > 0, got radius={radius!r}")
        if not std > 0:
            raise ValueError(f"std must be > 0, got std={std!r}")
        self.condition, self.n_modes, self.radius, self.std = (
            condition,
            n_modes,
            float(radius),
            float(std),
        )
        angles = 2 * math.pi * torch.arange(n_modes, dtype=torch.float64) / n_modes
        self.means = self.radius * torch.stack([torch.cos(angles), torch.sin(angles)], dim=-1)
        if condition == "none":
            self.mode_to_condition = torch.zeros(n_modes, dtype=torch.long)
        elif condition == "group":
            self.mode_to_condition = torch.arange(n_modes) // 2
        else:
            self.mode_to_condition = torch.arange(n_modes)
        self.n_conditions = int(self.mode_to_condition.max()) + 1
        onehot = torch.nn.functional.one_hot(self.mode_to_condition, self.n_conditions).double()
        self.weights = (onehot / onehot.sum(0)).T.contiguous()  # [C, K]
        self.condition_probs = onehot.sum(0) / n_modes  # [C]

    def sample(self, n: int, *, generator: torch.Generator | None = None) -> TensorDict:
        """``n`` draws: ``{"mode": [n], "condition_id": [n], "action": [n, 2]}`` (float32)."""
        mode = torch.randint(self.n_modes, (n,), generator=generator)
        noise = torch.randn(n, 2, generator=generator, dtype=torch.float64)
        x1 = self.means[mode] + self.std * noise
        return TensorDict(
            {"mode": mode, "condition_id": self.mode_to_condition[mode], "action": x1.float()},
            batch_size=[n],
        )

    def sample_given(self, condition_id: torch.Tensor, *, generator: torch.Generator | None = None):
        """Draws ``x1 | c`` for each entry of ``condition_id`` (``[n]``); returns ``[n, 2]``."""
        mode = torch.multinomial(self.weights[condition_id], 1, generator=generator).squeeze(-1)
        noise = torch.randn(len(condition_id), 2, generator=generator, dtype=torch.float64)
        return (self.means[mode] + self.std * noise).float()
