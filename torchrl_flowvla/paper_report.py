"""``PAPER.md``: for every table and figure of the paper, our result at one preset beside
the paper's, with a line per claim (holds / does not hold / not testable here, and why).

Reads what the recipes wrote under ``<root>/<name>/<preset>`` (``summary.md``,
``results.json``, the figures) and the step wall times of ``reproduce_<preset>.json``; runs
nothing. The toy's, MNIST's and class-to-image's claims are checked here from their rows;
the tabletop recipes check their own and list them in their summaries.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

from torchrl_flowvla.io import atomic_write_text
from torchrl_flowvla.training.recipe import training_seconds

__all__ = ["write_paper", "SECTIONS"]

#: (paper item, step, what the paper shows); step None: not testable here
SECTIONS = (
    (
        "Section 3, Fig. 1: the 8-mode ring toy",
        "toy_ring",
        "condition strength shapes R_v(t,c): R_v(0) falls from the unconditioned ring to exact "
        "mode identity, and the learned v-MSE follows the oracle",
    ),
    (
        "Section 4, Figs. 4-6: image-to-text MNIST and its ablations",
        "mnist_image_to_text",
        "high-noise training (Beta(0.5,1)) and pure noise decode well in one step; a weaker "
        "encoder degrades one-step, and a larger decoder does not compensate",
    ),
    (
        "Section 4, the class-to-image contrast",
        "class_to_image",
        "a sparse condition: a U-shaped v-MSE profile with its minimum mid-path, and one step "
        "worse than ten",
    ),
    (
        "Section 5, Table: H10 time-schedule controls",
        "tabletop_schedules",
        "high-noise schedules improve one-step; under shift(4) one step matches or beats ten; "
        "shift(8) hurts ten-step most; pure noise is competitive at one step",
    ),
    (
        "Section 5, Fig.: velocity-field diagnostics (and our one-step readiness)",
        "tabletop_profiles",
        "VLA v-MSE profiles are lowest at the noise end and rise toward data; class-to-image is "
        "U-shaped",
    ),
    (
        "Section 5, Fig.: action-horizon controls",
        "tabletop_horizon",
        "the one-step advantage shrinks as H grows; high noise still beats uniform at each H",
    ),
    (
        "Section 5, Table: condition ablations",
        "tabletop_conditions",
        "no state is catastrophic, no image keeps non-trivial success, no prompt hurts Goal most",
    ),
    (
        "Section 5, Table: the full-encoder model (H10 alpha=3)",
        None,
        "not testable here: the full-encoder model (a SigLIP + Gemma stack, 256 x 150k steps) "
        "needs a GPU; tabletop_vla's paper preset is our closest, on a GPU (device=cuda)",
    ),
    (
        "Section 6, Fig. and appendix tables: LIBERO-Plus distribution shift",
        "tabletop_shift_sweep",
        "all 18 comparable recipes on or above the one-step = ten-step diagonal, mean margin +5.4",
    ),
    (
        "Section 6, Fig.: LIBERO-Pro robustness probe",
        "tabletop_robustness",
        "one step is not more brittle: 15 of 16 cells within 5 points of ten steps",
    ),
    (
        "Section 6, Table: real-robot bimanual tasks",
        None,
        "not testable here: it needs the Yam robot and pi0.5 fine-tunes; no simulator stands in",
    ),
    (
        "Appendix, Table: padded-action supervision",
        "tabletop_padded",
        "masking the loss to the physical dims beats supervising all 32 at one step",
    ),
    (
        "Appendix, Table: H10 replanning sensitivity",
        "tabletop_replan",
        "a checkpoint looks much worse under r=1 or 2 than r=5 or 10",
    ),
)


def _section(text: str, match) -> list[str]:
    """The lines of the first ``## `` section whose heading satisfies ``match``."""
    out, inside = [], False
    for line in text.splitlines():
        if line.startswith("## "):
            if inside:
                break
            inside = match(line[3:].lower())
            continue
        if inside:
            out.append(line)
    while out and not out[-1].strip():
        out.pop()
    while out and not out[0].strip():
        out.pop(0)
    return out


def _rows(folder: Path) -> list[dict]:
    data = json.loads((folder / "results.json").read_text())
    return data["rows"] if isinstance(data, dict) else data


def _mean(values) -> float:
    values = list(values)
    return sum(values) / len(values)


def toy_claims(folder: Path) -> list[str]:
    rows = _rows(folder)
    oracle = {r["condition"]: r["value"] for r in rows if r["metric"] == "oracle_R_v"}
    learned: dict = {}
    for r in rows:
        if r["metric"] == "v_mse":
            learned.setdefault(r["condition"], []).append(r["value"])
    ed: dict = {}
    for r in rows:
        if r["metric"] == "conditional_energy_distance":
            ed.setdefault((r["condition"], r["fs"]), []).append(r["value"])
    order = [c for c in ("none", "group", "mode") if c in oracle]
    out = []
    if len(order) >= 2:
        r0 = [oracle[c][0] for c in order]
        l0 = [_mean(p[0] for p in learned[c]) for c in order]
        falls = all(a > b for a, b in zip(r0, r0[1:], strict=False)) and all(
            a > b for a, b in zip(l0, l0[1:], strict=False)
        )
        out.append(
            f"R_v(0) falls as the condition strengthens ({' > '.join(order)}): "
            f"{'holds' if falls else 'does not hold'}: oracle "
            + ", ".join(f"{c} {v:.3f}" for c, v in zip(order, r0, strict=False))
            + "; learned "
            + ", ".join(f"{c} {v:.3f}" for c, v in zip(order, l0, strict=False))
        )
        rel = [abs(lv - ov) / ov for lv, ov in zip(l0, r0, strict=False)]
        out.append(
            "the learned v-MSE(0) follows the oracle (within 10%): "
            f"{'holds' if max(rel) <= 0.1 else 'does not hold'}: relative gaps "
            + ", ".join(f"{c} {100 * g:.1f}%" for c, g in zip(order, rel, strict=False))
        )
        fss = sorted({fs for _, fs in ed})
        if len(fss) >= 2:
            gaps = [_mean(ed[(c, fss[0])]) - _mean(ed[(c, fss[-1])]) for c in order]
            shrinks = all(a > b for a, b in zip(gaps, gaps[1:], strict=False))
            out.append(
                f"the one-step gap (energy distance fs={fss[0]} - fs={fss[-1]}) shrinks as the "
                f"condition resolves the target: {'holds' if shrinks else 'does not hold'}: "
                + ", ".join(f"{c} {g:.3f}" for c, g in zip(order, gaps, strict=False))
            )
    return out or ["not testable: the toy's results hold fewer than two conditions"]


def mnist_claims(folder: Path) -> list[str]:
    rows = _rows(folder)
    em = {}
    for r in rows:
        if r["metric"] == "exact_match":
            key = (r["schedule"], r["encoder_width"], r["decoder_depth"])
            em.setdefault(key, {})[r["fs"]] = r["value"]
    out = []
    widths = sorted({k[1] for k in em})
    top, depth = widths[-1], min(k[2] for k in em)
    base = {k[0]: v for k, v in em.items() if k[1] == top and k[2] == depth}
    uniform = base.get("uniform")
    for s, v in base.items():
        if s != "uniform" and uniform and 1 in v:
            out.append(
                f"{s} beats uniform at fs=1 (exact match): "
                f"{'holds' if v[1] > uniform[1] else 'does not hold'}: "
                f"{100 * v[1]:.1f}% vs {100 * uniform[1]:.1f}%"
            )
    ab = {k: v for k, v in em.items() if k[2] == depth and k[0] != "uniform"}
    sched = [k[0] for k in ab if k[1] != top]
    if sched:
        s = sched[0]
        series = [(w, em[(s, w, depth)][1]) for w in widths if (s, w, depth) in em]
        mono = all(a[1] <= b[1] for a, b in zip(series, series[1:], strict=False))
        out.append(
            f"a weaker encoder degrades one-step ({s}): {'holds' if mono else 'does not hold'}: "
            + ", ".join(f"width {w} {100 * v:.1f}%" for w, v in series)
        )
        deep = [k for k in em if k[0] == s and k[1] == widths[0] and k[2] > depth]
        if deep:
            d, best = em[deep[0]][1], em[(s, top, depth)][1]
            out.append(
                f"a larger decoder does not compensate a weak encoder: "
                f"{'holds' if d < best else 'does not hold'}: width {widths[0]} with depth "
                f"{deep[0][2]} {100 * d:.1f}% vs width {top} {100 * best:.1f}% at fs=1"
            )
    return out or ["not testable: no exact-match rows"]


def class_to_image_claims(folder: Path) -> list[str]:
    rows = _rows(folder)
    out = []
    for r in rows:
        if r["metric"] == "v_mse" and r["schedule"] == "uniform":
            v, t = r["value"], r["t"]
            k = min(range(len(v)), key=v.__getitem__)
            mid = 0.1 < t[k] < 0.9
            out.append(
                f"the uniform profile is U-shaped with its minimum mid-path: "
                f"{'holds' if mid else 'does not hold'}: minimum {v[k]:.1f} at t={t[k]:.2f}, "
                f"{v[0]:.1f} at t=0, {v[-1]:.1f} at t=1"
            )
    acc = {
        (r["schedule"], r["fs"]): r["value"] for r in rows if r["metric"] == "classifier_accuracy"
    }
    fss = sorted({fs for s, fs in acc if s == "uniform"})
    if len(fss) >= 2:
        a, b = acc[("uniform", fss[0])], acc[("uniform", fss[-1])]
        out.append(
            f"under uniform, one step is worse than {fss[-1]} (class accuracy): "
            f"{'holds' if a < b else 'does not hold'}: {100 * a:.1f}% vs {100 * b:.1f}%"
        )
    return out or ["not testable: no uniform rows"]


CHECKERS = {
    "toy_ring": toy_claims,
    "mnist_image_to_text": mnist_claims,
    "class_to_image": class_to_image_claims,
}


#: overrides that only say where and how to run, not what
_NEUTRAL = (
    "preset=",
    "root=",
    "data_path=",
    "data.path=",
    "out_dir=",
    "device=",
    "threads=",
    "study=",
    "parallel_runs=",
)


def _narrowing_overrides(folder: Path, data: dict | None = None) -> list[str]:
    """The overrides that change what the step's results cover, e.g. ``horizon.H=[10,20]``
    or ``train_missing=false``: the step is then partial. Read from results.json (the run
    that wrote the results) when it records them, else from the Hydra record of the last
    run (which a later, killed run may have rewritten)."""
    if isinstance(data, dict) and isinstance(data.get("overrides"), list):
        items = [str(o) for o in data["overrides"]]
    else:
        path = folder / ".hydra" / "overrides.yaml"
        if not path.exists():
            return []
        lines = path.read_text().splitlines()
        items = [line[2:].strip() for line in lines if line.startswith("- ")]
    return [o for o in items if not o.lstrip("+~").startswith(_NEUTRAL)]


def _training_s(run_dir: Path) -> float:
    try:
        return training_seconds(json.loads((run_dir / "results.json").read_text()))
    except (OSError, json.JSONDecodeError):
        return 0.0


def write_paper(root: str | Path, preset: str) -> Path:
    root = Path(root)
    record_path = root / f"reproduce_{preset}.json"
    record = json.loads(record_path.read_text()) if record_path.exists() else {}
    lines = [
        f"# The paper, rebuilt at preset `{preset}`",
        "",
        f"Written by `python -m torchrl_flowvla.reproduce preset={preset} root={root}` on "
        f"{time.strftime('%Y-%m-%d %H:%M')}. Each section: the paper's finding, ours (the "
        "recipe's summary and figure), and a line per claim. Paper coordinate: t=0 noise, "
        "t=1 data.",
        "",
        "## Compute per step",
        "",
        "Compute counts cached work: for the tabletop steps, the training wall time of every "
        "policy the step used (each run's results.json) plus its episodes' wall time over the "
        "evaluation workers; for the others, the recipe's recorded wall time. The total counts "
        "a policy shared by several steps once.",
        "",
        "| step | compute (s) | last invocation (s) | status |",
        "|---|---|---|---|",
    ]
    seen: dict[str, float] = {}
    total = 0.0
    from torchrl_flowvla.reproduce import STEPS

    for step in STEPS:
        folder = root / step / preset
        rec = record.get(step, {})
        compute = None
        data = None
        if (folder / "results.json").exists():
            data = json.loads((folder / "results.json").read_text())
            if isinstance(data, dict) and "policies" in data:
                compute = float(data.get("compute_s") or 0.0)
                total += float(data.get("episodes_s") or 0.0)
                for p in data["policies"]:
                    seen.setdefault(p, _training_s(Path(p)))
            elif isinstance(data, dict) and data.get("wall_time_s") is not None:
                compute = float(data["wall_time_s"])
                total += compute
        status = "done" if (folder / "summary.md").exists() else "not run"
        narrowed = _narrowing_overrides(folder, data)
        pending = data.get("pending") if isinstance(data, dict) else None
        if pending and status == "done":
            narrowed = [*narrowed, f"pending: {', '.join(map(str, pending))}"]
        if narrowed and status == "done":
            status = f"partial ({', '.join(narrowed)})"
        if rec.get("exit"):
            status = f"failed (exit {rec['exit']})"
        shown = "-" if compute is None else f"{compute:.0f}"
        lines.append(f"| {step} | {shown} | {rec.get('wall_s', '-')} | {status} |")
    total += sum(seen.values())
    lines += ["", f"Total compute so far: {total:.0f} s ({total / 3600:.1f} h).", ""]
    for title, step, finding in SECTIONS:
        lines += [f"## {title}", "", f"**The paper:** {finding}.", ""]
        if step is None:
            lines += ["- not testable here (see above)", ""]
            continue
        folder = root / step / preset
        summary = folder / "summary.md"
        if not summary.exists():
            lines += [f"- not run yet at preset `{preset}`: `{folder}` has no summary.md", ""]
            continue
        rel = folder.relative_to(root)
        figures = sorted(p.name for p in folder.glob("figure*.png"))
        lines += [f"**Ours:** [{rel}/summary.md]({rel}/summary.md)", ""]
        lines += [f"![{f}]({rel}/{f})" for f in figures[:1]] + [""]
        text = summary.read_text()
        table = _section(text, lambda h: h.startswith("ours"))
        if table:
            lines += [*table, ""]
        if step in CHECKERS:
            claims = [f"- {c}" for c in CHECKERS[step](folder)]
        else:
            claims = [x for x in _section(text, lambda h: "claims" in h) if x.startswith("- ")]
        if preset == "ci":  # seconds-long runs: the pipeline, never a result
            claims = [
                f"- not testable at the ci preset (the pipeline only): {c[2:]}" for c in claims
            ]
        lines += ["**Claims:**", "", *(claims or ["- none checked"]), ""]
    return atomic_write_text(root / "PAPER.md", "\n".join(lines))
