"""The competence-lever table: each pilot row against the baseline row on the same episodes.

A pilot root holds one ``tabletop_vla`` output folder per row (``<root>/<row>/``, written by
``scripts/lever_pilots.sh``); each row's finished run has one closed-loop cell. For each row
the table gives its success with a Wilson 95% interval, its training seconds, steps and
parameters, the thread count it trained with, and the exact McNemar test against the
baseline row on the episodes both ran (same tasks, init states and decoding noise).

    python -m torchrl_flowvla.lever_table root=results/tabletop_levers/dev [baseline=base]

writes ``<root>/summary.md`` and ``<root>/results.json`` (atomically) and prints the table.
``fs=K`` reads only the episodes decoded in K Euler steps (a cell that ran several fs, as
preset ``cpu40``'s gate cell does) and writes ``summary_fs{K}.md`` / ``results_fs{K}.json``.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path

from torchrl_flowvla.evaluation.tables import EPISODE, paired_comparison, success_rates
from torchrl_flowvla.training.records import training_seconds

__all__ = ["lever_rows", "lever_table", "read_row"]


def read_row(row_dir: Path) -> dict | None:
    """One row's run facts and episode rows, or None while it has not finished: its
    ``results.json`` names the run, whose folder holds exactly one closed-loop cell."""
    results_file = row_dir / "results.json"
    if not results_file.exists():
        return None
    results = json.loads(results_file.read_text())
    run_dir = row_dir / "runs" / str(results.get("run"))
    cells = sorted(p.parent for p in run_dir.glob("closed_loop/*/results.json"))
    if not cells:
        return None
    if len(cells) > 1:
        raise ValueError(
            f"{run_dir} holds {len(cells)} finished closed-loop cells; a lever row has one"
        )
    episodes = [
        json.loads(line)
        for line in (cells[0] / "episodes.jsonl").read_text().splitlines()
        if line.strip()
    ]
    overrides_file = row_dir / ".hydra" / "overrides.yaml"
    overrides = overrides_file.read_text() if overrides_file.exists() else ""
    threads = results.get("threads")
    if threads is None:  # runs written before results recorded it: the command's threads=
        threads = next(
            (int(v.split("=")[1]) for v in overrides.split() if v.startswith("threads=")), None
        )
    seed = next((r.get("seed") for r in results.get("rows", []) if "seed" in r), None)
    return {
        "run": results["run"],
        "seed": seed,
        "cell": str(cells[0]),
        "params": results.get("params"),
        "steps": results.get("steps"),
        "train_s": training_seconds(results),
        "threads": threads,
        "episodes": episodes,
    }


def lever_rows(root: str | Path, *, baseline: str = "base", fs: int | None = None) -> list[dict]:
    """Every finished row under ``root`` with its rate and its paired test against
    ``baseline`` (the baseline row first); with ``fs``, over that fs's episodes only."""
    root = Path(root)
    if not root.is_dir():
        raise FileNotFoundError(f"no pilot root at {root}")
    found = {p.name: read_row(p) for p in sorted(root.iterdir()) if p.is_dir()}
    found = {k: v for k, v in found.items() if v is not None}
    if fs is not None:
        for name, row in found.items():
            row["episodes"] = [e for e in row["episodes"] if e["fs"] == fs]
            if not row["episodes"]:
                raise ValueError(f"row {name!r} ran no episode at fs={fs}")
    if baseline not in found:
        raise ValueError(
            f"the baseline row {baseline!r} has not finished under {root} "
            f"(finished: {sorted(found)})"
        )
    base = found[baseline]["episodes"]
    out = []
    for name in [baseline, *sorted(k for k in found if k != baseline)]:
        row = found[name]
        (stats,) = success_rates(row["episodes"], lambda r: "all").values()
        suites = success_rates(row["episodes"], lambda r: r["suite"])
        entry = {
            "row": name,
            **{k: row[k] for k in ("run", "params", "steps", "train_s", "threads")},
            "n": stats["n"],
            "success": stats["rate"],
            "low": stats["low"],
            "high": stats["high"],
            "suites": {s: v["rate"] for s, v in suites.items()},
        }
        if name != baseline:
            test = paired_comparison(base, row["episodes"], keys=EPISODE)
            entry.update(
                paired_n=test["n"],
                only_row=test["b01"],
                only_base=test["b10"],
                p=test["p_value"],
                diff=test["diff"],
            )
        out.append(entry)
    return out


def lever_table(rows: Sequence[dict]) -> str:
    """The markdown table of :func:`lever_rows`."""
    suites = sorted({s for r in rows for s in r["suites"]})
    head = "| row | params | steps | train s | threads | success (95% CI) | "
    head += " | ".join(suites) + " | only row / only base | McNemar p |"
    lines = [head, "|" + "---|" * (8 + len(suites))]
    for r in rows:
        paired = (
            f"{r['only_row']} / {r['only_base']} | {r['p']:.3g}" if "p" in r else "baseline | -"
        )
        per_suite = " | ".join(f"{100 * r['suites'].get(s, float('nan')):.1f}" for s in suites)
        lines.append(
            f"| {r['row']} | {(r['params'] or 0) / 1e6:.2f}M | {r['steps']} | "
            f"{r['train_s']:.0f} | {r['threads']} | {100 * r['success']:.1f} "
            f"({100 * r['low']:.1f}-{100 * r['high']:.1f}) | {per_suite} | {paired} |"
        )
    return "\n".join(lines)


if __name__ == "__main__":  # the command's old path: it lives in torchrl_flowvla.lever_table
    from torchrl_flowvla.lever_table import main

    main()
