"""Tables and figures from closed-loop episode rows (the evaluator's JSONL).

A row is one episode: ``suite``, ``task``, ``init_index``, ``fs``, ``r``, ``H``, ``seed``,
``success`` and any label fields (e.g. ``schedule``). Rates carry Wilson 95% intervals;
paired comparisons of two decoders match episodes on (suite, task, init_index, seed).
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Callable, Sequence
from pathlib import Path

from torchrl_flowvla.evaluation.statistics import mcnemar_exact, paired_bootstrap, wilson_interval
from torchrl_flowvla.io import save_figure

__all__ = [
    "success_rates",
    "paired_comparison",
    "rate_cell",
    "schedule_table",
    "paired_table",
    "per_task_table",
    "plot_suite_trends",
]

EPISODE = ("suite", "task", "init_index", "seed")


def success_rates(rows: Sequence[dict], by: Callable[[dict], object]) -> dict:
    """``{group: {"successes", "n", "rate", "low", "high"}}`` with Wilson 95% intervals."""
    groups: dict = defaultdict(list)
    for row in rows:
        groups[by(row)].append(bool(row["success"]))
    out = {}
    for key, values in groups.items():
        k, n = sum(values), len(values)
        low, high = wilson_interval(k, n)
        out[key] = {"successes": k, "n": n, "rate": k / n, "low": low, "high": high}
    return out


def rate_cell(stats: dict | None) -> str:
    """``"rate ± half-width"`` in percent (the Wilson interval's half-width), or a dash."""
    if not stats:
        return "-"
    half = (stats["high"] - stats["low"]) / 2
    return f"{100 * stats['rate']:.1f} ± {100 * half:.1f}"


def paired_comparison(
    rows_a: Sequence[dict], rows_b: Sequence[dict], *, seed: int = 0, keys: Sequence[str] = EPISODE
) -> dict:
    """Decoder b against decoder a on the episodes both ran: ``n``, the rates, the discordant
    counts ``b01`` (a failed, b succeeded) and ``b10``, the exact McNemar p-value, and the mean
    difference ``b - a`` with a paired bootstrap 95% interval. Episodes pair on ``keys``
    (add a label field, e.g. the probe, when the rows pool several conditions)."""
    a = {tuple(r[k] for k in keys): bool(r["success"]) for r in rows_a}
    b = {tuple(r[k] for k in keys): bool(r["success"]) for r in rows_b}
    if len(a) != len(rows_a) or len(b) != len(rows_b):
        raise ValueError(f"two rows share an episode key {tuple(keys)}: pair on more fields")
    keys = sorted(set(a) & set(b))
    if not keys:
        raise ValueError("the two decoders share no episode to pair")
    xa, xb = [a[k] for k in keys], [b[k] for k in keys]
    test = mcnemar_exact(xa, xb)
    diff = paired_bootstrap(xa, xb, seed=seed)
    return {
        "n": len(keys),
        "rate_a": sum(xa) / len(keys),
        "rate_b": sum(xb) / len(keys),
        **test,
        "diff": diff["mean"],
        "diff_low": diff["low"],
        "diff_high": diff["high"],
    }


def _suites(rows: Sequence[dict]) -> list[str]:
    """The rows' suites in the benchmark's order: the tabletop suites, then real LIBERO's."""
    from torchrl_flowvla.envs.libero import LIBERO_SUITES
    from torchrl_flowvla.envs.suites import SUITES

    present = {r["suite"] for r in rows}
    return [s for s in (*SUITES, *LIBERO_SUITES) if s in present]


def schedule_table(rows: Sequence[dict], *, recipe_key: str = "schedule") -> str:
    """The paper's table shape: rows are recipe x fs, columns the suites (and the mean over
    them); each cell is "rate ± CI half-width" in percent."""
    suites = _suites(rows)
    recipes = list(dict.fromkeys(str(r.get(recipe_key)) for r in rows))
    fss = sorted({r["fs"] for r in rows})
    cells = success_rates(rows, lambda r: (str(r.get(recipe_key)), r["fs"], r["suite"]))
    overall = success_rates(rows, lambda r: (str(r.get(recipe_key)), r["fs"]))
    lines = [
        "| " + " | ".join([recipe_key, "fs", *suites, "all"]) + " |",
        "|" + "---|" * (len(suites) + 3),
    ]
    for recipe in recipes:
        for fs in fss:
            if (recipe, fs) not in overall:
                continue
            row = [rate_cell(cells.get((recipe, fs, s))) for s in suites]
            lines.append(
                f"| {recipe} | {fs} | "
                + " | ".join(row)
                + f" | {rate_cell(overall[(recipe, fs)])} |"
            )
    return "\n".join(lines)


def paired_table(
    rows: Sequence[dict], fs_a: int, fs_b: int, *, recipe_key: str = "schedule"
) -> str:
    """fs_a against fs_b per recipe and suite on the same episodes: both rates, the
    discordant counts, the exact McNemar p-value and the bootstrap interval of fs_a - fs_b."""
    lines = [
        f"| {recipe_key} | suite | n | fs={fs_a} | fs={fs_b} | only fs={fs_a} | only fs={fs_b} "
        f"| diff (fs={fs_a} - fs={fs_b}) [95% CI] | McNemar p |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    recipes = list(dict.fromkeys(str(r.get(recipe_key)) for r in rows))
    for recipe in recipes:
        mine = [r for r in rows if str(r.get(recipe_key)) == recipe]
        suites = _suites(mine)
        for suite in [*suites, "all"] if len(suites) > 1 else suites:
            pick = [r for r in mine if suite in ("all", r["suite"])]
            a = [r for r in pick if r["fs"] == fs_a]
            b = [r for r in pick if r["fs"] == fs_b]
            if not a or not b:
                continue
            c = paired_comparison(b, a)  # a (fs_a) as the "b" decoder: diff = fs_a - fs_b
            lines.append(
                f"| {recipe} | {suite} | {c['n']} | {100 * c['rate_b']:.1f} | "
                f"{100 * c['rate_a']:.1f} | {c['b01']} | {c['b10']} | "
                f"{100 * c['diff']:+.1f} [{100 * c['diff_low']:+.1f}, {100 * c['diff_high']:+.1f}] "
                f"| {c['p_value']:.3g} |"
            )
    return "\n".join(lines)


def per_task_table(rows: Sequence[dict]) -> str:
    """Success per (suite, task) and fs, with Wilson intervals."""
    fss = sorted({r["fs"] for r in rows})
    cells = success_rates(rows, lambda r: (r["suite"], r["task"], r["fs"]))
    tasks = sorted(
        {(r["suite"], r["task"]) for r in rows}, key=lambda st: (_suites(rows).index(st[0]), st[1])
    )
    lines = [
        "| suite | task | " + " | ".join(f"fs={fs}" for fs in fss) + " |",
        "|---|---|" + "---|" * len(fss),
    ]
    for suite, task in tasks:
        row = [rate_cell(cells.get((suite, task, fs))) for fs in fss]
        lines.append(f"| {suite} | {task} | " + " | ".join(row) + " |")
    return "\n".join(lines)


def plot_suite_trends(
    rows: Sequence[dict], path: str | Path, *, recipe_key: str = "schedule", title: str = ""
) -> Path:
    """One panel per suite: success (with Wilson intervals) against the recipe, one line
    per fs, as the paper's schedule figure."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    suites = _suites(rows)
    recipes = list(dict.fromkeys(str(r.get(recipe_key)) for r in rows))
    fss = sorted({r["fs"] for r in rows})
    cells = success_rates(rows, lambda r: (str(r.get(recipe_key)), r["fs"], r["suite"]))
    fig, axes = plt.subplots(
        1, len(suites), figsize=(3.2 * len(suites), 3.0), sharey=True, squeeze=False
    )
    for ax, suite in zip(axes[0], suites, strict=True):
        for fs in fss:
            xs, ys, lo, hi = [], [], [], []
            for k, recipe in enumerate(recipes):
                c = cells.get((recipe, fs, suite))
                if c is None:
                    continue
                xs.append(k)
                ys.append(100 * c["rate"])
                # Wilson's bound at 0 or n successes can miss the rate by a rounding error
                lo.append(max(0.0, 100 * (c["rate"] - c["low"])))
                hi.append(max(0.0, 100 * (c["high"] - c["rate"])))
            ax.errorbar(xs, ys, yerr=[lo, hi], marker="o", capsize=3, label=f"fs={fs}")
        ax.set_title(suite)
        ax.set_xticks(range(len(recipes)))
        ax.set_xticklabels(recipes, rotation=30, ha="right", fontsize=8)
        ax.set_ylim(-5, 105)
        ax.grid(alpha=0.3)
    axes[0][0].set_ylabel("success (%)")
    axes[0][-1].legend(fontsize=8)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    out = save_figure(fig, path, dpi=120)
    plt.close(fig)
    return out


def result_rows(
    rows: Sequence[dict], *, experiment: str, recipe_key: str = "schedule"
) -> list[dict]:
    """``results.json`` rows: one success rate per (recipe, fs, suite) and overall, with the
    Wilson interval, ``n``, ``fs``, ``r``, ``H``, the schedule and the seed."""
    from torchrl_flowvla.io import result_row

    out = []
    groups = success_rates(
        rows, lambda r: (str(r.get(recipe_key)), r["fs"], r["r"], r["H"], r["seed"], r["suite"])
    )
    overall = success_rates(
        rows, lambda r: (str(r.get(recipe_key)), r["fs"], r["r"], r["H"], r["seed"], "all")
    )
    for (recipe, fs, r, H, seed, suite), c in {**groups, **overall}.items():
        out.append(
            result_row(
                experiment,
                "success",
                c["rate"],
                schedule=recipe,
                fs=fs,
                r=r,
                H=H,
                seed=seed,
                suite=suite,
                n=c["n"],
                ci_low=c["low"],
                ci_high=c["high"],
            )
        )
    return out


def write_report(
    rows: Sequence[dict],
    out_dir: str | Path,
    *,
    title: str,
    experiment: str = "closed_loop",
    recipe_key: str = "schedule",
    notes: str = "",
) -> Path:
    """Writes ``summary.md`` (the rate table, fs=1 vs fs=max paired table, per-task rates),
    ``results.json`` and ``figure_success.png`` into ``out_dir``; returns the summary path."""
    from torchrl_flowvla.io import atomic_write_text, write_json

    out_dir = Path(out_dir)
    fss = sorted({r["fs"] for r in rows})
    parts = [
        f"# {title}",
        "",
        notes,
        "",
        "## Success (%), Wilson 95% half-width",
        "",
        schedule_table(rows, recipe_key=recipe_key),
        "",
    ]
    if len(fss) >= 2:
        parts += [
            f"## Paired: fs={fss[0]} against fs={fss[-1]} on the same episodes and noise",
            "",
            paired_table(rows, fss[0], fss[-1], recipe_key=recipe_key),
            "",
        ]
    parts += ["## Per task", "", per_task_table(rows), ""]
    write_json(
        out_dir / "results.json", result_rows(rows, experiment=experiment, recipe_key=recipe_key)
    )
    plot_suite_trends(rows, out_dir / "figure_success.png", recipe_key=recipe_key, title=title)
    return atomic_write_text(out_dir / "summary.md", "\n".join(parts))
