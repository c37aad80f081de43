"""Padded-action supervision (the paper's padded-action control): long-suite policies under
uniform and shift(3), the loss on the 4 physical action dims ("Mask4", the paper's Mask7)
against all 32 padded dims ("Full32"), at fs=1 and fs=10."""

from __future__ import annotations

from pathlib import Path

from omegaconf import DictConfig

from torchrl_flowvla.components import schedule_spec
from torchrl_flowvla.evaluation.tables import (
    paired_table,
    plot_suite_trends,
    rate_cell,
    success_rates,
)
from torchrl_flowvla.experiments.claims import Claim

from .cells import check_eval, evaluate, long_cell, study_report
from .policies import Ledger, check_horizons, load, long_policy, train_all
from .tables import paired_text, paper_rows

# The paper's table (LIBERO-Long, success %): recipe -> fs=1 Mask7, Full32, fs=10 Mask7, Full32.
PAPER = {
    "uniform": (70.2, 59.8, 80.8, 70.0),
    "shift(3.0, uniform)": (78.0, 58.8, 52.4, 55.8),
}
SUPERVISION = {False: "Mask4", True: "Full32"}


def validate(cfg: DictConfig) -> None:
    H = int(cfg.padded.H)
    check_horizons(cfg, [H])
    for s in cfg.padded.schedules:
        schedule_spec(s)
    check_eval(cfg, H, **long_cell(cfg, H))


def run(cfg: DictConfig, run, ledger: Ledger) -> dict:
    H = int(cfg.padded.H)
    grid = [(schedule_spec(s), p) for s in cfg.padded.schedules for p in (False, True)]
    specs = [long_policy(cfg, s, H, padded=p) for s, p in grid]
    run_dirs = train_all(cfg, ledger, specs)
    rows = []
    for (s, p), spec, d in zip(grid, specs, run_dirs, strict=True):
        label = {"schedule": s, "supervision": SUPERVISION[p], "recipe": f"{s} {SUPERVISION[p]}"}
        rows += evaluate(cfg, ledger, load(cfg, spec, d), d, label, **long_cell(cfg, H))
    fss = sorted({r["fs"] for r in rows})
    cells = success_rates(rows, lambda r: (r["schedule"], r["fs"], r["supervision"]))
    head = [f"fs={fs} {sup}" for fs in fss for sup in SUPERVISION.values()]
    lines = ["| schedule | " + " | ".join(head) + " |", "|---|" + "---|" * len(head)]
    for s in dict.fromkeys(r["schedule"] for r in rows):
        lines.append(
            f"| {s} | "
            + " | ".join(
                rate_cell(cells.get((s, fs, sup))) for fs in fss for sup in SUPERVISION.values()
            )
            + " |"
        )
    claims = check_claims(rows)
    plot_suite_trends(
        rows,
        Path(cfg.out_dir) / "figure_padded.png",
        recipe_key="recipe",
        title=f"padded-action supervision, H{H} on {cfg.long.suite}",
    )
    summary = [
        f"# tabletop_padded: padded-action supervision on the {cfg.long.suite} suite, preset `{run.preset}`",
        "",
        f"Policies trained on {cfg.long.suite} tasks {list(cfg.long.tasks)} at H{H}; Mask4 = the "
        "loss on the 4 physical dims (`policy.supervise_padded=false`), Full32 = on all 32 "
        f"(`true`). r = H; the same init states and noise in every cell.",
        "",
        "## Ours: success (%), Wilson 95% half-width",
        "",
        *lines,
        "",
        f"## Paired fs={fss[0]} against fs={fss[-1]}",
        "",
        paired_table(rows, fss[0], fss[-1], recipe_key="recipe") if len(fss) > 1 else "-",
        "",
        "## The paper (LIBERO-Long, its padded-action control; Mask7 there)",
        "",
        paper_rows(
            ["schedule", "fs=1 Mask7", "fs=1 Full32", "fs=10 Mask7", "fs=10 Full32"],
            [(s, *v) for s, v in PAPER.items()],
        ),
        "",
    ]
    return study_report("tabletop_padded", rows, claims, summary)


def check_claims(rows: list[dict]) -> list[Claim]:
    """Mask4 against Full32 per schedule and fs, beside the paper's sign for that cell.

    The paper masks because Mask7 beats Full32 at fs=1 for both recipes; at fs=10 it does
    for uniform and not for shift(3). A claim holds when our difference has the paper's sign;
    the line says whether it is significant (exact McNemar, 0.05).
    """
    out = []
    for s in dict.fromkeys(r["schedule"] for r in rows):
        for fs in sorted({r["fs"] for r in rows}):
            mask = [
                r
                for r in rows
                if r["schedule"] == s and r["fs"] == fs and r["supervision"] == "Mask4"
            ]
            full = [
                r
                for r in rows
                if r["schedule"] == s and r["fs"] == fs and r["supervision"] == "Full32"
            ]
            if not (mask and full):
                continue
            c, text = paired_text(full, mask)
            paper = PAPER.get(s)
            if paper is None or fs not in (1, 10):
                out.append(
                    Claim.judged(
                        f"{s}, fs={fs}: Mask4 against Full32",
                        None,
                        "not testable (no paper cell)",
                        f"Mask4 {text}",
                    )
                )
                continue
            m, f = paper[0:2] if fs == 1 else paper[2:4]
            paper_says = "Mask beats Full32" if m > f else "Full32 beats Mask"
            ours = c["diff"] > 0 if m > f else c["diff"] < 0
            sig = "significant" if c["p_value"] < 0.05 else "not significant"
            verdict = f"holds ({sig})" if ours else "does not hold"
            holds = (True if c["p_value"] < 0.05 else None) if ours else False
            out.append(
                Claim.judged(
                    f"{s}, fs={fs}: {paper_says} (the paper: {m} vs {f})",
                    holds,  # "holds (not significant)": a direction, undecided
                    verdict,
                    f"Mask4 {text}",
                )
            )
    return out
