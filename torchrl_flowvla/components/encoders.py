"""Condition encoders: observations -> condition tokens ``[*B, N, D]``."""

from __future__ import annotations

import torch
from torch import nn

__all__ = ["ConvImageEncoder"]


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
