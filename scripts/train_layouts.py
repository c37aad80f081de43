"""Closed-loop success of a trained tabletop policy on its OWN training layouts: the init
states its training demos started from (the demo stream), against the evaluation states. A
diagnostic of issue 24: a policy that fails the layouts it was trained on has a control
problem; one that solves them and fails new layouts, a generalization problem.

    python scripts/train_layouts.py run=RUN_DIR data=DATA [suites=[object]] [per_task=10] [fs=1]

RUN_DIR is a tabletop_vla run (OUT/runs/KEY) trained on DATA. The first ``per_task``
training-split episodes of each task are replayed from their init states (same r, same
decoding seed as the run's own cells); the cell is cached, resumable, under
``RUN_DIR/train_layouts/``.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from omegaconf import OmegaConf

from torchrl_flowvla.cli import REQUIRED, script_options
from torchrl_flowvla.data.chunk_loader import split_episodes
from torchrl_flowvla.data.tabletop_dataset import TabletopDemos
from torchrl_flowvla.envs import SUITES, TabletopEnv
from torchrl_flowvla.evaluation.closed_loop import Evaluator
from torchrl_flowvla.evaluation.config import EvalConfig
from torchrl_flowvla.evaluation.statistics import wilson_interval
from torchrl_flowvla.experiments.tabletop import trained_tasks
from torchrl_flowvla.policies.checkpoint import load_policy


def demo_env(queue, *, image_size=64, wrist=True, max_steps=None, **_):
    """The evaluator's env, on the demo init-state stream (the training layouts)."""
    return TabletopEnv(
        jobs=queue,
        image_size=image_size,
        wrist_camera="wrist" if wrist else None,
        max_steps=max_steps,
        init_set="demo",
    )


def main() -> None:
    args = script_options(
        {
            "run": REQUIRED,
            "data": REQUIRED,
            "suites": ["object"],
            "per_task": 10,
            "fs": 1,
            "replan": 10,
        },
        __doc__,
    )
    unknown = sorted(set(args.suites) - set(SUITES))
    if unknown:
        raise SystemExit(f"unknown suites {unknown}; the suites are {list(SUITES)}")
    if args.per_task < 1:
        raise SystemExit(f"per_task must be >= 1, got {args.per_task}")
    run_dir = Path(args.run)
    config = run_dir.parents[1] / ".hydra" / "config.yaml"
    if not config.exists():
        raise SystemExit(f"{config} is missing: run must be a tabletop_vla run (OUT/runs/KEY)")
    cfg = OmegaConf.load(config)
    demos = TabletopDemos(args.data)
    train, _ = split_episodes(
        demos, float(cfg.data.holdout), seed=int(cfg.data.split_seed), tasks=trained_tasks(cfg)
    )
    train = set(train)
    rows = []
    for suite in args.suites:
        for task in range(10):
            inits = sorted(
                e["init_index"]
                for e in demos.manifest["episodes"]
                if e["suite"] == suite and e["task"] == task and e["episode"] in train
            )[: args.per_task]
            if not inits:
                continue
            ev = EvalConfig(
                suites=[suite], tasks=[task], init_indices=inits, init_states=len(inits),
                fs=[args.fs], replan=args.replan, seed=0, workers=1,
            )  # fmt: skip
            out = run_dir / "train_layouts" / f"{suite}_t{task}_fs{args.fs}"
            rows += Evaluator(
                load_policy(run_dir / "policy.pt"), ev, out,
                env_factory=demo_env, backend="batched", progress=False,
            ).run()  # fmt: skip
    wins = [r["success"] for r in rows]
    lo, hi = wilson_interval(sum(wins), len(wins))
    by_task = {}
    for r in rows:
        by_task.setdefault((r["suite"], r["task"]), []).append(r["success"])
    print(f"{run_dir}: training layouts, fs={args.fs}, r={args.replan}")
    print(" ".join(f"{s}{t}:{sum(v)}/{len(v)}" for (s, t), v in sorted(by_task.items())))
    print(
        f"success {100 * np.mean(wins):.1f}% ({100 * lo:.1f}-{100 * hi:.1f}), {len(wins)} episodes"
    )
    summary = {"run": str(run_dir), "fs": args.fs, "success": float(np.mean(wins)), "n": len(wins)}
    print(json.dumps(summary))


if __name__ == "__main__":
    main()
