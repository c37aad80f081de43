"""Success against training time: a run's kept checkpoints, each evaluated closed-loop on
the same fixed episodes (their EMA weights), and the point where the curve flattens.

A run trained with ``train.keep_every=N`` keeps its checkpoints at multiples of ``N``. Each
becomes a cached, resumable evaluation cell under ``<run>/curve/<step>/``; the curve is
success (Wilson 95%) against the checkpoint's training seconds and steps. The curve
*flattens* at the first checkpoint whose success is within ``tolerance`` points of the best
rate of every later checkpoint and of itself.

    python -m torchrl_flowvla.evaluation.curve RUN_DIR suites=[spatial,object,goal,long] \\
        tasks=[0,1] init_states=10 fs=[1] threads=1

writes ``<run>/curve/curve.json`` and ``curve.png`` (atomically) and prints the table.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import torch

from torchrl_flowvla.cli import parse_options
from torchrl_flowvla.envs.suites import resolve_suite_version
from torchrl_flowvla.evaluation.closed_loop import Evaluator
from torchrl_flowvla.evaluation.config import EvalConfig
from torchrl_flowvla.evaluation.tables import success_rates
from torchrl_flowvla.io import save_figure, write_json
from torchrl_flowvla.policies.checkpoint import load_policy

__all__ = ["curve_points", "flattens_at", "plot_curve"]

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


def checkpoints(run_dir: Path) -> list[Path]:
    """The run's Trainer checkpoints, by step."""
    found = sorted((run_dir / "checkpoints").glob("ckpt-*.pt"))
    if not found:
        raise FileNotFoundError(
            f"{run_dir}/checkpoints holds no ckpt-*.pt (train with train.keep_every=N to keep them)"
        )
    return found


def curve_points(run_dir: str | Path, config: EvalConfig, *, threads: int = 1, device="cpu"):
    """One point per kept checkpoint: ``{step, train_s, n, rate, low, high, fs}`` per fs."""
    run_dir = Path(run_dir)
    points = []
    for ckpt in checkpoints(run_dir):
        raw = torch.load(ckpt, map_location="cpu", weights_only=True)
        step, seconds = int(raw["step"]), float(raw.get("train_seconds") or 0.0)
        policy = load_policy(ckpt, device)
        rows = Evaluator(policy, config, run_dir / "curve" / f"{step:08d}", threads=threads).run()
        for fs, stats in success_rates(rows, lambda r: r["fs"]).items():
            points.append({"step": step, "train_s": seconds, "fs": fs, **stats})
    return points


def run_suite_version(run_dir: Path) -> int | None:
    """The suite version of a tabletop_vla run's demos: its results.json's (1 when it names
    none, as every run before version 2), or None before it has one."""
    path = Path(run_dir) / "results.json"
    return int(json.loads(path.read_text()).get("suite_version", 1)) if path.exists() else None


def flattens_at(points: list[dict], tolerance: float = 5.0) -> dict | None:
    """The first point (of one fs) within ``tolerance`` points of the best later rate."""
    points = sorted(points, key=lambda p: p["step"])
    for i, p in enumerate(points):
        best = max(q["rate"] for q in points[i:])
        if 100 * (best - p["rate"]) <= tolerance:
            return p
    return None


def plot_curve(points: list[dict], path: Path, title: str) -> None:
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5.5, 3.4))
    for fs in sorted({p["fs"] for p in points}):
        ps = sorted((p for p in points if p["fs"] == fs), key=lambda p: p["step"])
        x = [p["train_s"] / 60 for p in ps]
        y = [100 * p["rate"] for p in ps]
        err = [
            [100 * (p["rate"] - p["low"]) for p in ps],
            [100 * (p["high"] - p["rate"]) for p in ps],
        ]
        ax.errorbar(x, y, yerr=err, marker="o", capsize=3, label=f"fs={fs}")
    ax.set_xlabel("training time (min)")
    ax.set_ylabel("success (%), Wilson 95%")
    ax.set_ylim(0, 100)
    ax.set_title(title, fontsize=9)
    ax.legend()
    fig.tight_layout()
    save_figure(fig, path, dpi=120)
    plt.close(fig)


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
