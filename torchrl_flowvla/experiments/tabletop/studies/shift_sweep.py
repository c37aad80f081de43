"""Distribution-shift sweep (the paper's LIBERO-Plus analog): the varied evaluation set
(``perturbation="varied"``: each episode its own seeded, fixed combination of camera shift,
lighting, table texture, a distractor and init noise, at mild strengths) for the schedule
study's H10 policies and the horizon study's H20 policies, fs=1 against fs=10, and the
one-step-against-ten-step scatter with the diagonal."""

from __future__ import annotations

import math
from pathlib import Path

from omegaconf import DictConfig

from torchrl_flowvla.components import schedule_spec
from torchrl_flowvla.evaluation.tables import schedule_table
from torchrl_flowvla.experiments.claims import Claim, untestable
from torchrl_flowvla.io import save_figure

from .cells import check_eval, evaluate, long_cell, study_report
from .policies import (
    Ledger,
    check_horizons,
    load,
    long_policy,
    schedule_study_policy,
    train_all,
    trained_H,
)
from .tables import mean_over_suites, paired_text

VARIED = "varied"
PAPER_SUMMARY = (
    "LIBERO-Plus: all 18 comparable recipes (H10-H40, uniform and alpha in {1,2,3,4,8}) on or "
    "above the diagonal, mean one-step margin +5.4 points (e.g. H10 uniform 89.0 vs 81.2, "
    "H10 alpha=4 86.1 vs 83.2, H20 uniform 83.4 vs 74.0, H20 alpha=4 70.6 vs 68.8)"
)


def validate(cfg: DictConfig) -> None:
    s = cfg.shift_sweep
    for x in s.schedules:
        spec = schedule_study_policy(cfg, x)
        check_eval(cfg, trained_H(spec), perturbation=VARIED)
    Hs = [int(h) for h in s.horizon_H]
    check_horizons(cfg, Hs)
    for H in Hs:
        check_eval(cfg, H, **long_cell(cfg, H, perturbation=VARIED))


def run(cfg: DictConfig, run, ledger: Ledger) -> dict:
    s = cfg.shift_sweep
    h10 = [schedule_study_policy(cfg, x) for x in s.schedules]
    longs = [
        (int(H), long_policy(cfg, x, int(H))) for H in s.horizon_H for x in cfg.horizon.schedules
    ]
    dirs = train_all(cfg, ledger, [*h10, *(spec for _, spec in longs)])
    rows = []
    for spec, d in zip(h10, dirs[: len(h10)], strict=True):
        label = {"recipe": f"H{trained_H(spec)} {spec.schedule}", "schedule": spec.schedule}
        rows += evaluate(cfg, ledger, load(cfg, spec, d), d, label, perturbation=VARIED)
    for (H, spec), d in zip(longs, dirs[len(h10) :], strict=True):
        label = {"recipe": f"H{H} {spec.schedule} ({cfg.long.suite})", "schedule": spec.schedule}
        rows += evaluate(
            cfg, ledger, load(cfg, spec, d), d, label, **long_cell(cfg, H, perturbation=VARIED)
        )
    points, claims = scatter_points(rows)
    plot(points, Path(cfg.out_dir) / "figure_shift_sweep.png")
    fss = sorted({r["fs"] for r in rows})
    summary = [
        f"# tabletop_shift_sweep: the varied evaluation set, preset `{run.preset}`",
        "",
        "Each episode draws its own fixed mild combination (seeded by suite, task and init "
        "index: `torchrl_flowvla.envs.perturbations.varied_factors`); fs=1 and fs=10 see the "
        "same scenes and noise.",
        "",
        "## Ours: success (%), Wilson 95% half-width",
        "",
        schedule_table(rows, recipe_key="recipe"),
        "",
        f"## fs={fss[0]} against fs={fss[-1]} per recipe (mean over suites; the scatter)",
        "",
        "| recipe | fs=10 | fs=1 | margin (points) | paired diff, McNemar |",
        "|---|---|---|---|---|",
        *[
            f"| {p['recipe']} | {100 * p['x']:.1f} | {100 * p['y']:.1f} | {100 * (p['y'] - p['x']):+.1f} | {p['text']} |"
            for p in points
        ],
        "",
        "## The paper",
        "",
        PAPER_SUMMARY + ".",
        "",
    ]
    return study_report("tabletop_shift_sweep", rows, claims, summary)


def scatter_points(rows: list[dict]) -> tuple[list[dict], list[str]]:
    fss = sorted({r["fs"] for r in rows})
    lo, hi = fss[0], fss[-1]
    points = []
    pure = schedule_spec("pure_noise")
    for recipe in dict.fromkeys(r["recipe"] for r in rows):
        mine = [r for r in rows if r["recipe"] == recipe]
        a = [r for r in mine if r["fs"] == hi]
        b = [r for r in mine if r["fs"] == lo]
        if not a or not b or mine[0]["schedule"] == pure:
            continue
        c, text = paired_text(a, b)
        points.append(
            {
                "recipe": recipe,
                "x": mean_over_suites(a),
                "y": mean_over_suites(b),
                "text": text,
                "p": c["p_value"],
            }
        )
    if not points:
        return points, [untestable("no recipe with both fs")]
    above = sum(p["y"] >= p["x"] for p in points)
    margin = sum(p["y"] - p["x"] for p in points) / len(points)
    below = [p["recipe"] for p in points if p["y"] < p["x"] and p["p"] < 0.05]
    every = above == len(points)
    return points, [
        Claim.judged(
            f"every recipe on or above the diagonal (fs={lo} >= fs={hi}; the paper: 18 of 18)",
            every,
            "holds" if every else "does not hold",
            f"{above} of {len(points)}; significantly below it (McNemar p < 0.05): "
            f"{', '.join(below) if below else 'none'}",
        ),
        Claim.judged(
            "the mean one-step margin is positive (the paper: +5.4 points)",
            margin > 0,
            "holds" if margin > 0 else "does not hold",
            f"{100 * margin:+.1f} points",
        ),
    ]


def plot(points: list[dict], path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    # One marker per recipe, named in the legend (labels beside the points overlap when the
    # rates cluster); the axes stop a little past the largest rate, the diagonal drawn.
    top = max([100 * max(p["x"], p["y"]) for p in points] + [10.0])
    lim = min(100.0, 10.0 * math.ceil((top + 5.0) / 10.0))
    fig, ax = plt.subplots(figsize=(6.4, 4.0))
    ax.plot([0, lim], [0, lim], color="grey", ls="--", lw=1, label="fs=1 = fs=10")
    markers = "osD^vP*Xh<>p"
    for i, p in enumerate(points):
        ax.scatter(
            100 * p["x"],
            100 * p["y"],
            s=36,
            marker=markers[i % len(markers)],
            label=p["recipe"],
            zorder=3,
        )
    ax.set_xlim(0, lim)
    ax.set_ylim(0, lim)
    ax.set_aspect("equal")
    ax.set_xlabel("ten-step success (%)")
    ax.set_ylabel("one-step success (%)")
    ax.set_title("varied evaluation set: fs=1 against fs=10", fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="center left", bbox_to_anchor=(1.02, 0.5), frameon=False)
    fig.tight_layout()
    out = save_figure(fig, path, dpi=120)
    plt.close(fig)
    return out
