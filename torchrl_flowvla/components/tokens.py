"""Learned token embeddings as a continuous flow target (image-to-text).

``x1 = embed(tokens)`` (``[*B, L, d]``); each row of the table is normalised to norm ``sqrt(d)``
(unit variance per dim, matching ``x0 ~ N(0, I)``), so the flow cannot shrink the target.
Decoding reads logits ``x @ E^T / sqrt(d)``: the argmax is the nearest embedding.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

__all__ = ["TokenEmbedding"]


class TokenEmbedding(nn.Module):
    def __init__(self, vocab_size: int, dim: int) -> None:
        super().__init__()
        self.weight = nn.Parameter(torch.randn(vocab_size, dim))
        self.dim = dim

    def table(self) -> torch.Tensor:
        """``[V, d]`` rows of norm ``sqrt(d)``."""
        return F.normalize(self.weight, dim=-1) * math.sqrt(self.dim)

    def forward(self, tokens: torch.Tensor) -> torch.Tensor:
        """``[*B, L]`` long -> ``[*B, L, d]``."""
        return F.embedding(tokens, self.table())

    def logits(self, x: torch.Tensor) -> torch.Tensor:
        """``[*B, L, d]`` -> ``[*B, L, V]``."""
        return x @ self.table().T / math.sqrt(self.dim)
