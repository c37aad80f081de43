"""Success over fs at each decoding noise scale, beside the decoder diagnostic, and the
schedule claims judged at each scale (issue 33, section 3).

For every policy of a spec file: its closed-loop cells (``episodes.jsonl`` files whose rows
name their ``noise_scale`` off 1) pooled, success per (noise scale, fs), the paired fs=1
against fs=10 at each scale (exact McNemar), and its diagnostic's spread and draw error
(``decoder.json``) at the same (scale, fs). Then, for each pair of policies in ``claims``,
the paired comparisons of the paper's schedule claims at every scale both ran:
``a@fs`` against ``b@fs``.

    python scripts/noise_scale_table.py spec=scripts/noise_scale_cpu40.json \\
        out=results/tabletop_decoder/cpu40

The spec: ``{"reading": "...", "policies": [{"name", "decoder", "cells": [...]}], "claims":
[[name_a, fs_a, name_b, fs_b], ...]}``; paths relative to the repository root; the optional
``reading`` is printed under the table's heading.
"""

from __future__ import annotations

import json
from pathlib import Path

from torchrl_flowvla.cli import REQUIRED, script_options
from torchrl_flowvla.evaluation.tables import paired_comparison
from torchrl_flowvla.experiments.claims import Claim
from torchrl_flowvla.io import atomic_write_text, write_json

FS = (1, 2, 3, 5, 10)


def read_rows(path: Path) -> list[dict]:
    path = path / "episodes.jsonl" if path.is_dir() else path
    rows = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    return [{**r, "noise_scale": float(r.get("noise_scale", 1.0))} for r in rows]


def pooled(cells: list[str], pending: list[str]) -> dict[tuple[float, int], list[dict]]:
    """The rows of every finished cell (its ``summary.md`` written), by (noise scale, fs);
    the others are added to ``pending``. An episode run twice is refused."""
    out: dict[tuple[float, int], list[dict]] = {}
    for cell in cells:
        if not (Path(cell) / "summary.md").exists():
            pending.append(cell)
            continue
        for r in read_rows(Path(cell)):
            out.setdefault((r["noise_scale"], int(r["fs"])), []).append(r)
    for key, rows in out.items():
        episodes = {(r["suite"], r["task"], r["init_index"]) for r in rows}
        if len(episodes) != len(rows):
            raise ValueError(f"an episode appears twice at (noise scale, fs) = {key}")
    return out


def diagnostic(path: str, pending: list[str]) -> dict[tuple[float, int], dict]:
    if not Path(path).exists():
        pending.append(path)
        return {}
    rows = json.loads(Path(path).read_text())["rows"]
    return {(float(r["noise_scale"]), int(r["fs"])): r for r in rows}


def fmt_p(p: float) -> str:
    return f"{p:.2g}"


def points(c: dict) -> str:
    """``rate_b - rate_a`` in points, from the integer counts (so 21.75 reads +21.8)."""
    return f"{(round(c['rate_b'] * c['n']) - round(c['rate_a'] * c['n'])) * 100 / c['n']:+.1f}"


def policy_lines(name: str, cells: dict, diag: dict) -> tuple[list[str], list[dict]]:
    scales = sorted({s for s, _ in cells}, reverse=True)
    lines = [f"### {name}", "", "Success (%) over fs, n episodes per cell; the diagnostic's "
             "spread / draw error of the same (scale, fs) beside (held-out chunks):", "",
             "| noise scale | " + " | ".join(f"fs={f}" for f in FS) + " |",
             "|---|" + "---|" * len(FS)]  # fmt: skip
    records = []
    for s in scales:
        cols = []
        for f in FS:
            rows = cells.get((s, f))
            d = diag.get((s, f))
            cell = (
                "-"
                if rows is None
                else f"{100 * sum(r['success'] for r in rows) / len(rows):.1f} (n={len(rows)})"
            )
            if d is not None:
                cell += f"<br>{d['spread']:.4f} / {d['draw_error']:.4f}"
            cols.append(cell)
            if rows is not None:
                records.append({"policy": name, "noise_scale": s, "fs": f, "n": len(rows),
                                "success": sum(r["success"] for r in rows) / len(rows),
                                **({"spread": d["spread"], "draw_error": d["draw_error"]}
                                   if d else {})})  # fmt: skip
        lines.append(f"| {s:g} | " + " | ".join(cols) + " |")
    lines += ["", "Paired fs=1 against fs=10 (same episodes and noise), exact McNemar:", "",
              "| noise scale | n | fs=1 | fs=10 | fs=1 - fs=10 | p |", "|---|---|---|---|---|---|"]  # fmt: skip
    for s in scales:
        if (s, 1) in cells and (s, 10) in cells:
            c = paired_comparison(cells[(s, 10)], cells[(s, 1)])
            lines.append(f"| {s:g} | {c['n']} | {100 * c['rate_b']:.1f} | {100 * c['rate_a']:.1f} "
                         f"| {points(c)} | {fmt_p(c['p_value'])} |")  # fmt: skip
    return lines + [""], records


def judged(text: str, c: dict, alpha: float = 0.05) -> Claim:
    """``text`` (b beats a) judged on a paired comparison: holds or does not at p < alpha,
    else the direction, not significant."""
    diff, p = c["rate_b"] - c["rate_a"], c["p_value"]
    why = f"{points(c)} points, exact McNemar p = {fmt_p(p)}, n = {c['n']}"
    if diff == 0:
        why = f"a tie, {why}"
    if p < alpha and diff != 0:
        return Claim.judged(text, diff > 0, "holds" if diff > 0 else "does not hold", why)
    verdict = "holds (not significant)" if diff > 0 else "does not hold (not significant)"
    return Claim.judged(text, None, verdict, why)


def main() -> None:
    args = script_options({"spec": REQUIRED, "out": REQUIRED}, __doc__)
    spec = json.loads(Path(args.spec).read_text())
    pending: list[str] = []
    cells = {p["name"]: pooled(p["cells"], pending) for p in spec["policies"]}
    lines = ["# Decoding noise scale on the cpu40 policies (issue 33, section 3)", "",
             f"Generated by `python scripts/noise_scale_table.py spec={args.spec} out={args.out}`"
             " from the committed cells (400 episodes per cell: init states 0-9 of all 40 "
             "tasks, the same episodes and paired noise in every cell; noise scale 1 is the "
             "paper's x0 ~ N(0, I)).", ""]  # fmt: skip
    lines += ["## Ours: success over fs at each noise scale, beside the decoder diagnostic", ""]
    if spec.get("reading"):
        lines += [spec["reading"], ""]
    records, claims, sentences = [], [], []
    for p in spec["policies"]:
        more, rec = policy_lines(p["name"], cells[p["name"]], diagnostic(p["decoder"], pending))
        lines += more
        records += rec
        for sc in sorted({sc for sc, _ in cells[p["name"]]}, reverse=True):
            if (sc, 1) in cells[p["name"]] and (sc, 10) in cells[p["name"]]:
                c = paired_comparison(cells[p["name"]][(sc, 10)], cells[p["name"]][(sc, 1)])
                sentences.append(
                    judged(f"{p['name']}: one step beats ten at noise scale {sc:g}", c)
                )
    lines += ["## The schedule claims at each noise scale", "",
              "| claim | noise scale | n | a | b | b - a | p |", "|---|---|---|---|---|---|---|"]  # fmt: skip
    for a, fa, b, fb in spec["claims"]:
        for s in sorted({s for s, _ in cells[a]} & {s for s, _ in cells[b]}, reverse=True):
            if (s, fa) not in cells[a] or (s, fb) not in cells[b]:
                continue
            c = paired_comparison(cells[a][(s, fa)], cells[b][(s, fb)])
            claims.append({"a": f"{a}@{fa}", "b": f"{b}@{fb}", "noise_scale": s, **c})
            sentences.append(judged(f"{b}@fs={fb} beats {a}@fs={fa} at noise scale {s:g}", c))
            lines.append(f"| {b}@fs={fb} vs {a}@fs={fa} | {s:g} | {c['n']} | {100 * c['rate_a']:.1f} "
                         f"| {100 * c['rate_b']:.1f} | {points(c)} | {fmt_p(c['p_value'])} |")  # fmt: skip
    if pending:
        lines += ["", "Not yet run (rerun this script when they are): "
                  + ", ".join(f"`{p}`" for p in pending) + "."]  # fmt: skip
    out = Path(args.out)
    write_json(out / "noise_scale.json",
               {"cells": records, "claims": claims, "pending": pending, "spec": spec})  # fmt: skip
    lines += ["", "## Claims", "", *[f"- {c}" for c in sentences]]
    # the run directories (each decoder diagnostic's parent's parent): PAPER.md names the
    # preset and suite version it ran at from them
    policies = [str(Path(p["decoder"]).parent.parent) for p in spec["policies"]]
    write_json(out / "results.json",
               {"claims": [str(c) for c in sentences], "pending": pending, "policies": policies})  # fmt: skip
    atomic_write_text(out / "summary.md", "\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
