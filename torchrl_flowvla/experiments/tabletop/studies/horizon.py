"""Action horizon (the paper's horizon figure): long-suite policies at H in {10, 20, 30, 40}
under uniform and shift(4), each at fs=1 and fs=10 with the whole chunk executed (r = H)."""

from __future__ import annotations

from pathlib import Path

from omegaconf import DictConfig

from torchrl_flowvla.components import schedule_spec
from torchrl_flowvla.evaluation.tables import (
    paired_table,
    schedule_table,
)
from torchrl_flowvla.experiments.claims import Claim, untestable

from .cells import check_eval, evaluate, long_cell, study_report
from .policies import Ledger, check_horizons, load, long_policy, train_all
from .tables import paired_text, plot_rate_lines

# The paper's horizon trend is a figure without numbers; its text: "As the horizon grows ...
# the one-step advantage shrinks. Under uniform ... multi-step decoding gradually
# outperforms one-step. High-noise schedules still improve one-step relative to uniform at
# the same horizon."


def validate(cfg: DictConfig) -> None:
    h = cfg.horizon
    Hs = [int(x) for x in h.H]
    if not Hs or len(set(Hs)) != len(Hs):
        raise ValueError(f"horizon.H must list distinct horizons, got {list(h.H)}")
    check_horizons(cfg, Hs)
    for s in h.schedules:
        schedule_spec(s)
    for H in Hs:
        check_eval(cfg, H, **long_cell(cfg, H))


def cells(cfg: DictConfig) -> list[tuple[int, str]]:
    return [(int(H), schedule_spec(s)) for H in cfg.horizon.H for s in cfg.horizon.schedules]


def run(cfg: DictConfig, run, ledger: Ledger) -> dict:
    grid = cells(cfg)
    specs = [long_policy(cfg, s, H) for H, s in grid]
    run_dirs = train_all(cfg, ledger, specs)
    rows = []
    for (H, s), spec, d in zip(grid, specs, run_dirs, strict=True):
        label = {"recipe": f"H{H} {s}", "schedule": s}
        rows += evaluate(cfg, ledger, load(cfg, spec, d), d, label, **long_cell(cfg, H))
    claims = check_claims(rows, cfg)
    plot_rate_lines(
        rows,
        "H",
        Path(cfg.out_dir) / "figure_horizon.png",
        xlabel="action horizon H (r = H)",
        title=f"action horizon on {cfg.long.suite}",
    )
    fss = sorted({r["fs"] for r in rows})
    summary = [
        f"# tabletop_horizon: action horizon on the {cfg.long.suite} suite, preset `{run.preset}`",
        "",
        f"One policy per (H, schedule), trained on {cfg.long.suite} tasks "
        f"{list(cfg.long.tasks)}; r = H (the whole chunk executed); every cell runs the same "
        "init states and noise seeds.",
        "",
        "## Ours: success (%), Wilson 95% half-width",
        "",
        schedule_table(rows, recipe_key="recipe"),
        "",
        f"## Paired fs={fss[0]} against fs={fss[-1]}",
        "",
        paired_table(rows, fss[0], fss[-1], recipe_key="recipe"),
        "",
        "## The paper",
        "",
        "A figure without numbers (one-step success on LIBERO-Long against H10-H40): the "
        "one-step advantage shrinks as H grows; under uniform, multi-step gradually "
        "outperforms one-step; high noise still improves one-step over uniform at each H.",
        "",
    ]
    return study_report("tabletop_horizon", rows, claims, summary)


def _pick(rows, H, schedule, fs):
    return [r for r in rows if r["H"] == H and r["schedule"] == schedule and r["fs"] == fs]


def check_claims(rows: list[dict], cfg: DictConfig) -> list[Claim]:
    Hs = sorted({r["H"] for r in rows})
    schedules = list(dict.fromkeys(r["schedule"] for r in rows))
    fss = sorted({r["fs"] for r in rows})
    out = []
    if len(fss) < 2 or len(Hs) < 2:
        return [untestable("needs two fs and two horizons")]
    lo, hi = fss[0], fss[-1]
    for s in schedules:
        adv = {H: paired_text(_pick(rows, H, s, hi), _pick(rows, H, s, lo)) for H in Hs}
        first, last = adv[Hs[0]][0]["diff"], adv[Hs[-1]][0]["diff"]
        out.append(
            Claim.judged(
                f"{s}: the one-step advantage (fs={lo} - fs={hi}) shrinks from H{Hs[0]} to "
                f"H{Hs[-1]}",
                last < first,
                "holds" if last < first else "does not hold",
                "(" + "; ".join(f"H{H}: {t}" for H, (_, t) in adv.items()) + ")",
                sep=" ",
            )
        )
    uniform = schedule_spec("uniform")
    if uniform in schedules:
        c, text = paired_text(_pick(rows, Hs[-1], uniform, hi), _pick(rows, Hs[-1], uniform, lo))
        out.append(
            Claim.judged(
                f"under uniform, fs={hi} outperforms fs={lo} at H{Hs[-1]}",
                c["diff"] < 0,
                "holds" if c["diff"] < 0 else "does not hold",
                f"fs={lo} {text}",
            )
        )
    for s in [x for x in schedules if x != uniform and uniform in schedules]:
        wins, parts = 0, []
        for H in Hs:
            c, text = paired_text(_pick(rows, H, uniform, lo), _pick(rows, H, s, lo))
            wins += c["diff"] >= 0
            parts.append(f"H{H}: {text}")
        every = wins == len(Hs)
        out.append(
            Claim.judged(
                f"{s} beats uniform at fs={lo} at each H",
                True if every else None,  # "holds at k of n": undecided
                "holds" if every else f"holds at {wins} of {len(Hs)}",
                "(" + "; ".join(parts) + ")",
                sep=" ",
            )
        )
    return out
