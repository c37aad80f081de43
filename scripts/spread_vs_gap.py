"""Does the fs=10 draw spread predict the fs=1 minus fs=10 success gap? (issue 33, beyond the
paper.) For every policy of a spec file: its decoder diagnostic (fs 1 and 10, noise scale 1)
on the held-out chunks of ``data``, and the success gap of its committed cell that ran fs=1
and fs=10 on the same episodes (paired), both over the suites named (default spatial, goal
and long: the same tasks in suite versions 1 and 2, so version-1 and version-2 policies are
diagnosed on the same observations). Then Spearman's rank correlation of spread against
gap, with its p-value, a scatter figure and a table.

    python scripts/spread_vs_gap.py spec=scripts/spread_vs_gap.json data=/tmp/demos_s2 \\
        out=results/tabletop_decoder/spread_vs_gap

The spec is a list of ``{"name", "checkpoint", "cell", "tasks"}``: ``cell`` an
``episodes.jsonl`` (or its folder), ``tasks`` the task indices the policy was trained on
(of each suite).
"""

from __future__ import annotations

import json
from pathlib import Path

from torchrl_flowvla.cli import REQUIRED, script_options
from torchrl_flowvla.data.chunk_loader import split_episodes
from torchrl_flowvla.data.tabletop_dataset import TabletopDemos
from torchrl_flowvla.evaluation.decoder import decoder_diagnostic
from torchrl_flowvla.evaluation.latency import torch_threads
from torchrl_flowvla.evaluation.tables import EPISODE, paired_comparison
from torchrl_flowvla.io import atomic_write_text, save_figure, write_json
from torchrl_flowvla.policies.checkpoint import load_policy
from torchrl_flowvla.training.records import environment_record


def read_cell(path: Path) -> list[dict]:
    path = path / "episodes.jsonl" if path.is_dir() else path
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def main() -> None:
    args = script_options(
        {
            "spec": REQUIRED,
            "data": REQUIRED,
            "out": REQUIRED,
            "suites": ["spatial", "goal", "long"],
            "samples": 256,
            "draws": 16,
            "threads": 1,
        },  # fmt: skip
        __doc__,
    )
    from scipy.stats import spearmanr

    spec = json.loads(Path(args.spec).read_text())
    demos = TabletopDemos(args.data)
    rows = []
    for entry in spec:
        tasks = [(s, int(t)) for s in args.suites for t in entry["tasks"]]
        _, held = split_episodes(demos, 0.1, seed=0, tasks=tasks)
        policy = load_policy(entry["checkpoint"])
        heldout = demos.chunk_loader(policy.config.H, args.samples, seed=99, episodes=held).sample()
        with torch_threads(args.threads):
            diag = decoder_diagnostic(policy, heldout, fs=[1, 10], noise_scales=[1.0],
                                      draws=args.draws)  # fmt: skip
        by_fs = {r["fs"]: r for r in diag}
        episodes = [e for e in read_cell(Path(entry["cell"])) if e["suite"] in args.suites]
        one = [e for e in episodes if e["fs"] == 1]
        ten = [e for e in episodes if e["fs"] == 10]
        test = paired_comparison(ten, one, keys=EPISODE)  # one - ten
        rows.append({
            "name": entry["name"], "spread10": by_fs[10]["spread"], "spread1": by_fs[1]["spread"],
            "draw_error10": by_fs[10]["draw_error"], "mean_error10": by_fs[10]["mean_error"],
            "success1": test["rate_b"], "success10": test["rate_a"], "gap": test["diff"],
            "n": test["n"], "p_gap": test["p_value"],
        })  # fmt: skip
        print(f"{entry['name']}: spread10 {rows[-1]['spread10']:.4f}, gap "
              f"{100 * rows[-1]['gap']:+.1f} points (n={test['n']})", flush=True)  # fmt: skip
    rho, p = spearmanr([r["spread10"] for r in rows], [r["gap"] for r in rows])
    out = Path(args.out)
    lines = [
        f"# fs=10 draw spread against the fs=1 - fs=10 success gap ({len(rows)} policies)",
        "",
        f"Suites {args.suites}; spread on {args.samples} held-out chunks of `{args.data}`, "
        f"{args.draws} paired draws; gap over each policy's committed cell, paired.",
        "",
        "| policy | spread fs=1 | spread fs=10 | draw error fs=10 | mean error fs=10 | "
        "success fs=1 | fs=10 | gap (points) | n | McNemar p |",
        "|---|---|---|---|---|---|---|---|---|---|",
        *[
            f"| {r['name']} | {r['spread1']:.4f} | {r['spread10']:.4f} | {r['draw_error10']:.4f} | "
            f"{r['mean_error10']:.4f} | {100 * r['success1']:.1f} | {100 * r['success10']:.1f} | "
            f"{100 * r['gap']:+.1f} | {r['n']} | {r['p_gap']:.2g} |"
            for r in rows
        ],
        "",
        f"Spearman rho = {rho:.3f}, p = {p:.3g} (n = {len(rows)} policies).",
    ]
    write_json(out / "spread_vs_gap.json", {"rows": rows, "spearman_rho": rho, "p": p,
                                            "options": vars(args), **environment_record()})  # fmt: skip
    atomic_write_text(out / "summary.md", "\n".join(lines) + "\n")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 3.6))
    ax.scatter([r["spread10"] for r in rows], [100 * r["gap"] for r in rows])
    for r in rows:
        ax.annotate(r["name"], (r["spread10"], 100 * r["gap"]), fontsize=6)
    ax.set_xlabel("fs=10 spread over draws (held-out chunks)")
    ax.set_ylabel("success fs=1 - fs=10 (points)")
    ax.set_title(f"Spearman rho {rho:.2f}, p {p:.2g}, {len(rows)} policies", fontsize=9)
    fig.tight_layout()
    save_figure(fig, out / "spread_vs_gap.png", dpi=120)
    print("\n".join(lines))


if __name__ == "__main__":
    main()
