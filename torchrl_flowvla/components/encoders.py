"""Condition encoders: observations -> condition tokens ``[*B, N, D]``."""

from __future__ import annotations

import math
import re
from collections.abc import Sequence

import torch
from torch import nn

__all__ = ["ConvImageEncoder", "CameraEncoder", "WordTokenizer", "LanguageEncoder", "StateEncoder"]


class ConvImageEncoder(nn.Module):
    """A small CNN: uint8 image ``[B, C, H, W]`` -> tokens ``[B, (H/2^n)(W/2^n), d_model]``.

    ``n_down`` stride-2 convolutions with widths ``width * 2^i`` (capped at ``4 * width``),
    then a 1x1 projection to ``d_model`` and a learned position embedding per token.
    ``width`` is the knob of the paper's encoder-scale ablation.
    """

    def __init__(
        self,
        in_channels: int,
        width: int,
        d_model: int,
        *,
        image_size: int = 128,
        n_down: int = 4,
    ) -> None:
        super().__init__()
        if width < 1 or n_down < 1:
            raise ValueError(f"width and n_down must be >= 1, got width={width}, n_down={n_down}")
        if image_size % (2**n_down):
            raise ValueError(f"image_size {image_size} is not divisible by 2^{n_down}")
        layers, c = [], in_channels
        for i in range(n_down):
            out = width * min(2**i, 4)
            layers += [nn.Conv2d(c, out, 3, stride=2, padding=1), nn.GroupNorm(1, out), nn.SiLU()]
            c = out
        self.features = nn.Sequential(*layers)
        self.proj = nn.Conv2d(c, d_model, 1)
        side = image_size // 2**n_down
        self.pos = nn.Parameter(torch.randn(side * side, d_model) * 0.02)

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        x = image.float() / 255.0 if image.dtype == torch.uint8 else image.float()
        tokens = self.proj(self.features(x)).flatten(2).transpose(1, 2)  # [B, N, d]
        return tokens + self.pos


def _groups(channels: int) -> int:
    return next(g for g in (8, 4, 2, 1) if channels % g == 0)


class CameraEncoder(nn.Module):
    """One camera: uint8 image ``[B, 3, S, S]`` -> ``tokens`` condition tokens ``[B, N, D]``.

    Stride-2 convolutions with GroupNorm and SiLU (widths ``width, 2 width, 2 width, ...``)
    until the feature map is ``sqrt(tokens)`` on a side (then adaptive average pooling to
    exactly that grid), a linear projection to ``d_model`` and a learned position
    embedding. No torchvision.
    """

    def __init__(self, image_size: int, d_model: int, *, width: int = 16, tokens: int = 16):
        super().__init__()
        side = math.isqrt(tokens)
        if tokens < 1 or side * side != tokens:
            raise ValueError(f"tokens must be a perfect square >= 1, got tokens={tokens}")
        if width < 1 or d_model < 1:
            raise ValueError(f"width and d_model must be >= 1, got {width}, {d_model}")
        if image_size < side:
            raise ValueError(f"image_size {image_size} is smaller than the token grid {side}")
        layers, c, size = [], 3, image_size
        while size // 2 >= side and len(layers) < 5 * 3:
            out = width * (1 if not layers else 2)
            layers += [nn.Conv2d(c, out, 3, stride=2, padding=1), nn.GroupNorm(_groups(out), out)]
            layers.append(nn.SiLU())
            c, size = out, (size + 1) // 2
        self.features = nn.Sequential(*layers) if layers else nn.Identity()
        self.pool = nn.AdaptiveAvgPool2d(side)
        self.proj = nn.Linear(c, d_model)
        self.pos = nn.Parameter(torch.randn(tokens, d_model) * 0.02)

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        x = image.float() / 255.0 if image.dtype == torch.uint8 else image.float()
        x = self.pool(self.features(x * 2.0 - 1.0))  # [B, C, side, side]
        return self.proj(x.flatten(2).transpose(1, 2)) + self.pos


class WordTokenizer:
    """Word-level tokenizer built from the training instructions.

    Lower-cases, splits punctuation off words; ids ``0`` = PAD, ``1`` = UNK (an unknown word
    never crashes), then the vocabulary in order. ``encode`` returns ids ``[B, L]`` and a
    validity mask ``[B, L]`` (True = a real token).
    """

    PAD, UNK = 0, 1
    _pattern = re.compile(r"[a-z0-9]+|[^\sa-z0-9]")

    def __init__(self, vocab: Sequence[str]):
        vocab = list(vocab)
        if len(set(vocab)) != len(vocab):
            raise ValueError("vocab holds duplicate words")
        self.vocab = vocab
        self.index = {w: i + 2 for i, w in enumerate(vocab)}

    @classmethod
    def split(cls, text: str) -> list[str]:
        return cls._pattern.findall(str(text).lower())

    @classmethod
    def build_vocab(cls, instructions: Sequence[str]) -> tuple[str, ...]:
        """The sorted set of words in ``instructions``."""
        return tuple(sorted({w for text in instructions for w in cls.split(text)}))

    def __len__(self) -> int:
        return len(self.vocab) + 2

    def encode(self, texts: Sequence[str], max_len: int) -> tuple[torch.Tensor, torch.Tensor]:
        ids = torch.zeros(len(texts), max_len, dtype=torch.long)
        for row, text in enumerate(texts):
            words = [self.index.get(w, self.UNK) for w in self.split(text)][:max_len]
            ids[row, : len(words)] = torch.tensor(words, dtype=torch.long)
        return ids, ids != self.PAD


class LanguageEncoder(nn.Module):
    """Token ids ``[B, L]`` and mask ``[B, L]`` -> language tokens ``[B, L, D]``: a learned
    embedding plus position, then ``layers`` (0-2) pre-LN transformer layers that ignore PAD."""

    def __init__(
        self, vocab_size: int, d_model: int, *, max_len: int, layers: int = 1, heads: int = 4
    ):
        super().__init__()
        self.embed = nn.Embedding(vocab_size, d_model, padding_idx=WordTokenizer.PAD)
        self.pos = nn.Parameter(torch.randn(max_len, d_model) * 0.02)
        self.layers = nn.ModuleList(
            nn.TransformerEncoderLayer(
                d_model, heads, 4 * d_model, 0.0, batch_first=True, norm_first=True
            )
            for _ in range(layers)
        )

    def forward(self, ids: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        h = self.embed(ids) + self.pos[: ids.shape[1]]
        pad = ~mask
        safe = pad.clone()
        safe[:, 0] = False  # an empty instruction still attends to one slot (no NaN rows)
        for layer in self.layers:
            h = layer(h, src_key_padding_mask=safe)
        return h


class StateEncoder(nn.Module):
    """Normalized proprioception ``[B, state_dim]`` -> one token ``[B, 1, D]``."""

    def __init__(self, state_dim: int, d_model: int):
        super().__init__()
        self.net = nn.Sequential(
            nn.Linear(state_dim, d_model), nn.SiLU(), nn.Linear(d_model, d_model)
        )

    def forward(self, state: torch.Tensor) -> torch.Tensor:
        return self.net(state.float()).unsqueeze(-2)
