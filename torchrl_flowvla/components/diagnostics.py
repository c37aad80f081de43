"""Velocity-loss diagnostics, in the paper's coordinate (``t = 0`` noise, ``t = 1`` data).

- :func:`velocity_profile`: the learned fixed-time v-MSE on held-out data, summed over the
  (supervised) target dims and averaged over samples.
- :func:`gaussian_mixture_velocity_loss`: the oracle irreducible velocity loss
  ``R_v(t, c) = E Tr Var(x1 | x_t, c) / (1 - t)^2`` of isotropic Gaussian mixtures, in closed
  form per ``x_t`` and averaged over ``x_t`` by Monte Carlo. At ``t = 0`` it equals
  ``Tr Var(x1 | c)`` exactly.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDictBase

from torchrl_flowvla.components.losses import FlowMatchingLoss

__all__ = [
    "velocity_profile",
    "mixture_trace_variance",
    "mixture_velocity_variance",
    "gaussian_mixture_velocity_loss",
    "check_t_grid",
]


def check_t_grid(t_grid, dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """A flat, non-empty grid of finite times inside ``[0, 1]`` (paper coordinate), ``[T]``."""
    try:
        grid = torch.as_tensor(t_grid, dtype=dtype).flatten()
    except (TypeError, ValueError, RuntimeError):
        raise TypeError(f"t_grid must be a sequence or tensor of numbers, got {t_grid!r}") from None
    if grid.numel() == 0 or not torch.isfinite(grid).all() or (grid < 0).any() or (grid > 1).any():
        raise ValueError(f"t_grid must be non-empty, finite and inside [0, 1], got {grid.tolist()}")
    return grid


@torch.no_grad()
def velocity_profile(
    model: FlowMatchingLoss,
    data: TensorDictBase,
    t_grid: Sequence[float] | torch.Tensor,
    *,
    batch_size: int = 1024,
    generator: torch.Generator | None = None,
) -> dict[str, torch.Tensor]:
    """Fixed-time v-MSE of a trained flow on held-out ``data`` (batch dims ``[N]``).

    ``model`` is the :class:`FlowMatchingLoss` the flow was trained with: it knows the network,
    the keys and the masks. For each ``t`` in ``t_grid`` the error
    ``sum_dims w * (v(x_t, t, c) - (x1 - x0))^2`` is averaged over the ``N`` samples. One noise
    draw ``x0`` per sample is shared across the grid (common random numbers), and the model is
    put in eval mode for the call.

    Returns ``{"t": [T], "v_mse": [T], "sem": [T]}`` (``sem``: standard error over samples).
    """
    if data.batch_dims != 1:
        raise ValueError(
            f"data must have one batch dim [N], got batch_size={tuple(data.batch_size)}"
        )
    t_grid = check_t_grid(t_grid, torch.float32)
    was_training = model.training
    model.eval()
    try:
        per_sample = []  # [N_chunk, T] per chunk
        for start in range(0, data.shape[0], batch_size):
            chunk = model.prepare(data[start : start + batch_size])
            x1 = chunk.get(model.tensor_keys.target)
            x0 = torch.randn(x1.shape, generator=generator, dtype=x1.dtype).to(x1.device)
            cols = []
            for t in t_grid.tolist():
                tt = torch.full(chunk.batch_size, t, dtype=x1.dtype, device=x1.device)
                se, _ = model.squared_error(chunk, model.predict(chunk, tt, x0))
                cols.append(se.reshape(se.shape[0], -1).sum(-1))
            per_sample.append(torch.stack(cols, dim=-1))
    finally:
        model.train(was_training)
    errors = torch.cat(per_sample).double()
    n = errors.shape[0]
    sem = errors.std(0) / n**0.5 if n > 1 else torch.zeros(errors.shape[1], dtype=errors.dtype)
    return {"t": t_grid, "v_mse": errors.mean(0).float(), "sem": sem.float()}


def _check_mixture(means: torch.Tensor, std: float, weights: torch.Tensor) -> None:
    if means.ndim != 2:
        raise ValueError(f"means must be [K, d], got shape {tuple(means.shape)}")
    if not float(std) > 0:
        raise ValueError(f"std must be > 0, got std={std!r}")
    if weights.shape[-1] != means.shape[0]:
        raise ValueError(f"weights {tuple(weights.shape)} do not match {means.shape[0]} components")
    if (weights < 0).any() or not torch.allclose(
        weights.sum(-1), torch.ones((), dtype=weights.dtype)
    ):
        raise ValueError("mixture weights must be >= 0 and sum to 1 along the last dim")


def mixture_trace_variance(means: torch.Tensor, std: float, weights: torch.Tensor) -> torch.Tensor:
    """``Tr Var(x1)`` of ``sum_k w_k N(mu_k, std^2 I)``: ``d std^2 + sum_k w_k |mu_k - mu_bar|^2``.

    ``weights`` is ``[K]`` or ``[C, K]`` (one mixture per condition); returns ``[]`` or ``[C]``.
    """
    means = means.double()
    weights = torch.as_tensor(weights, dtype=torch.float64)
    _check_mixture(means, std, weights)
    mu_bar = weights @ means  # [..., d]
    spread = (weights * ((means - mu_bar.unsqueeze(-2)) ** 2).sum(-1)).sum(-1)
    return means.shape[1] * float(std) ** 2 + spread


def gaussian_mixture_velocity_loss(
    t_grid: Sequence[float] | torch.Tensor,
    means: torch.Tensor,
    std: float,
    weights: torch.Tensor,
    *,
    condition_probs: torch.Tensor | None = None,
    n_mc: int = 4096,
    generator: torch.Generator | None = None,
    per_condition: bool = False,
) -> torch.Tensor:
    """Oracle ``R_v(t, c)`` for ``x1 | c ~ sum_k w_{c,k} N(mu_k, std^2 I)``, paper coordinate.

    With ``sigma_t^2 = t^2 std^2 + (1 - t)^2`` and the component posterior
    ``p(k | x_t, c) = softmax_k[log w_{c,k} - |x_t - t mu_k|^2 / (2 sigma_t^2)]``,
    ``Tr Var(x1 | x_t, c) / (1 - t)^2 = d std^2 / sigma_t^2
    + (1 - t)^2 / sigma_t^4 * sum_k p(k | x_t, c) |mu_k - mu_bar(x_t)|^2``
    (exact, finite at ``t = 1``), averaged over ``n_mc`` draws of ``x_t`` per condition.

    Args:
        t_grid: times in [0, 1], ``[T]``.
        means: component means ``[K, d]``, shared by all conditions.
        std: per-dimension std of every component.
        weights: ``[K]`` (one condition) or ``[C, K]``: the mixture weights given each condition.

    Keyword Args:
        condition_probs: ``p(c)``, ``[C]``; uniform when None.
        n_mc: Monte Carlo draws of ``x_t`` per condition and time (not used at ``t = 0``,
            where the posterior is the prior and the value is exact).
        per_condition: return ``[C, T]`` instead of the ``p(c)``-average ``[T]``.
    """
    means = torch.as_tensor(means, dtype=torch.float64)
    weights = torch.as_tensor(weights, dtype=torch.float64)
    if weights.ndim == 1:
        weights = weights.unsqueeze(0)
    _check_mixture(means, std, weights)
    if int(n_mc) < 1:
        raise ValueError(f"n_mc must be >= 1, got n_mc={n_mc!r}")
    n_cond = weights.shape[0]
    d = means.shape[1]
    s2 = float(std) ** 2
    t_grid = check_t_grid(t_grid, torch.float64)
    if condition_probs is None:
        condition_probs = torch.full((n_cond,), 1.0 / n_cond, dtype=torch.float64)
    condition_probs = torch.as_tensor(condition_probs, dtype=torch.float64)
    if condition_probs.shape != (n_cond,) or not torch.isclose(
        condition_probs.sum(), torch.ones((), dtype=torch.float64)
    ):
        raise ValueError(
            f"condition_probs must be [{n_cond}] and sum to 1, got {condition_probs.tolist()}"
        )

    out = torch.empty(n_cond, t_grid.numel(), dtype=torch.float64)
    at_zero = mixture_trace_variance(means, std, weights)  # [C]
    for j, t in enumerate(t_grid.tolist()):
        if t == 0.0:
            out[:, j] = at_zero
            continue
        # x_t | c: pick k ~ w_c, then x_t ~ N(t mu_k, sigma_t^2 I).
        sigma_t = (t * t * s2 + (1 - t) ** 2) ** 0.5
        k = torch.multinomial(weights, int(n_mc), replacement=True, generator=generator)  # [C, M]
        eps = torch.randn(n_cond, int(n_mc), d, generator=generator, dtype=torch.float64)
        x_t = t * means[k] + sigma_t * eps  # [C, M, d]
        for c in range(n_cond):
            out[c, j] = mixture_velocity_variance(x_t[c], t, means, std, weights[c]).mean()
    return out if per_condition else condition_probs @ out


def mixture_velocity_variance(
    x_t: torch.Tensor, t: float, means: torch.Tensor, std: float, weights: torch.Tensor
) -> torch.Tensor:
    """``Tr Var(x1 - x0 | x_t) = Tr Var(x1 | x_t) / (1 - t)^2`` per point, closed form.

    ``x_t``: ``[M, d]``; ``weights``: ``[K]``. Uses ``sigma_t^2 = t^2 std^2 + (1 - t)^2`` and
    ``d std^2 / sigma_t^2 + (1 - t)^2 / sigma_t^4 * sum_k p(k | x_t) |mu_k - mu_bar(x_t)|^2``.
    """
    means = torch.as_tensor(means, dtype=torch.float64)
    weights = torch.as_tensor(weights, dtype=torch.float64)
    x_t = torch.as_tensor(x_t, dtype=torch.float64)
    var_t = t * t * float(std) ** 2 + (1 - t) ** 2
    sq = ((x_t.unsqueeze(-2) - t * means) ** 2).sum(-1)  # [M, K]
    post = torch.softmax(torch.log(weights) - sq / (2 * var_t), dim=-1)  # -inf outside support
    mu_bar = post @ means  # [M, d]
    spread = (post * ((means - mu_bar.unsqueeze(-2)) ** 2).sum(-1)).sum(-1)  # [M]
    return means.shape[1] * float(std) ** 2 / var_t + (1 - t) ** 2 / var_t**2 * spread
