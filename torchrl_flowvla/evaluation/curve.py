"""Success against training time: a run's kept checkpoints, each evaluated closed-loop on
the same fixed episodes (their EMA weights), and the point where the curve flattens.

A run trained with ``train.keep_every=N`` keeps its checkpoints at multiples of ``N``. Each
becomes a cached, resumable evaluation cell under ``<run>/curve/<step>/``; the curve is
success (Wilson 95%) against the checkpoint's training seconds and steps. The curve
*flattens* at the first checkpoint whose success is within ``tolerance`` points of the best
rate of every later checkpoint and of itself.

    python -m torchrl_flowvla.training_curve run=RUN_DIR suites=[spatial,object,goal,long] \\
        tasks=[0,1] init_states=10 fs=[1] threads=1

writes ``<run>/curve/curve.json`` and ``curve.png`` (atomically) and prints the table.
"""

from __future__ import annotations

from pathlib import Path

import torch

from torchrl_flowvla.evaluation.closed_loop import Evaluator
from torchrl_flowvla.evaluation.config import EvalConfig
from torchrl_flowvla.evaluation.tables import success_rates
from torchrl_flowvla.io import save_figure
from torchrl_flowvla.policies.checkpoint import load_policy

__all__ = ["curve_points", "flattens_at", "plot_curve"]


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


if __name__ == "__main__":  # the command's old path: it lives in torchrl_flowvla.training_curve
    from torchrl_flowvla.training_curve import main

    main()
