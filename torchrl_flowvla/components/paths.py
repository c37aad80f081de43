"""The linear (optimal-transport) probability path, in the paper's coordinate.

``t = 0`` is noise and ``t = 1`` is data: ``x_t = t x1 + (1 - t) x0`` with ``x0 ~ N(0, I)``,
target velocity ``x1 - x0`` and clean-target estimate ``x1_hat = x_t + (1 - t) v``.
Times have shape ``[*B]`` and broadcast over the trailing event dims of ``x``.
"""

from __future__ import annotations

import torch

__all__ = ["LinearPath", "expand_time"]


def expand_time(t: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
    """Reshapes ``t`` of shape ``[*B]`` to ``[*B, 1, ..., 1]`` so it broadcasts against ``like``."""
    if t.ndim > like.ndim or t.shape != like.shape[: t.ndim]:
        raise ValueError(
            f"time t has shape {tuple(t.shape)}, which is not the batch prefix [*B] of x's shape "
            f"{tuple(like.shape)}"
        )
    return t.reshape(*t.shape, *([1] * (like.ndim - t.ndim)))


class LinearPath:
    """``x_t = t x1 + (1 - t) x0``; paper coordinate (``t = 0`` noise)."""

    @staticmethod
    def interpolate(x0: torch.Tensor, x1: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """``x_t`` for ``x0, x1`` of shape ``[*B, *event]`` and ``t`` of shape ``[*B]``."""
        t = expand_time(t, x1).to(x1.dtype)
        return t * x1 + (1 - t) * x0

    @staticmethod
    def target_velocity(x0: torch.Tensor, x1: torch.Tensor) -> torch.Tensor:
        """The conditional velocity ``x1 - x0`` (independent of ``t``)."""
        return x1 - x0

    @staticmethod
    def x1_hat(x_t: torch.Tensor, velocity: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """Clean-target estimate ``x_t + (1 - t) v``; at ``t = 0`` this is ``x0 + v``."""
        t = expand_time(t, x_t).to(x_t.dtype)
        return x_t + (1 - t) * velocity

    @staticmethod
    def x0_hat(x_t: torch.Tensor, velocity: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """Noise estimate ``x_t - t v``."""
        t = expand_time(t, x_t).to(x_t.dtype)
        return x_t - t * velocity
