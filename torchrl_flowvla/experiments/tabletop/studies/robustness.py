"""Robustness probes (the paper's LIBERO-Pro analog): the schedule study's shift(4) policy on
each perturbation probe of ``envs/perturbations.py``, fs=1 against fs=10, per suite. A probe
that cannot apply to a suite (``object_colour``, ``swap_positions`` on spatial's identical
blocks) is reported "n/a" there; one that applies to none of the suites is refused."""

from __future__ import annotations

from pathlib import Path

from omegaconf import DictConfig

from torchrl_flowvla._checks import is_int
from torchrl_flowvla.envs import PERTURBATIONS, get_task
from torchrl_flowvla.envs.perturbations import check_perturbation
from torchrl_flowvla.evaluation.tables import EPISODE, result_rows, success_rates
from torchrl_flowvla.experiments.claims import Claim
from torchrl_flowvla.io import save_figure

from .cells import check_eval, evaluate, study_report
from .policies import Ledger, load, schedule_study_policy, train_all, trained_H
from .tables import paired_text

# The paper's LIBERO-Pro cells (full-encoder policy, one-step success %): base suite ->
# swap, object, language, task; and its summary numbers.
PAPER = {
    "spatial": (7.0, 95.2, 63.8, 51.4),
    "object": (0.0, 89.4, 98.2, 9.4),
    "goal": (3.4, 69.6, 76.8, 4.0),
    "long": (0.0, 47.6, 91.6, 0.0),
}
PAPER_SUMMARY = (
    "one-step 44.2% against ten-step 43.5% over all cells; 15 of 16 cells within 5 points"
)
#: LIBERO-Pro's Position test (``SwapPerturbator``: the target's region swapped with another
#: object's), success (%) on each of its four suites: the rates 0.00, 0.00 and 0.08-0.38 of
#: ../shared/notes/anchors.md, in percent as our cells are
LIBERO_PRO_POSITION = {"OpenVLA": "0", "pi0": "0", "pi0.5": "8-38"}
POSITION = "layout_shuffle"
POSITION_SUITE = "object"  # the one suite layout_shuffle applies to


def applicable(cfg: DictConfig, probe: str) -> list[str]:
    """The configured suites on whose every task ``probe`` applies."""
    tasks = cfg.closed_loop.tasks
    out = []
    for suite in cfg.closed_loop.suites:
        try:
            for t in tasks if tasks is not None else range(10):
                check_perturbation(get_task(suite, int(t)), probe)
        except ValueError:
            continue
        out.append(suite)
    return out


def validate(cfg: DictConfig) -> None:
    probes = list(cfg.robustness.probes)
    bad = [p for p in probes if p not in PERTURBATIONS]
    if bad or not probes:
        raise ValueError(
            f"robustness.probes names unknown probes {bad or '(none)'}; known: {list(PERTURBATIONS)}"
        )
    H = trained_H(schedule_study_policy(cfg, cfg.robustness.schedule))
    for p in probes:
        suites = applicable(cfg, p)
        if not suites:
            raise ValueError(
                f"probe {p!r} cannot apply to any of the suites {list(cfg.closed_loop.suites)} "
                "(its target and obj1 are identical there)"
            )
        check_eval(cfg, H, suites=suites, perturbation=p)
    n = cfg.robustness.position_init_states
    if cfg.robustness.position_schedules and (not is_int(n) or n < 1):
        raise ValueError(f"robustness.position_init_states must be an integer >= 1, got {n!r}")
    for schedule in cfg.robustness.position_schedules:
        spec = schedule_study_policy(cfg, schedule)
        check_eval(cfg, trained_H(spec), **position_fields(cfg))


def position_fields(cfg: DictConfig) -> dict:
    """The ``layout_shuffle`` cell's fields over ``cfg.closed_loop``: the object suite,
    ``position_init_states`` per task."""
    return {
        "suites": [POSITION_SUITE],
        "perturbation": POSITION,
        "init_states": int(cfg.robustness.position_init_states),
    }


def run(cfg: DictConfig, run, ledger: Ledger) -> dict:
    spec = schedule_study_policy(cfg, cfg.robustness.schedule)
    position = [schedule_study_policy(cfg, s) for s in cfg.robustness.position_schedules]
    specs = list(dict.fromkeys([spec, *position]))  # each policy trained once
    dirs = dict(zip(specs, train_all(cfg, ledger, specs), strict=True))
    run_dir, position_dirs = dirs[spec], [dirs[p] for p in position]
    policy = load(cfg, spec, run_dir)
    rows = []
    for p in cfg.robustness.probes:
        rows += evaluate(
            cfg,
            ledger,
            policy,
            run_dir,
            {"schedule": spec.schedule, "probe": p},
            suites=applicable(cfg, p),
            perturbation=p,
        )
    position_rows = []
    for pspec, pdir in zip(position, position_dirs, strict=True):
        position_rows += evaluate(
            cfg,
            ledger,
            load(cfg, pspec, pdir),
            pdir,
            {"schedule": pspec.schedule, "probe": POSITION},
            **position_fields(cfg),
        )
    claims, table = check_claims(rows, list(cfg.closed_loop.suites))
    plot(rows, list(cfg.closed_loop.suites), Path(cfg.out_dir) / "figure_robustness.png")
    summary = [
        f"# tabletop_robustness: perturbation probes, preset `{run.preset}`",
        "",
        f"The schedule study's {spec.schedule} H{policy.config.H} policy (`{run_dir.name}`), no retraining; "
        f"{cfg.closed_loop.init_states} init states per task, tasks {list(cfg.closed_loop.tasks)}; "
        "fs=1 and fs=10 on the same init states and noise (paired).",
        "",
        *table,
        "",
        "## The paper (LIBERO-Pro, full-encoder policy, one-step success %)",
        "",
        "| base suite | swap | object | language | task |",
        "|---|---|---|---|---|",
        *[f"| {s} | " + " | ".join(f"{v:.1f}" for v in vals) + " |" for s, vals in PAPER.items()],
        "",
        f"Its summary: {PAPER_SUMMARY}. Our nearest probes: swap_positions (swap), "
        "object_colour (object), paraphrase (language), changed_task (task).",
        "",
        *position_lines(position_rows),
    ]
    report = study_report("tabletop_robustness", rows, claims, summary, recipe_key="probe")
    report["rows"] += result_rows(
        position_rows, experiment="tabletop_robustness_position", recipe_key="schedule"
    )
    return report


def position_lines(rows: list[dict]) -> list[str]:
    """The ``layout_shuffle`` cells (one per schedule) beside LIBERO-Pro's Position test:
    success per fs (Wilson 95%) and fs=1 against fs=10, paired."""
    if not rows:
        return []
    fss = sorted({r["fs"] for r in rows})
    lo, hi = fss[0], fss[-1]
    first = rows[0]["schedule"]
    n = sum(r["schedule"] == first and r["fs"] == lo for r in rows)
    lines = [
        f"## Beside LIBERO-Pro's Position: `{POSITION}` on the {POSITION_SUITE} suite",
        "",
        f"A fresh permutation of the object slots on every init state ({n} episodes per "
        "cell, paired over fs). LIBERO-Pro swaps the target's region with another object's.",
        "",
        "| policy | "
        + " | ".join(f"fs={fs} success (%)" for fs in fss)
        + f" | fs={lo} - fs={hi} (points), McNemar p |",
        "|---|" + "---|" * (len(fss) + 1),
    ]
    rates = success_rates(rows, lambda r: (r["schedule"], r["fs"]))
    for schedule in dict.fromkeys(r["schedule"] for r in rows):
        mine = [r for r in rows if r["schedule"] == schedule]
        a = [r for r in mine if r["fs"] == hi]
        b = [r for r in mine if r["fs"] == lo]
        c, _ = paired_text(a, b)
        cells = [
            f"{100 * rates[(schedule, fs)]['rate']:.1f} [{100 * rates[(schedule, fs)]['low']:.0f}, "
            f"{100 * rates[(schedule, fs)]['high']:.0f}]"
            for fs in fss
        ]
        lines.append(
            f"| ours, {schedule} | "
            + " | ".join(cells)
            + f" | {100 * c['diff']:+.1f} (p={c['p_value']:.2g}) |"
        )
    for model, rate in LIBERO_PRO_POSITION.items():
        lines.append(
            f"| LIBERO-Pro Position, {model} (its own decoding; the range over its four suites) | {rate} |"
            + " |" * len(fss)
        )
    return [*lines, ""]


def check_claims(rows: list[dict], suites: list[str]) -> tuple[list[Claim], list[str]]:
    fss = sorted({r["fs"] for r in rows})
    lo, hi = fss[0], fss[-1]
    probes = list(dict.fromkeys(r["probe"] for r in rows))
    rates = success_rates(rows, lambda r: (r["probe"], r["fs"], r["suite"]))
    head = "| probe | " + " | ".join(suites) + " |"
    sep = "|---|" + "---|" * len(suites)
    one = [f"## fs={lo} success (%), Wilson 95% interval", "", head, sep]
    diff = [f"## fs={lo} - fs={hi} (points), paired, exact McNemar p", "", head, sep]
    within, n, rows_lo, rows_hi = 0, 0, [], []
    for p in probes:
        cells_one, cells_diff = [], []
        for s in suites:
            a = [r for r in rows if r["probe"] == p and r["suite"] == s and r["fs"] == hi]
            b = [r for r in rows if r["probe"] == p and r["suite"] == s and r["fs"] == lo]
            if not a or not b:
                cells_one.append("n/a")
                cells_diff.append("n/a")
                continue
            c = rates[(p, lo, s)]
            cells_one.append(f"{100 * c['rate']:.0f} [{100 * c['low']:.0f}, {100 * c['high']:.0f}]")
            cmp, _ = paired_text(a, b)
            cells_diff.append(f"{100 * cmp['diff']:+.0f} (p={cmp['p_value']:.2g})")
            n += 1
            within += abs(cmp["diff"]) <= 0.05 + 1e-9
            rows_lo += b
            rows_hi += a
        one.append(f"| {p} | " + " | ".join(cells_one) + " |")
        diff.append(f"| {p} | " + " | ".join(cells_diff) + " |")
    claims = []
    if n:
        c, text = paired_text(rows_hi, rows_lo, keys=("probe", *EPISODE))  # pooled cells
        holds = bool(c["diff"] >= 0 or c["p_value"] >= 0.05)
        claims.append(
            Claim.judged(
                "one-step is not more brittle (criterion: fs=1 not significantly below fs=10 "
                "over all cells, paired; the paper: 15 of 16 cells within 5 points)",
                holds,
                "holds" if holds else "does not hold",
                f"{within} of {n} cells within 5 points; over all cells fs={lo} {text}",
            )
        )
    return claims, [*one, "", *diff]


def plot(rows: list[dict], suites: list[str], path: Path) -> Path:
    """Heatmaps: fs=1 success per (probe, suite), and fs=1 - fs=10."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    fss = sorted({r["fs"] for r in rows})
    probes = list(dict.fromkeys(r["probe"] for r in rows))
    rates = success_rates(rows, lambda r: (r["probe"], r["fs"], r["suite"]))
    one = np.full((len(probes), len(suites)), np.nan)
    gap = np.full_like(one, np.nan)
    for i, p in enumerate(probes):
        for j, s in enumerate(suites):
            if (p, fss[0], s) in rates and (p, fss[-1], s) in rates:
                one[i, j] = 100 * rates[(p, fss[0], s)]["rate"]
                gap[i, j] = one[i, j] - 100 * rates[(p, fss[-1], s)]["rate"]
    fig, axes = plt.subplots(1, 2, figsize=(9, 0.45 * len(probes) + 1.6))
    for ax, data, title, cmap, lim in (
        (axes[0], one, f"fs={fss[0]} success (%)", "viridis", (0, 100)),
        (axes[1], gap, f"fs={fss[0]} - fs={fss[-1]} (points)", "coolwarm", (-30, 30)),
    ):
        im = ax.imshow(data, cmap=cmap, vmin=lim[0], vmax=lim[1], aspect="auto")
        for (i, j), v in np.ndenumerate(data):
            ax.text(
                j, i, "n/a" if np.isnan(v) else f"{v:.0f}", ha="center", va="center", fontsize=7
            )
        ax.set_xticks(range(len(suites)), suites)
        ax.set_yticks(range(len(probes)), probes, fontsize=7)
        ax.set_title(title, fontsize=9)
        fig.colorbar(im, ax=ax, fraction=0.05)
    fig.tight_layout()
    out = save_figure(fig, path, dpi=120)
    plt.close(fig)
    return out
