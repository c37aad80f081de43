"""Figures shared by recipes and scripts."""

from __future__ import annotations

from collections.abc import Sequence

__all__ = ["plot_velocity_profiles"]


def plot_velocity_profiles(
    ax, profiles: Sequence[tuple[str, Sequence[float], Sequence[float], Sequence[float]]]
) -> None:
    """Held-out v-MSE profiles ``(label, t, v_mse, sem)`` on ``ax``: paper coordinate on the
    bottom axis (t = 0 noise), OpenPI's ``tau = 1 - t`` on the top one, log scale."""
    for label, t, v, sem in profiles:
        ax.errorbar(list(t), list(v), yerr=list(sem), marker="o", ms=3, capsize=2, label=label)
    ax.set_yscale("log")
    ax.set_xlabel("t (paper: 0 = noise, 1 = data)")
    ax.set_ylabel("held-out v-MSE (sum over dims)")
    top = ax.secondary_xaxis("top", functions=(lambda x: 1 - x, lambda x: 1 - x))
    top.set_xlabel("tau = 1 - t (OpenPI)")
    ax.legend(fontsize=8)
