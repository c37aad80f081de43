"""``PAPER.md``: for every table and figure of the paper, our result at one preset beside
the paper's, with a line per claim (holds / does not hold / not testable here, and why).

Reads what the recipes wrote under ``<root>/<name>/<preset>`` (``summary.md``,
``results.json``, the figures) and the step wall times of ``reproduce_<preset>.json``; runs
nothing. The items and their order are :data:`~torchrl_flowvla.experiments.registry.PAPER_ITEMS`;
each item's claims come from its experiment's checker (the toy, MNIST and class-to-image:
:mod:`torchrl_flowvla.experiments.claims`) or from what the experiment wrote
(``results.json["claims"]``).
"""

from __future__ import annotations

import json
import time
from pathlib import Path

from torchrl_flowvla.experiments.claims import Claim
from torchrl_flowvla.experiments.registry import EXPERIMENTS, PAPER_ITEMS, STEPS
from torchrl_flowvla.io import atomic_write_text
from torchrl_flowvla.training.records import run_suite_version, training_seconds

__all__ = ["write_paper"]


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


def _ran_at(preset: str, data: dict | None) -> str:
    """Where a section ran: its preset, and for a tabletop section the suite version of the
    policies it used (each run's results.json) and their demos (the tabletop_vla preset
    they were trained at: its ``data.dart_noise``, null being the dataset's own, plain as
    the recipe writes it), e.g. ``preset `cpu40`, suite version 2, DART demos (noise 0.1),
    50 per task``."""
    out = f"preset `{preset}`"
    runs = data.get("policies") if isinstance(data, dict) else None
    versions = sorted({v for p in runs or () if (v := run_suite_version(Path(p))) is not None})
    if not versions:
        return out
    out += f", suite version {', '.join(map(str, versions))}"
    from torchrl_flowvla.experiments.tabletop import compose_config

    train_preset = (data.get("config") or {}).get("train_preset") or preset
    try:
        demos = compose_config(str(train_preset)).data
    except ValueError:  # no such tabletop_vla preset: the demos are not named by one
        return out
    kind = f"DART demos (noise {demos.dart_noise:g})" if demos.dart_noise else "plain demos"
    return f"{out}, {kind}, {demos.n_per_task} per task"


def _ours(root: Path, item, preset: str, *, pinned: bool) -> list[str]:
    """The section's lines for our result at ``preset``: where it ran, its summary, first
    figure and table, and its claims; ``pinned``: the preset is the item's, not the page's."""
    folder = root / item.name / preset
    summary = folder / "summary.md"
    if not summary.exists():
        return [f"- not run yet at preset `{preset}`: `{folder}` has no summary.md", ""]
    rel = folder.relative_to(root)
    figures = sorted(p.name for p in folder.glob("figure*.png"))
    text = summary.read_text()
    results = folder / "results.json"
    data = json.loads(results.read_text()) if results.exists() else None
    at = _ran_at(preset, data) + (", whatever this page's" if pinned else "")
    lines = [f"**Ours ({at}):** [{rel}/summary.md]({rel}/summary.md)", ""]
    lines += [f"![{f}]({rel}/{f})" for f in figures[:1]] + [""]
    table = _section(text, lambda h: h.startswith("ours"))
    if table:
        lines += [*table, ""]
    found = item.read_claims(folder)
    if found is None:  # results written before the experiment recorded its claims
        found = [
            Claim.parse(x[2:])
            for x in _section(text, lambda h: "claims" in h)
            if x.startswith("- ")
        ]
    claims = [f"- {c}" for c in found]
    if preset == "ci":  # seconds-long runs: the pipeline, never a result
        claims = [f"- not testable at the ci preset (the pipeline only): {c[2:]}" for c in claims]
    return [*lines, "**Claims:**", "", *(claims or ["- none checked"]), ""]


def _compute(
    root: Path, steps, preset: str, record: dict, label: str = ""
) -> tuple[list[str], float]:
    """The compute table's rows for ``steps`` at ``preset``, and their total, counting a
    policy shared by several steps once."""
    lines = []
    seen: dict[str, float] = {}
    total = 0.0
    for step in steps:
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
        lines.append(f"| {step}{label} | {shown} | {rec.get('wall_s', '-')} | {status} |")
    return lines, total + sum(seen.values())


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
    rows, total = _compute(root, STEPS, preset, record)
    totals = [f"Total compute so far: {total:.0f} s ({total / 3600:.1f} h)."]
    for other in dict.fromkeys(p for e in EXPERIMENTS for p in e.also_at if p != preset):
        steps = [e.name for e in EXPERIMENTS if other in e.also_at]
        more, total = _compute(root, steps, other, {}, label=f" at `{other}`")
        if total:  # the sections shown at another preset too
            rows += more
            totals.append(f"At preset `{other}`: {total:.0f} s ({total / 3600:.1f} h) more.")
    lines += [*rows, "", " ".join(totals), ""]
    for item in PAPER_ITEMS:
        lines += [f"## {item.section}", "", f"**The paper:** {item.finding}.", ""]
        if not item.reported:
            lines += ["- not testable here (see above)", ""]
            continue
        own = item.preset or preset
        lines += _ours(root, item, own, pinned=item.preset is not None)
        for other in (p for p in item.also_at if p != own):
            if (root / item.name / other / "summary.md").exists():
                lines += _ours(root, item, other, pinned=True)
    return atomic_write_text(root / "PAPER.md", "\n".join(lines))
