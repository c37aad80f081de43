"""Replanning (the paper's H10 replanning table): the schedule study's five policies on the
long suite, executing r in {1, 2, 5, 10} actions of each chunk before the next query, at
fs=1 and fs=10. No retraining: the policies are the schedule study's (cache hits)."""

from __future__ import annotations

from pathlib import Path

from omegaconf import DictConfig

from torchrl_flowvla._checks import is_int
from torchrl_flowvla.components import schedule_spec
from torchrl_flowvla.evaluation.tables import paired_table, rate_cell, result_rows, success_rates
from torchrl_flowvla.experiments.claims import Claim, untestable

from .cells import check_eval, evaluate, long_cell
from .policies import Ledger, load, schedule_study_policy, train_all, trained_H
from .tables import paired_text, paper_rows, plot_rate_lines

PAPER_R = (1, 2, 5, 10)
# The paper's H10 replanning table (LIBERO-Long, success %): (recipe, fs) -> r=1, 2, 5, 10.
PAPER = {
    ("uniform", 1): (32.0, 38.4, 72.8, 70.2),
    ("uniform", 10): (55.0, 58.0, 80.2, 80.8),
    ("shift(3.0, uniform)", 1): (24.0, 33.2, 79.2, 78.0),
    ("shift(3.0, uniform)", 10): (15.6, 25.4, 52.4, 52.4),
    ("shift(4.0, uniform)", 1): (33.0, 45.0, 86.2, 85.2),
    ("shift(4.0, uniform)", 10): (18.0, 29.0, 66.8, 63.4),
    ("shift(8.0, uniform)", 1): (29.4, 39.8, 81.4, 78.0),
    ("shift(8.0, uniform)", 10): (3.4, 7.0, 22.6, 22.6),
    ("pure_noise", 1): (23.2, 33.2, 73.6, 72.8),
}


def _rs(cfg) -> list[int]:
    rs = list(cfg.replan.r)
    for r in rs:
        if not is_int(r) or r < 1:
            raise ValueError(f"replan.r must list integers >= 1, got {r!r}")
    if not rs or len(set(rs)) != len(rs):
        raise ValueError(f"replan.r must list distinct values, got {rs}")
    return rs


def _fs(cfg, spec: str) -> list[int]:
    one = {schedule_spec(s) for s in cfg.replan.one_step_only}
    return [1] if spec in one else list(cfg.fs)


def validate(cfg: DictConfig) -> None:
    for s in cfg.replan.schedules:
        spec = schedule_study_policy(cfg, s)
        H = trained_H(spec)
        for r in _rs(cfg):
            if r > H:
                raise ValueError(
                    f"replan.r={r} exceeds the horizon H={H} of the {spec.schedule} policy"
                )
            check_eval(cfg, H, **long_cell(cfg, H, replan=r, fs=_fs(cfg, spec.schedule)))


def run(cfg: DictConfig, run, ledger: Ledger) -> dict:
    specs = [schedule_study_policy(cfg, s) for s in cfg.replan.schedules]
    run_dirs = train_all(cfg, ledger, specs)
    rows = []
    for spec, d in zip(specs, run_dirs, strict=True):
        policy = load(cfg, spec, d)
        H = policy.config.H
        for r in _rs(cfg):
            label = {"schedule": spec.schedule}
            rows += evaluate(
                cfg,
                ledger,
                policy,
                d,
                label,
                **long_cell(cfg, H, replan=r, fs=_fs(cfg, spec.schedule)),
            )
    rs = _rs(cfg)
    claims = check_claims(rows, rs)
    plot_rate_lines(
        rows,
        "r",
        Path(cfg.out_dir) / "figure_replan.png",
        log_x=True,
        xlabel="replan steps r (actions executed per query)",
        title=f"replanning on {cfg.long.suite}",
    )
    cells = success_rates(rows, lambda r: (r["schedule"], r["fs"], r["r"]))
    lines = [
        "| schedule | fs | " + " | ".join(f"r={r}" for r in rs) + " |",
        "|---|---|" + "---|" * len(rs),
    ]
    for s in dict.fromkeys(r["schedule"] for r in rows):
        for fs in sorted({r["fs"] for r in rows if r["schedule"] == s}):
            lines.append(
                f"| {s} | {fs} | " + " | ".join(rate_cell(cells.get((s, fs, r))) for r in rs) + " |"
            )
    summary = [
        f"# tabletop_replan: H10 replanning on the {cfg.long.suite} suite, preset `{run.preset}`",
        "",
        f"The schedule study's policies (no retraining) on {cfg.long.suite} tasks "
        f"{list(cfg.long.tasks)}, {cfg.closed_loop.init_states} init states each; every cell "
        "runs the same init states and noise seeds.",
        "",
        "## Ours: success (%), Wilson 95% half-width",
        "",
        *lines,
        "",
        *paired_sections(rows, rs),
        "## The paper (LIBERO-Long, its H10 replanning table)",
        "",
        paper_rows(
            ["schedule", "fs", *(f"r={r}" for r in PAPER_R)],
            [(s, fs, *v) for (s, fs), v in PAPER.items()],
        ),
        "",
        "## The paper's claims at this scale",
        "",
        *[f"- {c}" for c in claims],
    ]
    out_rows = []
    for r in rs:
        out_rows += result_rows([x for x in rows if x["r"] == r], experiment="tabletop_replan")
    return {"rows": out_rows, "claims": claims, "summary": summary}


def paired_sections(rows: list[dict], rs: list[int]) -> list[str]:
    """fs=1 against fs=10 at each r, paired (exact McNemar)."""
    fss = sorted({r["fs"] for r in rows})
    if len(fss) < 2:
        return []
    out = []
    for r in rs:
        mine = [x for x in rows if x["r"] == r]
        out += [
            f"## Paired fs={fss[0]} against fs={fss[-1]} at r={r}",
            "",
            paired_table(mine, fss[0], fss[-1]),
            "",
        ]
    return out


def check_claims(rows: list[dict], rs: list[int]) -> list[Claim]:
    """An unfavorable interval (r=1) looks substantially worse than r=H, paired."""
    lo, hi = min(rs), max(rs)
    if lo == hi:
        return [untestable("needs two replanning intervals")]
    worse, parts, n = 0, [], 0
    for s in dict.fromkeys(r["schedule"] for r in rows):
        for fs in sorted({r["fs"] for r in rows if r["schedule"] == s}):
            a = [r for r in rows if r["schedule"] == s and r["fs"] == fs and r["r"] == hi]
            b = [r for r in rows if r["schedule"] == s and r["fs"] == fs and r["r"] == lo]
            if a and b:
                c, text = paired_text(a, b)
                n += 1
                worse += c["diff"] < 0
                parts.append(f"{s} fs={fs}: r={lo} {text}")
    return [
        Claim.judged(
            f"a checkpoint looks worse under r={lo} than under r={hi} (the paper: every recipe)",
            True if worse == n else None,  # "holds for k of n": undecided
            "holds" if worse == n else f"holds for {worse} of {n}",
            "(" + "; ".join(parts) + ")",
            sep=" ",
        )
    ]
