"""Sample-quality statistics and aggregation over seeds."""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch

__all__ = [
    "energy_distance",
    "conditional_energy_distance",
    "mean_std",
    "sequence_accuracy",
    "mode_hit_rate",
    "profile_follows",
    "mean_pairwise_distance",
]


def energy_distance(x: torch.Tensor, y: torch.Tensor) -> float:
    """Squared energy distance ``2 E|X-Y| - E|X-X'| - E|Y-Y'|`` with the Euclidean norm.

    ``x``: ``[N, d]``, ``y``: ``[M, d]``. The within-sample terms exclude the diagonal (the
    U-statistic), so two independent samples of one distribution give a value near 0.
    """
    if x.ndim != 2 or y.ndim != 2 or x.shape[1] != y.shape[1]:
        raise ValueError(f"expected [N, d] and [M, d], got {tuple(x.shape)} and {tuple(y.shape)}")
    if x.shape[0] < 2 or y.shape[0] < 2:
        raise ValueError("energy distance needs at least 2 samples on each side")
    x, y = x.double(), y.double()
    n, m = x.shape[0], y.shape[0]
    xy = torch.cdist(x, y).mean()
    xx = torch.cdist(x, x).sum() / (n * (n - 1))
    yy = torch.cdist(y, y).sum() / (m * (m - 1))
    return float(2 * xy - xx - yy)


def conditional_energy_distance(
    x: torch.Tensor, x_cond: torch.Tensor, y: torch.Tensor, y_cond: torch.Tensor
) -> float:
    """``sum_c p(c) ED(x | c, y | c)``, with ``p(c)`` the share of ``y`` (the reference) in ``c``."""
    total, n = 0.0, y.shape[0]
    for c in torch.unique(y_cond).tolist():
        xs, ys = x[x_cond == c], y[y_cond == c]
        if len(xs) < 2 or len(ys) < 2:
            raise ValueError(f"condition {c} has fewer than 2 samples ({len(xs)} vs {len(ys)})")
        total += (len(ys) / n) * energy_distance(xs, ys)
    return total


def mean_std(values: Sequence[float]) -> tuple[float, float]:
    """Mean and sample std (0 for one value) of a list of floats."""
    values = [float(v) for v in values]
    mean = sum(values) / len(values)
    if len(values) < 2:
        return mean, 0.0
    return mean, math.sqrt(sum((v - mean) ** 2 for v in values) / (len(values) - 1))


def sequence_accuracy(pred: torch.Tensor, labels: torch.Tensor) -> dict[str, float]:
    """``pred``, ``labels``: ``[G, L]`` tokens. ``exact_match`` counts a sequence only if all ``L``
    tokens are right; ``token_accuracy`` is the share of right tokens."""
    if pred.shape != labels.shape:
        raise ValueError(
            f"pred {tuple(pred.shape)} and labels {tuple(labels.shape)} differ in shape"
        )
    correct = pred == labels
    return {
        "exact_match": float(correct.all(-1).float().mean()),
        "token_accuracy": float(correct.float().mean()),
    }


def mode_hit_rate(
    x: torch.Tensor,
    condition_id: torch.Tensor,
    means: torch.Tensor,
    std: float,
    weights: torch.Tensor,
) -> float:
    """Share of samples ``x`` ``[N, d]`` within ``3 std`` of a mixture mode (``means``
    ``[K, d]``) that their condition allows (``weights[condition_id] > 0``, ``weights`` ``[C, K]``)."""
    dist = torch.cdist(x.double(), means.double())  # [N, K]
    allowed = weights[condition_id] > 0  # [N, K]
    return float(((dist < 3 * std) & allowed).any(-1).double().mean())


def profile_follows(
    learned: torch.Tensor, oracle: torch.Tensor, *, min_corr: float, max_rel_gap: float
) -> tuple[bool, float, float]:
    """Whether a learned v-MSE profile follows its oracle: the Pearson correlation of the log
    profiles is at least ``min_corr`` and the median relative excess ``(learned - oracle) /
    oracle`` is at most ``max_rel_gap``. Returns ``(follows, corr, gap)``."""
    ll, lo = learned.double().clamp_min(1e-12).log(), oracle.double().clamp_min(1e-12).log()
    corr = float(torch.corrcoef(torch.stack([ll, lo]))[0, 1])
    gap = float(((learned.double() - oracle.double()) / oracle.double()).median())
    return (corr >= min_corr and gap <= max_rel_gap), corr, gap


def mean_pairwise_distance(x: torch.Tensor) -> float:
    """Mean Euclidean distance between distinct samples of ``x`` ``[N, ...]`` (N >= 2)."""
    flat = x.flatten(1).double()
    n = flat.shape[0]
    if n < 2:
        raise ValueError(f"mean_pairwise_distance needs at least 2 samples, got {n}")
    return float(torch.cdist(flat, flat).sum() / (n * (n - 1)))
