"""One recipe over several training seeds: each fs's mean and range over the seeds, and the
fs comparison pooled over them (paired within each seed's episodes).

CPU training is not bit-identical across thread counts and instruction sets, and one run's
sign is not a finding: the quickstart is reported over its training seeds with this.

    python -m torchrl_flowvla.seed_table runs=[OUT_DIR,OUT_DIR,...] [out=DIR]

Each ``OUT_DIR`` is a ``tabletop_vla`` output folder whose finished run has one closed-loop
cell with two or more fs values. Writes ``DIR/summary.md`` and ``DIR/results.json``
(atomically) when ``--out`` is given, and prints the table.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from torchrl_flowvla.evaluation.levers import read_row
from torchrl_flowvla.evaluation.tables import EPISODE, paired_comparison, success_rates

__all__ = ["seed_rows", "seed_table"]


def seed_rows(out_dirs: Sequence[str | Path]) -> dict:
    """Per-seed rates of each fs, their mean and range, and the pooled paired comparison of
    the smallest fs against the largest (episodes pair within a seed: its run key joins the
    episode key)."""
    if len(out_dirs) < 2:
        raise ValueError(f"give two or more seeds' output folders, got {len(out_dirs)}")
    per_seed, pooled = [], []
    for d in out_dirs:
        row = read_row(Path(d))
        if row is None:
            raise ValueError(f"{d} holds no finished run with a closed-loop cell")
        rows = row["episodes"]
        rates = {fs: v["rate"] for fs, v in success_rates(rows, lambda r: r["fs"]).items()}
        per_seed.append(
            {
                "out_dir": str(d),
                "run": row["run"],
                "train_seed": row["seed"],
                "threads": row["threads"],
                "train_s": row["train_s"],
                "n": len(rows) // max(1, len(rates)),
                "rates": rates,
            }
        )
        pooled += [{**r, "run": row["run"]} for r in rows]
    fss = sorted({fs for s in per_seed for fs in s["rates"]})
    if len(fss) < 2:
        raise ValueError(f"the cells evaluate one fs ({fss}); the comparison needs two")
    a, b = fss[0], fss[-1]
    keys = (*EPISODE, "run")
    test = paired_comparison(
        [r for r in pooled if r["fs"] == b], [r for r in pooled if r["fs"] == a], keys=keys
    )  # fs=a against fs=b: b01 = only at fs=a
    summary = {}
    for fs in fss:
        values = [s["rates"][fs] for s in per_seed]
        summary[fs] = {"mean": sum(values) / len(values), "min": min(values), "max": max(values)}
    return {"seeds": per_seed, "fs": summary, "paired": {"fs_a": a, "fs_b": b, **test}}


def seed_table(report: dict) -> str:
    fss = sorted(report["fs"])
    lines = [
        "| seed | run | " + " | ".join(f"fs={fs}" for fs in fss) + " |",
        "|---|---|" + "---|" * len(fss),
    ]
    for s in report["seeds"]:
        cells = " | ".join(f"{100 * s['rates'][fs]:.1f}" for fs in fss)
        lines.append(f"| {s['train_seed']} | `{s['run']}` | {cells} |")
    mean = " | ".join(f"**{100 * report['fs'][fs]['mean']:.1f}**" for fs in fss)
    span = " | ".join(
        f"{100 * report['fs'][fs]['min']:.1f}-{100 * report['fs'][fs]['max']:.1f}" for fs in fss
    )
    lines += [f"| mean | | {mean} |", f"| range | | {span} |"]
    p = report["paired"]
    lines += [
        "",
        f"Pooled over {len(report['seeds'])} seeds ({p['n']} paired episodes): "
        f"{p['b01']} succeed only at fs={p['fs_a']} and {p['b10']} only at fs={p['fs_b']}; "
        f"fs={p['fs_a']} - fs={p['fs_b']} = {100 * p['diff']:+.1f} points "
        f"[{100 * p['diff_low']:+.1f}, {100 * p['diff_high']:+.1f}] (paired bootstrap), "
        f"exact McNemar p = {p['p_value']:.3g}.",
    ]
    return "\n".join(lines)


if __name__ == "__main__":  # the command's old path: it lives in torchrl_flowvla.seed_table
    from torchrl_flowvla.seed_table import main

    main()
