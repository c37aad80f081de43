"""Sample-quality statistics and aggregation over seeds."""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch

from torchrl_flowvla._checks import is_int

__all__ = [
    "energy_distance",
    "conditional_energy_distance",
    "mean_std",
    "sequence_accuracy",
    "mode_hit_rate",
    "profile_follows",
    "mean_pairwise_distance",
    "wilson_interval",
    "mcnemar_exact",
    "paired_bootstrap",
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


# -- closed-loop success statistics ------------------------------------------------------------
def wilson_interval(successes: int, n: int, *, z: float = 1.959963984540054) -> tuple[float, float]:
    """Wilson score interval of a success rate (95% by default): ``(low, high)`` in [0, 1]."""
    if not is_int(n) or n < 1:
        raise ValueError(f"n must be an integer >= 1, got n={n!r}")
    if not is_int(successes) or not 0 <= successes <= n:
        raise ValueError(f"successes must be an integer in [0, n={n}], got {successes!r}")
    p = successes / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return max(0.0, centre - half), min(1.0, centre + half)


def mcnemar_exact(a: Sequence[bool], b: Sequence[bool]) -> dict:
    """Exact McNemar test of two decoders on the same episodes: the discordant counts
    ``b01`` (a failed, b succeeded) and ``b10`` (a succeeded, b failed), and the two-sided
    binomial p-value ``min(1, 2 P(X <= min(b01, b10)))`` with ``X ~ Bin(b01 + b10, 1/2)``."""
    a, b = [bool(x) for x in a], [bool(x) for x in b]
    if len(a) != len(b) or not a:
        raise ValueError(
            f"paired outcomes must be non-empty and of equal length, got {len(a)}, {len(b)}"
        )
    b01 = sum(1 for x, y in zip(a, b, strict=True) if not x and y)
    b10 = sum(1 for x, y in zip(a, b, strict=True) if x and not y)
    n = b01 + b10
    if n == 0:
        return {"b01": 0, "b10": 0, "p_value": 1.0}
    k = min(b01, b10)
    tail = sum(math.comb(n, i) for i in range(k + 1)) / 2**n
    return {"b01": b01, "b10": b10, "p_value": min(1.0, 2 * tail)}


def paired_bootstrap(
    a: Sequence[float],
    b: Sequence[float],
    *,
    n_boot: int = 10_000,
    seed: int = 0,
    level: float = 0.95,
) -> dict:
    """Mean difference ``mean(b - a)`` over paired episodes with a percentile bootstrap
    interval (episodes resampled with replacement, from a seeded generator)."""
    x = torch.as_tensor([float(v) for v in b], dtype=torch.float64) - torch.as_tensor(
        [float(v) for v in a], dtype=torch.float64
    )
    if x.numel() == 0 or len(a) != len(b):
        raise ValueError("paired samples must be non-empty and of equal length")
    if not 0 < level < 1 or n_boot < 1:
        raise ValueError(f"need 0 < level < 1 and n_boot >= 1, got {level}, {n_boot}")
    g = torch.Generator().manual_seed(int(seed))
    idx = torch.randint(x.numel(), (int(n_boot), x.numel()), generator=g)
    means = x[idx].mean(1)
    lo, hi = torch.quantile(
        means, torch.tensor([(1 - level) / 2, (1 + level) / 2], dtype=torch.float64)
    )
    return {"mean": float(x.mean()), "low": float(lo), "high": float(hi)}
