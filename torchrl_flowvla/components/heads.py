"""Velocity heads ``v_theta(x_t, t, c)``.

Every head is a plain ``nn.Module`` with one signature, so it can be wrapped in a
``TensorDictModule(head, in_keys=[("flow", "x_t"), "flow_time", "condition"],
out_keys=[("flow", "velocity")])``:

    head(x_t: [*B, *event], t: [*B], condition: [*B, D] | [*B, N, D] | None) -> [*B, *event]

``t`` is in the paper's coordinate (``t = 0`` noise, ``t = 1`` data). The MLP head takes a
condition vector; a transformer head (VLA issue) takes condition tokens through the same call.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import nn

__all__ = ["SinusoidalTimeEmbedding", "MLPVelocityHead", "TransformerVelocityHead"]


class SinusoidalTimeEmbedding(nn.Module):
    """``t`` (``[*B]``, in [0, 1]) -> ``[*B, dim]`` sin/cos features of ``scale * t``."""

    def __init__(self, dim: int, *, scale: float = 1000.0, max_period: float = 10000.0) -> None:
        super().__init__()
        if dim < 2 or dim % 2:
            raise ValueError(f"time embedding dim must be an even integer >= 2, got {dim}")
        half = dim // 2
        freqs = torch.exp(-math.log(max_period) * torch.arange(half, dtype=torch.float32) / half)
        self.register_buffer("freqs", freqs, persistent=False)
        self.scale = scale

    def forward(self, t: torch.Tensor) -> torch.Tensor:
        args = (self.scale * t).unsqueeze(-1).float() * self.freqs
        return torch.cat([torch.sin(args), torch.cos(args)], dim=-1)


class MLPVelocityHead(nn.Module):
    """MLP velocity field for small targets (the toys).

    Input: the flattened ``x_t`` (``[*B, prod(event_shape)]``), an MLP time embedding and an
    optional condition vector (``[*B, condition_dim]``), concatenated. Output ``[*B, *event]``.
    """

    def __init__(
        self,
        event_shape: Sequence[int] | int,
        *,
        condition_dim: int = 0,
        hidden_dim: int = 256,
        depth: int = 3,
        time_dim: int = 64,
        activation: type[nn.Module] = nn.SiLU,
    ) -> None:
        super().__init__()
        self.event_shape = torch.Size(
            [event_shape] if isinstance(event_shape, int) else event_shape
        )
        for name, value, low in (
            ("depth", depth, 1),
            ("hidden_dim", hidden_dim, 1),
            ("time_dim", time_dim, 2),
            ("condition_dim", condition_dim, 0),
        ):
            if isinstance(value, bool) or not isinstance(value, int) or value < low:
                raise ValueError(
                    f"MLPVelocityHead: {name} must be an integer >= {low}, got {name}={value!r}"
                )
        if len(self.event_shape) == 0 or min(self.event_shape) < 1:
            raise ValueError(
                f"MLPVelocityHead: event_shape must be non-empty with dims >= 1, got {tuple(self.event_shape)}"
            )
        self.condition_dim = condition_dim
        event_numel = self.event_shape.numel()
        self.time_embed = nn.Sequential(
            SinusoidalTimeEmbedding(time_dim), nn.Linear(time_dim, time_dim), activation()
        )
        layers: list[nn.Module] = []
        width = event_numel + time_dim + condition_dim
        for _ in range(depth):
            layers += [nn.Linear(width, hidden_dim), activation()]
            width = hidden_dim
        layers.append(nn.Linear(width, event_numel))
        self.net = nn.Sequential(*layers)

    def forward(
        self, x_t: torch.Tensor, t: torch.Tensor, condition: torch.Tensor | None = None
    ) -> torch.Tensor:
        batch = x_t.shape[: x_t.ndim - len(self.event_shape)]
        feats = [x_t.reshape(*batch, -1), self.time_embed(t).to(x_t.dtype)]
        if self.condition_dim:
            if condition is None:
                raise ValueError(
                    f"this head expects a condition of dim {self.condition_dim}, got None"
                )
            feats.append(condition.to(x_t.dtype))
        return self.net(torch.cat(feats, dim=-1)).reshape(*batch, *self.event_shape)


class TransformerVelocityHead(nn.Module):
    """Bidirectional pre-LayerNorm Transformer over ``[condition tokens, target tokens]``.

    ``x_t``: ``[*B, L, A]`` (``L`` target tokens of width ``A``: token embeddings or action
    steps); ``t``: ``[*B]``; ``condition``: tokens ``[*B, N, condition_dim]`` or a vector
    ``[*B, condition_dim]`` (one token). No causal mask. The time embedding is added to every
    target token; the velocity is read from the target positions: ``[*B, L, A]``.
    """

    def __init__(
        self,
        target_len: int,
        target_dim: int,
        *,
        condition_dim: int,
        d_model: int = 256,
        depth: int = 4,
        heads: int = 8,
        mlp_dim: int = 1024,
        dropout: float = 0.1,
    ) -> None:
        super().__init__()
        if d_model % heads:
            raise ValueError(f"d_model={d_model} must be divisible by heads={heads}")
        self.target_len, self.target_dim = target_len, target_dim
        self.in_proj = nn.Linear(target_dim, d_model)
        self.cond_proj = nn.Linear(condition_dim, d_model)
        self.pos = nn.Parameter(torch.randn(target_len, d_model) * 0.02)
        self.time_embed = nn.Sequential(
            SinusoidalTimeEmbedding(d_model),
            nn.Linear(d_model, d_model),
            nn.SiLU(),
            nn.Linear(d_model, d_model),
        )
        layer = nn.TransformerEncoderLayer(
            d_model, heads, mlp_dim, dropout, activation="gelu", batch_first=True, norm_first=True
        )
        self.blocks = nn.TransformerEncoder(layer, depth, enable_nested_tensor=False)
        self.norm = nn.LayerNorm(d_model)
        self.out_proj = nn.Linear(d_model, target_dim)

    def forward(
        self, x_t: torch.Tensor, t: torch.Tensor, condition: torch.Tensor | None = None
    ) -> torch.Tensor:
        batch = x_t.shape[:-2]
        x = x_t.reshape(-1, self.target_len, self.target_dim)
        h = self.in_proj(x) + self.pos + self.time_embed(t.reshape(-1)).to(x.dtype).unsqueeze(1)
        if condition is not None:
            c = condition.reshape(x.shape[0], -1, condition.shape[-1]).to(x.dtype)
            h = torch.cat([self.cond_proj(c), h], dim=1)
        out = self.norm(self.blocks(h)[:, -self.target_len :])
        return self.out_proj(out).reshape(*batch, self.target_len, self.target_dim)
