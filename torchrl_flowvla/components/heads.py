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

from torchrl_flowvla._checks import is_int

__all__ = ["SinusoidalTimeEmbedding", "MLPVelocityHead", "TransformerVelocityHead", "SimVLAHead"]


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
            if not is_int(value) or value < low:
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


def _attention(q, k, v, mask: torch.Tensor, dropout_p: float) -> torch.Tensor:
    """``scaled_dot_product_attention``, except under CPU autocast. There CPU flash
    attention's bf16 backward runs about 9x its fp32 one at the head's shapes (torch 2.13: 15
    against 1.7 ms a call at the cpu preset's), which made a bf16 step 0.67-0.73x fp32. So
    under CPU autocast the attention is written out: its two matmuls in the autocast dtype
    and the masked softmax in fp32 (:func:`_cpu_autocast_attention`), with dropout through
    fp32 SDPA. Elsewhere (fp32, or CUDA autocast) the call is unchanged.
    (benchmarks/README.md, "The attention written out".)"""
    sdpa = nn.functional.scaled_dot_product_attention
    if q.device.type != "cpu" or not torch.is_autocast_enabled("cpu"):
        return sdpa(q, k, v, attn_mask=mask, dropout_p=dropout_p)
    if dropout_p == 0.0:
        return _cpu_autocast_attention(q, k, v, mask)
    with torch.autocast("cpu", enabled=False):
        return sdpa(q.float(), k.float(), v.float(), attn_mask=mask, dropout_p=dropout_p)


def _cpu_autocast_attention(q, k, v, mask: torch.Tensor) -> torch.Tensor:
    """Softmax attention under CPU autocast: ``q k^T / sqrt(d)`` and ``p v`` run in the
    autocast dtype, the masked softmax in fp32: with glibc's allocator tuned (as the Trainer
    does), a cpu-preset bf16 step 1.455x fp32 against 1.384x with fp32 SDPA here
    (benchmarks/README.md). ``mask``: bool, True = may attend; every row must allow one key
    (the head's masks do)."""
    scores = torch.matmul(q, k.transpose(-2, -1) * q.shape[-1] ** -0.5)
    scores = torch.where(mask, scores, float("-inf"))
    return torch.matmul(torch.softmax(scores, dim=-1, dtype=torch.float32), v)


class _Block(nn.Module):
    """Pre-LN transformer block with explicit keys and values, so a prefix can be cached."""

    def __init__(self, d_model: int, heads: int, mlp_dim: int, dropout: float) -> None:
        super().__init__()
        self.heads = heads
        self.norm1 = nn.LayerNorm(d_model)
        self.qkv = nn.Linear(d_model, 3 * d_model)
        self.out = nn.Linear(d_model, d_model)
        self.norm2 = nn.LayerNorm(d_model)
        self.mlp = nn.Sequential(
            nn.Linear(d_model, mlp_dim), nn.GELU(), nn.Dropout(dropout), nn.Linear(mlp_dim, d_model)
        )
        self.dropout = nn.Dropout(dropout)
        self.p = dropout

    def _split(self, x: torch.Tensor) -> torch.Tensor:  # [B, N, D] -> [B, h, N, D/h]
        return x.unflatten(-1, (self.heads, -1)).transpose(1, 2)

    def qkv_of(self, h: torch.Tensor):
        q, k, v = self.qkv(self.norm1(h)).chunk(3, dim=-1)
        return q, k, v

    def attend(self, h, q, k, v, allowed: torch.Tensor) -> torch.Tensor:
        """``allowed``: bool ``[B, 1 | Nq, Nk]`` (True = may attend). Under CPU autocast the
        attention is written out, its softmax in fp32 (see :func:`_attention`)."""
        p = self.p if self.training else 0.0
        a = _attention(self._split(q), self._split(k), self._split(v), allowed.unsqueeze(1), p)
        h = h + self.dropout(self.out(a.transpose(1, 2).flatten(-2)))
        return h + self.dropout(self.mlp(self.norm2(h)))


class SimVLAHead(nn.Module):
    """SimVLA-style action head: a pre-LN bidirectional transformer over
    ``[prefix tokens (condition + state), action+time tokens]``.

    Paper coordinate: ``t = 0`` is noise. Each action token is
    ``action_time_mlp([W x_t[h], time_embedding(t)]) + pos[h]`` (as OpenPI's
    ``action_time_mlp``). The prefix attends only to itself (padded prefix slots masked out);
    the action tokens attend to the prefix and to each other. The prefix's keys and values
    therefore do not depend on ``x_t`` or ``t``: :meth:`encode_prefix` computes them once per
    query and :meth:`cached_velocity` reuses them on every Euler step, so an extra step costs
    only the ``H`` action tokens. :meth:`velocity` runs the whole sequence (no cache); both
    agree to float precision.

    Shapes: prefix ``[B, Np, D]`` with mask ``[B, Np]`` (True = real token); ``x_t``
    ``[B, H, A]``; ``t`` ``[B]``; keys/values cache ``[B, depth, Np, D]`` each.
    """

    def __init__(
        self,
        horizon: int,
        action_dim: int,
        *,
        d_model: int = 256,
        depth: int = 4,
        heads: int = 8,
        mlp_dim: int = 1024,
        dropout: float = 0.0,
    ) -> None:
        super().__init__()
        if d_model % heads:
            raise ValueError(f"d_model={d_model} must be divisible by heads={heads}")
        self.horizon, self.action_dim, self.d_model = horizon, action_dim, d_model
        self.action_in = nn.Linear(action_dim, d_model)
        self.time_embed = SinusoidalTimeEmbedding(d_model)
        self.action_time_mlp = nn.Sequential(
            nn.Linear(2 * d_model, d_model), nn.SiLU(), nn.Linear(d_model, d_model)
        )
        self.pos = nn.Parameter(torch.randn(horizon, d_model) * 0.02)
        self.blocks = nn.ModuleList(_Block(d_model, heads, mlp_dim, dropout) for _ in range(depth))
        self.norm = nn.LayerNorm(d_model)
        self.action_out = nn.Linear(d_model, action_dim)

    def _suffix(self, x_t: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        time = self.time_embed(t).to(x_t.dtype).unsqueeze(1).expand(-1, self.horizon, -1)
        return self.action_time_mlp(torch.cat([self.action_in(x_t), time], dim=-1)) + self.pos

    @staticmethod
    def _prefix_allowed(mask: torch.Tensor) -> torch.Tensor:
        """Prefix rows attend to the real prefix tokens; a fully padded row attends to itself."""
        allowed = mask.unsqueeze(1).expand(-1, mask.shape[1], -1).clone()
        eye = torch.eye(mask.shape[1], dtype=torch.bool, device=mask.device)
        return allowed | (eye & ~mask.unsqueeze(-1))

    def encode_prefix(self, prefix: torch.Tensor, mask: torch.Tensor):
        """Runs the prefix through every block; returns its keys and values ``[B, depth, Np, D]``."""
        keys, values = [], []
        h = prefix
        allowed = self._prefix_allowed(mask)
        for block in self.blocks:
            q, k, v = block.qkv_of(h)
            keys.append(k)
            values.append(v)
            h = block.attend(h, q, k, v, allowed)
        return torch.stack(keys, 1), torch.stack(values, 1)

    def cached_velocity(self, x_t, t, keys, values, mask) -> torch.Tensor:
        """``v(x_t, t)`` ``[B, H, A]`` from the cached prefix keys/values."""
        s = self._suffix(x_t, t)
        allowed = torch.cat([mask, mask.new_ones(mask.shape[0], self.horizon)], dim=1).unsqueeze(1)
        for i, block in enumerate(self.blocks):
            q, k, v = block.qkv_of(s)
            k = torch.cat([keys[:, i], k], dim=1)
            v = torch.cat([values[:, i], v], dim=1)
            s = block.attend(s, q, k, v, allowed)
        return self.action_out(self.norm(s))

    def velocity(self, x_t, t, prefix, mask) -> torch.Tensor:
        """``v(x_t, t)`` ``[B, H, A]`` from the whole sequence, no cache (the reference)."""
        s = self._suffix(x_t, t)
        n = prefix.shape[1]
        h = torch.cat([prefix, s], dim=1)
        full = torch.cat([mask, mask.new_ones(mask.shape[0], self.horizon)], dim=1)
        allowed = full.unsqueeze(1).expand(-1, n + self.horizon, -1).clone()
        allowed[:, :n, n:] = False  # the prefix never sees the action tokens
        allowed[:, :n, :n] = self._prefix_allowed(mask)
        for block in self.blocks:
            q, k, v = block.qkv_of(h)
            h = block.attend(h, q, k, v, allowed)
        return self.action_out(self.norm(h[:, n:]))

    def forward(self, x_t, t, prefix, mask) -> torch.Tensor:
        return self.velocity(x_t, t, prefix, mask)
