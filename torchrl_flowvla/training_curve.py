"""The training-time curve command (:mod:`torchrl_flowvla.evaluation.curve` is the library):
a run's kept checkpoints, each evaluated closed-loop on the same fixed episodes, the table
and the point where the curve flattens.

    python -m torchrl_flowvla.training_curve run=RUN_DIR suites=[spatial,object,goal,long] \\
        tasks=[0,1] init_states=10 fs=[1] threads=1

(``python -m torchrl_flowvla.evaluation.curve`` runs the same.) Writes
``<run>/curve/curve.json`` and ``curve.png`` (atomically) and prints the table.
"""

from __future__ import annotations

import sys
from pathlib import Path

from torchrl_flowvla.cli import parse_options
from torchrl_flowvla.envs.suites import resolve_suite_version
from torchrl_flowvla.evaluation.config import EvalConfig
from torchrl_flowvla.evaluation.curve import (
    checkpoints,
    curve_points,
    flattens_at,
    plot_curve,
)
from torchrl_flowvla.io import write_json
from torchrl_flowvla.training.records import run_suite_version

__all__ = ["OPTIONS", "main"]

OPTIONS = {
    "run": None,
    "suites": ["spatial", "object", "goal", "long"],
    "tasks": None,
    "init_states": 2,
    "init_indices": None,
    "fs": [1],
    "replan": 10,
    "seed": 0,
    "workers": 1,
    "max_steps": None,
    "suite_version": None,  # null: the run's (its results.json; 1 when it names none)
    "threads": 1,
    "tolerance": 5.0,
    "device": "cpu",
}


def main(argv: list[str] | None = None) -> list[dict]:
    opts = parse_options(sys.argv[1:] if argv is None else argv, OPTIONS)
    if opts["run"] is None:
        raise ValueError("run=RUN_DIR is required (a tabletop_vla runs/<key> folder)")
    run_dir = Path(opts["run"])
    config = EvalConfig(
        suites=opts["suites"], tasks=opts["tasks"], init_states=opts["init_states"],
        init_indices=opts["init_indices"], fs=opts["fs"], replan=opts["replan"],
        seed=opts["seed"], workers=opts["workers"], max_steps=opts["max_steps"],
        suite_version=resolve_suite_version(opts["suite_version"], run_suite_version(run_dir)),
    )  # fmt: skip
    checkpoints(run_dir)  # refuses a run without kept checkpoints before any work
    points = curve_points(run_dir, config, threads=int(opts["threads"]), device=opts["device"])
    lines = ["| step | train min | fs | success (95% CI) | n |", "|---|---|---|---|---|"]
    for p in sorted(points, key=lambda p: (p["fs"], p["step"])):
        lines.append(
            f"| {p['step']} | {p['train_s'] / 60:.1f} | {p['fs']} | {100 * p['rate']:.1f} "
            f"({100 * p['low']:.1f}-{100 * p['high']:.1f}) | {p['n']} |"
        )
    flat = {
        fs: flattens_at([p for p in points if p["fs"] == fs], float(opts["tolerance"]))
        for fs in sorted({p["fs"] for p in points})
    }
    for fs, p in flat.items():
        lines.append(
            f"\nfs={fs}: flattens at step {p['step']} ({p['train_s'] / 60:.1f} min of training), "
            f"within {opts['tolerance']} points of every later checkpoint's best."
        )
    write_json(run_dir / "curve" / "curve.json", {"points": points, "flattens": flat,
                                                  "eval": config.identity()})  # fmt: skip
    plot_curve(
        points, run_dir / "curve" / "curve.png", f"success against training time: {run_dir.name}"
    )
    print("\n".join(lines))
    return points


if __name__ == "__main__":
    main()
