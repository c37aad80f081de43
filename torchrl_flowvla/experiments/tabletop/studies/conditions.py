"""Condition ablations (the paper's condition-ablations table): the H10 shift(4) policy of
the schedule study with the image, the prompt, the wrist camera or the state removed, one at
a time, two ways: trained without it (``policy.drop=[c]``) and the full model with it masked
out of attention at evaluation (``EvalConfig.mask=[c]``)."""

from __future__ import annotations

import dataclasses
from pathlib import Path

from omegaconf import DictConfig

from torchrl_flowvla.evaluation.tables import (
    plot_suite_trends,
    schedule_table,
    success_rates,
)
from torchrl_flowvla.experiments.claims import Claim
from torchrl_flowvla.policies.config import COMPONENTS

from .cells import check_eval, evaluate, study_report
from .policies import Ledger, PolicySpec, load, schedule_study_policy, train_all, trained_H
from .tables import mean_over_suites, paired_text, paper_rows, suites_of

NAMES = {"image": "no image", "language": "no prompt", "wrist": "no wrist", "state": "no state"}
WAYS = ("drop", "mask")
# The paper's table (standard LIBERO, one-step H10 alpha=4 tiny policy), success %.
PAPER = {
    "full": (96.4, 99.6, 96.8, 85.2),
    "no image": (62.8, 82.4, 53.4, 31.6),
    "no prompt": (81.2, 96.8, 11.0, 56.6),
    "no wrist": (68.4, 95.2, 78.8, 52.6),
    "no state": (0.2, 0.0, 0.4, 0.0),
}


def validate(cfg: DictConfig) -> None:
    c = cfg.conditions
    bad = [x for x in c.components if x not in COMPONENTS]
    if bad or not c.components:
        raise ValueError(
            f"conditions.components names unknown components {bad or '(none)'}; known: "
            f"{list(COMPONENTS)}"
        )
    bad = [w for w in c.ways if w not in WAYS]
    if bad or not c.ways:
        raise ValueError(f"conditions.ways must be drawn from {list(WAYS)}, got {list(c.ways)}")
    full = schedule_study_policy(cfg, c.schedule)
    check_eval(cfg, trained_H(full), fs=list(c.fs), mask=list(c.components))


def run(cfg: DictConfig, run, ledger: Ledger) -> dict:
    c = cfg.conditions
    full = schedule_study_policy(cfg, c.schedule)
    drops = {
        comp: dataclasses.replace(
            full,
            train_dir=str(cfg.conditions_train_dir),
            overrides=(*full.overrides, f"policy.drop=[{comp}]"),
        )
        for comp in c.components
    }
    (full_dir,) = train_all(cfg, ledger, [full])
    drop_specs: list[PolicySpec] = list(drops.values()) if "drop" in c.ways else []
    run_dirs = {
        full: full_dir,
        **dict(zip(drop_specs, train_all(cfg, ledger, drop_specs, optional=True), strict=True)),
    }
    pending = [comp for comp in c.components if "drop" in c.ways and run_dirs[drops[comp]] is None]

    fs = list(c.fs)
    rows = []
    full_policy = load(cfg, full, run_dirs[full])
    rows += evaluate(cfg, ledger, full_policy, run_dirs[full], {"recipe": "full"}, fs=fs)
    for comp in c.components:
        if "mask" in c.ways:
            label = {"recipe": f"{NAMES[comp]} (mask)"}
            rows += evaluate(cfg, ledger, full_policy, run_dirs[full], label, fs=fs, mask=[comp])
        if "drop" in c.ways and comp not in pending:
            spec = drops[comp]
            label = {"recipe": f"{NAMES[comp]} (drop)"}
            rows += evaluate(
                cfg, ledger, load(cfg, spec, run_dirs[spec]), run_dirs[spec], label, fs=fs
            )
    for r in rows:
        r["schedule"] = full.schedule

    suites = suites_of(rows)
    claims = check_claims(rows, suites, fs[0])
    plot_suite_trends(
        rows,
        Path(cfg.out_dir) / "figure_conditions.png",
        recipe_key="recipe",
        title=f"condition ablations, {full.schedule} H{full_policy.config.H} ({run.preset})",
    )
    paper = [
        (name, *(v[k] for k, s in enumerate(("spatial", "object", "goal", "long")) if s in suites))
        for name, v in PAPER.items()
    ]
    summary = [
        f"# tabletop_conditions: condition ablations, preset `{run.preset}`",
        "",
        f"The schedule study's {full.schedule} H{full_policy.config.H} policy (`{run_dirs[full].name}`), and one "
        f"policy per dropped component trained with the same config plus `policy.drop`. "
        f"fs={fs}, r={cfg.closed_loop.replan}; every row runs the same init states and noise.",
        "",
        "## Ours: success (%), Wilson 95% half-width",
        "",
        schedule_table(rows, recipe_key="recipe"),
        *(
            [
                "",
                f"Pending (train_missing=false; not trained yet): {', '.join(f'{NAMES[p]} (drop)' for p in pending)}.",
            ]
            if pending
            else []
        ),
        "",
        "## The paper (standard LIBERO, its condition-ablations table, fs=1)",
        "",
        paper_rows(["condition", *suites], paper),
        "",
    ]
    return study_report(
        "tabletop_conditions", rows, claims, summary, pending=[f"{p} (drop)" for p in pending]
    )


def check_claims(rows: list[dict], suites: list[str], fs: int) -> list[Claim]:
    """No-state near zero; no-image non-trivial; no-prompt hurts goal most (each way)."""
    at = [r for r in rows if r["fs"] == fs]
    by = {}
    for r in at:
        by.setdefault(r["recipe"], []).append(r)
    out = []
    full = by.get("full", [])
    for way in WAYS:
        for component, text, decide in (
            ("state", "no state is catastrophic (near zero; Wilson upper bound <= 15%)",
             lambda s: s["high"] <= 0.15),
            ("image", "no image keeps non-trivial success (Wilson lower bound > 5%)",
             lambda s: s["low"] > 0.05),
        ):  # fmt: skip
            ablated = by.get(f"no {component} ({way})")
            if ablated:
                s = success_rates(ablated, lambda r: "all")["all"]
                holds = decide(s)
                out.append(
                    Claim.judged(
                        f"{text}, {way}",
                        holds,
                        "holds" if holds else "does not hold",
                        f"{100 * s['rate']:.1f}% [{100 * s['low']:.1f}, {100 * s['high']:.1f}]",
                    )
                )
        prompt = by.get(f"no prompt ({way})")
        if prompt and full and len(suites) > 1:
            drops = {}
            for suite in suites:
                a = [r for r in full if r["suite"] == suite]
                b = [r for r in prompt if r["suite"] == suite]
                if a and b:
                    drops[suite] = paired_text(a, b)
            worst = min(drops, key=lambda s: drops[s][0]["diff"])
            verdict = "holds" if worst == "goal" else f"does not hold (worst: {worst})"
            detail = "; ".join(f"{s}: {t}" for s, (_, t) in drops.items())
            out.append(
                Claim.judged(
                    f"no prompt hurts the goal suite most, {way}",
                    worst == "goal",
                    verdict,
                    detail,
                    sep=". ",
                )
            )
    for way in WAYS:
        names = [n for n in by if n.endswith(f"({way})")]
        if names and full:
            base = mean_over_suites(full)
            worse = sum(mean_over_suites(by[n]) < base for n in names)
            why = (
                f"(full {100 * base:.1f}%: "
                + ", ".join(f"{n} {100 * mean_over_suites(by[n]):.1f}%" for n in names)
                + ")"
            )
            text = f"removing any component degrades success, {way}"
            if worse == len(names):
                out.append(Claim.judged(text, True, "holds", why, sep=" "))
            else:  # the sentence names no verdict: undecided, as it has always been read
                sentence = f"{text}: {worse} of {len(names)} degrade {why}"
                out.append(Claim(sentence, None, sentence=sentence))
    return out
