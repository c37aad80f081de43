"""The studies' tables and figures: suite rates, paired comparisons in one line, the
paper's numbers as markdown, and success-against-x plots."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from torchrl_flowvla.envs import SUITES
from torchrl_flowvla.evaluation.tables import EPISODE, paired_comparison, success_rates


def suites_of(rows: Sequence[dict]) -> list[str]:
    present = {r["suite"] for r in rows}
    return [s for s in SUITES if s in present]


def pct(stats: dict | None) -> str:
    """``rate [low, high]`` in percent (Wilson 95%), or a dash."""
    if not stats:
        return "-"
    return f"{100 * stats['rate']:.1f} [{100 * stats['low']:.0f}, {100 * stats['high']:.0f}]"


def mean_over_suites(rows: Sequence[dict]) -> float | None:
    """The mean of the suite rates (the paper's "mean over suites"), or None."""
    rates = success_rates(rows, lambda r: r["suite"])
    return sum(v["rate"] for v in rates.values()) / len(rates) if rates else None


def paired_text(
    rows_a: Sequence[dict], rows_b: Sequence[dict], keys: Sequence[str] = EPISODE
) -> tuple[dict, str]:
    """b against a on their shared episodes (exact McNemar), and a one-line account."""
    c = paired_comparison(rows_a, rows_b, keys=keys)
    return c, (
        f"{100 * c['rate_b']:.1f}% vs {100 * c['rate_a']:.1f}% (diff {100 * c['diff']:+.1f} "
        f"[{100 * c['diff_low']:+.1f}, {100 * c['diff_high']:+.1f}], McNemar "
        f"p={c['p_value']:.3g}, n={c['n']})"
    )


def paper_rows(header: Sequence[str], rows: Sequence[Sequence]) -> str:
    """A markdown table of the paper's numbers."""
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for row in rows:
        lines.append(
            "| " + " | ".join(f"{v:.1f}" if isinstance(v, float) else str(v) for v in row) + " |"
        )
    return "\n".join(lines)


def plot_rate_lines(
    rows: Sequence[dict], x_key: str, path: Path, *, xlabel: str, title: str, log_x: bool = False
) -> Path:
    """Success against ``x_key``, one line per (schedule, fs) (solid fs=1, dashed else),
    Wilson 95% intervals."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from torchrl_flowvla.io import save_figure

    cells = success_rates(rows, lambda r: (r["schedule"], r["fs"], r[x_key]))
    fig, ax = plt.subplots(figsize=(5.5, 3.4))
    for s, fs in dict.fromkeys((k[0], k[1]) for k in cells):
        pts = sorted((x, c) for (ss, f, x), c in cells.items() if ss == s and f == fs)
        ax.errorbar(
            [x for x, _ in pts],
            [100 * c["rate"] for _, c in pts],
            yerr=[
                [100 * (c["rate"] - c["low"]) for _, c in pts],
                [100 * (c["high"] - c["rate"]) for _, c in pts],
            ],
            marker="o",
            capsize=3,
            ls="-" if fs == 1 else "--",
            label=f"{s}, fs={fs}",
        )
    xs = sorted({r[x_key] for r in rows})
    if log_x:
        ax.set_xscale("log")
    ax.set_xticks(xs)
    ax.set_xticklabels([str(x) for x in xs])
    ax.set_xlabel(xlabel)
    ax.set_ylabel("success (%)")
    ax.set_ylim(-5, 105)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=6)
    ax.set_title(title)
    fig.tight_layout()
    out = save_figure(fig, path, dpi=120)
    plt.close(fig)
    return out
