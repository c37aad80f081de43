"""The paper's H10 time-schedule table on the tabletop suites (its Table of time-schedule
controls), with paired one-step against ten-step comparisons.

  1. one policy per time schedule (uniform, shift(3), shift(4), shift(8), pure noise), each
     a ``tabletop_vla`` run: trained once, cached by its config hash, resumed if killed;
  2. each evaluated closed-loop at fs=1 and fs=10 (pure noise at fs=1 only, as in the
     paper) with r = H = 10 on the same init states and decoding noise; every cell is cached
     and resumable per episode;
  3. the table (recipe x fs rows, suite columns, Wilson intervals) beside the paper's, the
     paired fs comparisons (exact McNemar), the suite-wise figure, and the paper's four
     claims checked with paired tests.

Paper coordinate: ``t = 0`` is noise, ``t = 1`` is data.

    python recipes/tabletop_schedules/run.py preset=ci|cpu|paper data_path=... out_dir=...
    python -m torchrl_flowvla.experiments.tabletop.schedules preset=ci|cpu|paper data_path=... out_dir=...   # the same
"""

from __future__ import annotations

import json
from pathlib import Path

from omegaconf import DictConfig, OmegaConf

from torchrl_flowvla._checks import is_int
from torchrl_flowvla.components import schedule_spec
from torchrl_flowvla.data.tabletop_dataset import dataset_suite_version
from torchrl_flowvla.envs import SUITES
from torchrl_flowvla.envs.suites import resolve_suite_version
from torchrl_flowvla.evaluation.closed_loop import Evaluator
from torchrl_flowvla.evaluation.config import EvalConfig
from torchrl_flowvla.evaluation.tables import (
    paired_comparison,
    paired_table,
    plot_suite_trends,
    rate_cell,
    result_rows,
    schedule_table,
    success_rates,
)
from torchrl_flowvla.experiments import tabletop
from torchrl_flowvla.experiments.claims import Claim
from torchrl_flowvla.experiments.recipe import Run, recipe_main
from torchrl_flowvla.experiments.tabletop.keys import cell_key
from torchrl_flowvla.io import atomic_write_text
from torchrl_flowvla.policies.checkpoint import load_policy
from torchrl_flowvla.training.records import training_seconds

# The paper's H10 time-schedule table (standard LIBERO, success %), for comparison only.
PAPER = {
    ("uniform", 1): (88.8, 92.8, 90.2, 70.2),
    ("uniform", 10): (96.6, 96.2, 93.2, 80.8),
    ("shift(3.0, uniform)", 1): (95.8, 97.0, 94.4, 78.0),
    ("shift(3.0, uniform)", 10): (91.6, 96.2, 82.2, 52.4),
    ("shift(4.0, uniform)", 1): (96.4, 99.6, 96.8, 85.2),
    ("shift(4.0, uniform)", 10): (93.4, 96.8, 91.4, 63.4),
    ("shift(8.0, uniform)", 1): (95.6, 99.0, 94.0, 78.0),
    ("shift(8.0, uniform)", 10): (78.4, 40.0, 56.6, 22.6),
    ("pure_noise", 1): (96.0, 97.8, 96.2, 72.8),
}


def eval_fields(cfg: DictConfig, schedule: str) -> dict:
    fs = [1] if schedule in cfg.one_step_only else cfg.fs
    c = OmegaConf.to_container(cfg.closed_loop, resolve=True)
    unset = {"suite_version": None, "noise_scale": 1.0}  # left to the run (its demos' version)
    c = {k: v for k, v in c.items() if not (k in unset and v == unset[k])}
    return {**c, "fs": [int(f) for f in fs]}


def validate(cfg: DictConfig) -> None:
    """Every schedule and the evaluation are checked before any training starts. The
    config boundary: ``schedules``, ``seed_schedules`` and ``one_step_only`` hold their
    canonical specs after (each parsed here, once)."""
    if not cfg.schedules:
        raise ValueError("schedules is empty")
    if not is_int(cfg.parallel_runs) or cfg.parallel_runs < 1:
        raise ValueError(f"parallel_runs must be an integer >= 1, got {cfg.parallel_runs!r}")
    for name in ("schedules", "seed_schedules", "one_step_only"):
        try:
            cfg[name] = [schedule_spec(s) for s in cfg[name]]
        except (TypeError, ValueError) as err:
            raise ValueError(f"{name}={list(cfg[name])!r}: {err}") from None
    specs = list(cfg.schedules)
    if len(set(specs)) != len(specs):
        raise ValueError(f"schedules lists one schedule twice: {specs}")
    for schedule in specs:
        fields = eval_fields(cfg, schedule)
        fields["suite_version"] = resolve_suite_version(
            fields.get("suite_version"), dataset_suite_version(cfg.data_path)
        )  # the cell's, else the demos' (each run resolves it so from its opened dataset)
        EvalConfig(**{k: v for k, v in fields.items() if k != "videos"}, videos=0)
    for override in cfg.train_overrides:
        if "=" not in str(override):
            raise ValueError(f"train_overrides entries are key=value, got {override!r}")
    seed_specs(cfg)
    headline_cells(cfg)
    if cfg.headline and (
        not is_int(cfg.headline_init_states) or cfg.headline_init_states < 1
    ):  # EvalConfig bounds it above (the seeded init states)
        raise ValueError(
            f"headline_init_states must be an integer >= 1, got {cfg.headline_init_states!r}"
        )
    for schedule, fss in headline_cells(cfg).items():
        EvalConfig(**headline_fields(cfg, schedule, fss), videos=0)


def seed_specs(cfg: DictConfig) -> list[tuple[str, int]]:
    """The extra trainings: ``(schedule spec, train.seed)`` for every seed of
    ``extra_seeds`` and schedule of ``seed_schedules`` (each one of ``schedules``)."""
    seeds = list(cfg.extra_seeds)
    bad = [s for s in seeds if not is_int(s) or s < 0]
    if bad or len(set(seeds)) != len(seeds):
        raise ValueError(f"extra_seeds must be distinct integers >= 0, got {seeds}")
    if not seeds:
        return []
    specs, mine = list(cfg.schedules), list(cfg.seed_schedules)
    missing = [s for s in mine if s not in specs]
    if missing or not mine:
        raise ValueError(
            f"seed_schedules must name schedules of the study {specs}, got "
            f"{list(cfg.seed_schedules)}"
        )
    base = int(run_config(cfg, mine[0], Path(cfg.out_dir)).train.seed)
    if base in seeds:
        raise ValueError(f"extra_seeds holds {base}, the preset's own train.seed")
    return [(spec, int(seed)) for seed in seeds for spec in mine]


def headline_cells(cfg: DictConfig) -> dict[str, list[int]]:
    """``headline`` (``schedule@fs`` entries) as ``{schedule spec: [fs, ...]}``: each
    schedule's fs share one cell, so its fs pair on the same episodes."""
    specs = list(cfg.schedules)
    out: dict[str, list[int]] = {}
    for entry in cfg.headline:
        schedule, at, fs = str(entry).rpartition("@")
        if not at or not fs.isdigit():
            raise ValueError(f"headline entries are schedule@fs, e.g. shift(4)@1, got {entry!r}")
        spec = schedule_spec(schedule)
        if spec not in specs or int(fs) not in eval_fields(cfg, spec)["fs"]:
            raise ValueError(
                f"headline cell {entry!r} is not a cell of the study (schedules {specs}, "
                f"fs {list(cfg.fs)}; {list(cfg.one_step_only)} at fs=1 only)"
            )
        if int(fs) in out.setdefault(spec, []):
            raise ValueError(f"headline lists {entry!r} twice")
        out[spec].append(int(fs))
    return {spec: sorted(fss) for spec, fss in out.items()}


def headline_fields(cfg: DictConfig, schedule: str, fss: list[int]) -> dict:
    """The EvalConfig fields of one schedule's headline cell: the study's cell on
    ``headline_init_states`` init states, at ``fss``, ``parallel_runs`` env workers (the
    trainings are done by then)."""
    fields = eval_fields(cfg, schedule)
    fields.pop("videos", None)
    fields.pop("init_indices", None)
    fields["suite_version"] = resolve_suite_version(
        fields.get("suite_version"), dataset_suite_version(cfg.data_path)
    )
    return {
        **fields,
        "fs": list(fss),
        "init_states": cfg.headline_init_states,
        "workers": int(cfg.parallel_runs),
    }


def run_config(
    cfg: DictConfig, schedule: str, out_dir: Path, seed: int | None = None
) -> DictConfig:
    """The ``tabletop_vla`` config of one schedule's policy and its closed-loop cell;
    ``seed``: another ``train.seed`` than the preset's."""
    fields = {
        "schedule": schedule,
        "out_dir": str(out_dir / "train"),
        "data.path": str(cfg.data_path),
        "device": str(cfg.device),
        "threads": cfg.threads,
        "logger": "none",
        "closed_loop": eval_fields(cfg, schedule),
    }
    if seed is not None:
        fields["train.seed"] = int(seed)
    return tabletop.compose_config(
        str(cfg.train_preset), [str(o) for o in cfg.train_overrides], fields
    )


def read_episodes(ev_dir: Path) -> list[dict]:
    return [json.loads(line) for line in (ev_dir / "episodes.jsonl").read_text().splitlines()]


def paper_table(suites: list[str]) -> str:
    cols = [SUITES.index(s) for s in suites]
    lines = ["| schedule | fs | " + " | ".join(suites) + " |", "|---|---|" + "---|" * len(suites)]
    for (schedule, fs), values in PAPER.items():
        lines.append(
            f"| {schedule} | {fs} | " + " | ".join(f"{values[c]:.1f}" for c in cols) + " |"
        )
    return "\n".join(lines)


def first_bar(rows: list[dict], bar: float = 0.6) -> str:
    """The issue's first bar: uniform at fs=10 must reach ``bar`` mean success over spatial,
    object and goal (the mean of the suite rates) before the table counts as a result."""
    rates = success_rates(
        [r for r in rows if r["schedule"] == "uniform" and r["fs"] == 10], lambda r: r["suite"]
    )
    suites = [s for s in ("spatial", "object", "goal") if s in rates]
    if not suites:
        return "First bar: no uniform fs=10 cell on spatial, object or goal yet."
    mean = sum(rates[s]["rate"] for s in suites) / len(suites)
    verdict = "met" if mean >= bar else "NOT met: the table below is not yet a result"
    detail = ", ".join(f"{s} {100 * rates[s]['rate']:.1f}" for s in suites)
    return (
        f"First bar (uniform, fs=10, mean over {', '.join(suites)} >= {100 * bar:.0f}%): "
        f"{100 * mean:.1f}% ({detail}): {verdict}."
    )


def cmp(a: list[dict], b: list[dict]) -> tuple[dict, str]:
    """``b`` against ``a`` on the same episodes: the paired comparison and its sentence."""
    c = paired_comparison(a, b)  # b - a
    return c, (
        f"{100 * c['rate_b']:.1f}% vs {100 * c['rate_a']:.1f}% "
        f"(diff {100 * c['diff']:+.1f} [{100 * c['diff_low']:+.1f}, {100 * c['diff_high']:+.1f}], "
        f"McNemar p={c['p_value']:.3g}, n={c['n']})"
    )


def matches_or_beats(text: str, a: list[dict], b: list[dict], prefix: str) -> Claim:
    """``text``: ``b`` matches or beats ``a`` (not significantly worse, paired)."""
    c, why = cmp(a, b)
    holds = bool(c["diff"] >= 0 or c["p_value"] >= 0.05)
    return Claim.judged(text, holds, "holds" if holds else "fails", f"{prefix}{why}")


def claims(rows: list[dict]) -> list[Claim]:
    """The paper's four claims, each decided on our episodes with a paired test (its
    sentence, ``str(claim)``, is what ``results.json`` and the summary hold)."""
    by = {}
    for r in rows:
        by.setdefault((r["schedule"], r["fs"]), []).append(r)
    out = []
    uniform1, uniform10 = by.get(("uniform", 1)), by.get(("uniform", 10))

    shifts = [s for s, fs in by if s.startswith("shift(") and fs == 1]
    if uniform1 and shifts:
        parts, better = [], 0
        for s in shifts:
            c, text = cmp(uniform1, by[(s, 1)])
            better += c["diff"] > 0 and c["p_value"] < 0.05
            parts.append(f"{s}: {text}")
        every = better == len(shifts)
        out.append(
            Claim.judged(
                "(1) high-noise training improves fs=1 over uniform fs=1",
                True if every else None,  # "holds for k of n": undecided
                "holds" if every else f"holds for {better} of {len(shifts)}",
                "(significant at p<0.05). " + "; ".join(parts),
                sep=" ",
            )
        )
    s4 = "shift(4.0, uniform)"
    if (s4, 1) in by and (s4, 10) in by:
        text = "(2) under shift(4), fs=1 matches or beats fs=10"
        out.append(matches_or_beats(text, by[(s4, 10)], by[(s4, 1)], "fs=1 "))
    drops = {}
    for s in shifts:
        if (s, 10) in by and uniform10:
            c, _ = cmp(uniform10, by[(s, 10)])
            drops[s] = c["diff"]
    if drops and any(s.startswith("shift(8") for s in drops):
        worst = min(drops, key=drops.get)
        detail = ", ".join(f"{s}: {100 * d:+.1f}" for s, d in drops.items())
        holds = worst.startswith("shift(8")
        out.append(
            Claim.judged(
                "(3) shift(8) hurts fs=10 most",
                holds,
                "holds" if holds else "fails",
                f"(fs=10 change against uniform fs=10: {detail})",
                sep=" ",
            )
        )
    if ("pure_noise", 1) in by and uniform1:
        c, text = cmp(uniform1, by[("pure_noise", 1)])
        holds = bool(c["diff"] >= 0 or c["p_value"] >= 0.05)
        out.append(
            Claim.judged(
                "(4) pure noise is competitive at one step (not significantly below uniform fs=1)",
                holds,
                "holds" if holds else "fails",
                f"pure noise {text}",
            )
        )
    return out


def seed_label(schedule: str, seed: int) -> str:
    """The schedule column of another training seed's rows."""
    return f"{schedule} [train.seed={seed}]"


def seed_lines(rows: list[dict], seed_rows: list[dict]) -> list[str]:
    """Each extra seed beside the preset's on the same episodes, per fs: both rates and
    the paired difference (exact McNemar), the training noise the table's differences
    stand against."""
    if not seed_rows:
        return []
    lines = [
        "## Training seeds: the same schedule trained again (the table's rows are seed 0)",
        "",
        "| schedule | fs | preset's seed | other seed | seed difference (other - preset's) "
        "[95% CI] | McNemar p | n |",
        "|---|---|---|---|---|---|---|",
    ]
    for label in dict.fromkeys(r["schedule"] for r in seed_rows):
        schedule = label.rpartition(" [")[0]
        for fs in sorted({r["fs"] for r in seed_rows if r["schedule"] == label}):
            a = [r for r in rows if r["schedule"] == schedule and r["fs"] == fs]
            b = [r for r in seed_rows if r["schedule"] == label and r["fs"] == fs]
            c = paired_comparison(a, b)
            lines.append(
                f"| {label} | {fs} | {100 * c['rate_a']:.1f} | {100 * c['rate_b']:.1f} | "
                f"{100 * c['diff']:+.1f} [{100 * c['diff_low']:+.1f}, "
                f"{100 * c['diff_high']:+.1f}] | {c['p_value']:.3g} | {c['n']} |"
            )
    return [*lines, "", "Per suite:", "", schedule_table(seed_rows), ""]


def evaluate_headline(cfg: DictConfig, run_dirs: dict[str, Path]) -> list[dict]:
    """The headline cells (``cfg.headline``) on each trained policy, cached and resumable
    per episode under ``<run>/closed_loop/<cell key>/`` (the key of the recipe's own cell
    with these fields), rows labelled with the schedule."""
    rows = []
    for schedule, fss in headline_cells(cfg).items():
        config = EvalConfig(**headline_fields(cfg, schedule, fss), videos=0)
        run_dir = run_dirs[schedule]
        ev_dir = run_dir / "closed_loop" / cell_key(config)
        print(f"[tabletop_schedules] headline {schedule} fs={fss} -> {ev_dir}", flush=True)
        policy = load_policy(run_dir / "policy.pt", cfg.device)
        label = {"schedule": schedule}
        rows += Evaluator(policy, config, ev_dir, label=label, threads=1).run()
    return rows


def _pairs(headline: list[dict]) -> list[tuple[tuple[str, int], tuple[str, int]]]:
    cells = list(dict.fromkeys((r["schedule"], r["fs"]) for r in headline))
    return [(a, b) for i, a in enumerate(cells) for b in cells[i + 1 :]]


def headline_claims(headline: list[dict]) -> list[Claim]:
    """The paper's headline on the headline cells: shift(4) at fs=1 matches or beats uniform
    at fs=10, and claim (2) again (a paired test each)."""
    by = {}
    for r in headline:
        by.setdefault((r["schedule"], r["fs"]), []).append(r)
    s4, out = "shift(4.0, uniform)", []
    if (s4, 1) in by and ("uniform", 10) in by:
        text = "(H) on the headline cells, shift(4) at fs=1 matches or beats uniform at fs=10"
        out.append(matches_or_beats(text, by[("uniform", 10)], by[(s4, 1)], "shift(4) fs=1 "))
    if (s4, 1) in by and (s4, 10) in by:
        out += [
            Claim.judged(
                f"{c.text} (headline cells)", c.holds, "holds" if c.holds else "fails", c.why
            )
            for c in claims([*by[(s4, 1)], *by[(s4, 10)]])
        ]
    return out


def headline_lines(headline: list[dict]) -> list[str]:
    """The headline cells' table and every pair of them compared on the same episodes."""
    if not headline:
        return []
    n = len({(r["suite"], r["task"], r["init_index"]) for r in headline})
    lines = [
        f"## Headline cells: {n} episodes each (init states 0..{max(r['init_index'] for r in headline)})",
        "",
        schedule_table(headline),
        "",
        "| cell a | cell b | a | b | diff (b - a) [95% CI] | McNemar p | n |",
        "|---|---|---|---|---|---|---|",
    ]
    for a, b in _pairs(headline):
        ra = [r for r in headline if (r["schedule"], r["fs"]) == a]
        rb = [r for r in headline if (r["schedule"], r["fs"]) == b]
        c = paired_comparison(ra, rb)
        lines.append(
            f"| {a[0]} fs={a[1]} | {b[0]} fs={b[1]} | {100 * c['rate_a']:.1f} | "
            f"{100 * c['rate_b']:.1f} | {100 * c['diff']:+.1f} [{100 * c['diff_low']:+.1f}, "
            f"{100 * c['diff_high']:+.1f}] | {c['p_value']:.3g} | {c['n']} |"
        )
    return [*lines, "", *[f"- {c}" for c in headline_claims(headline)], ""]


@recipe_main("tabletop_schedules", validate)
def main(cfg: DictConfig, run: Run) -> None:
    out_dir = run.out_dir

    # 1-2. one policy per schedule and its closed-loop cells (each cached and resumable)
    specs = list(cfg.schedules)
    seeds = seed_specs(cfg)
    cfgs = [run_config(cfg, spec, out_dir) for spec in specs]
    cfgs += [run_config(cfg, spec, out_dir, seed) for spec, seed in seeds]
    done = []
    if not (Path(cfg.data_path) / "manifest.json").exists():  # the first run writes the demos,
        done = tabletop.train_many(cfgs[:1], evaluate=True)  # alone (no two writers)
    done += tabletop.train_many(cfgs[len(done) :], int(cfg.parallel_runs), evaluate=True)
    ev_dirs = [ev_dir for _, ev_dir in done[: len(specs)]]
    rows = []
    for schedule, ev_dir in zip(specs, ev_dirs, strict=True):
        rows += read_episodes(ev_dir)
        print(f"[tabletop_schedules] {schedule}: {len(read_episodes(ev_dir))} episodes ({ev_dir})")
    seed_rows = [
        {**r, "schedule": seed_label(spec, seed)}
        for (spec, seed), (_, ev_dir) in zip(seeds, done[len(specs) :], strict=True)
        for r in read_episodes(ev_dir)
    ]
    headline = evaluate_headline(cfg, dict(zip(specs, [d for d, _ in done], strict=False)))

    # 3. tables, figure, the paper's numbers and its claims
    suites = [s for s in SUITES if s in {r["suite"] for r in rows}]
    fss = sorted({r["fs"] for r in rows})
    policies = [run_dir for run_dir, _ in done]
    training_s = sum(
        training_seconds(json.loads((p / "results.json").read_text())) for p in policies
    )
    episodes_s = sum(float(r.get("wall_s", 0.0)) for r in rows + seed_rows) / int(
        cfg.closed_loop.workers
    ) + sum(float(r.get("wall_s", 0.0)) for r in headline) / int(cfg.parallel_runs)
    extra = result_rows(seed_rows, experiment="tabletop_schedules")
    extra += result_rows(headline, experiment="tabletop_schedules_headline")  # own n
    run.write_results(
        result_rows(rows, experiment="tabletop_schedules") + extra,
        claims=[str(c) for c in claims(rows) + headline_claims(headline)],
        policies=[str(p) for p in policies],
        training_s=round(training_s, 1),
        episodes_s=round(episodes_s, 1),
        compute_s=round(training_s + episodes_s, 1),
    )
    plot_suite_trends(
        rows,
        out_dir / "figure_schedules.png",
        title=f"tabletop time-schedule controls ({run.preset})",
    )
    overall = success_rates(rows, lambda r: (r["schedule"], r["fs"]))
    n_jobs = len({(r["suite"], r["task"], r["init_index"]) for r in rows})
    lines = [
        f"# tabletop_schedules: the H10 time-schedule table, preset `{run.preset}`",
        "",
        f"{n_jobs} episodes per cell ({', '.join(suites)}; init states "
        f"0..{cfg.closed_loop.init_states - 1} per task, never a demo's), r={rows[0]['r']}, "
        f"H={rows[0]['H']}, paired: every cell runs the same init states and noise seeds. "
        f"Policies from tabletop_vla preset `{cfg.train_preset}`. Compute, cached work "
        f"included: {training_s:.0f} s of training ({len(policies)} policies) and "
        f"{episodes_s:.0f} s of episodes; this invocation {run.elapsed:.0f} s.",
        "",
        first_bar(rows),
        "",
        "## Ours: success (%), Wilson 95% half-width",
        "",
        schedule_table(rows),
        "",
        "## The paper (standard LIBERO, its H10 time-schedule table)",
        "",
        paper_table(suites),
        "",
        f"## Paired fs={fss[0]} against fs={fss[-1]}",
        "",
        paired_table([r for r in rows if (r["schedule"], fss[-1]) in overall], fss[0], fss[-1]),
        "",
        "## The paper's claims at this scale",
        "",
        *[f"- {c}" for c in claims(rows)],
        "",
        "Mean over suites at fs=1: "
        + ", ".join(
            f"{s}: {rate_cell(overall.get((s, 1)))}"
            for s in dict.fromkeys(r["schedule"] for r in rows)
        ),
        "",
        *seed_lines(rows, seed_rows),
        *headline_lines(headline),
    ]
    atomic_write_text(out_dir / "summary.md", "\n".join(lines))
    print("\n".join(lines))


if __name__ == "__main__":
    main()
