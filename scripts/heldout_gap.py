"""The generalization gap of a trained tabletop policy, per suite: the fixed-time v-MSE of
its EMA weights on its training episodes against its held-out ones (the split the recipe
made, from the run's own config), at a few flow times. A diagnostic of issue 24.

    python scripts/heldout_gap.py run=RUN_DIR data=DATA [suites=[object,spatial]] [samples=512]

RUN_DIR holds ``policy.pt``; DATA is the demo set it was trained on.
"""

from __future__ import annotations

import json
from pathlib import Path

import torch
from omegaconf import OmegaConf

from torchrl_flowvla.cli import REQUIRED, script_options
from torchrl_flowvla.components import velocity_profile
from torchrl_flowvla.data.chunk_loader import split_episodes
from torchrl_flowvla.data.tabletop_dataset import TabletopDemos
from torchrl_flowvla.envs import SUITES
from torchrl_flowvla.experiments.tabletop import trained_tasks
from torchrl_flowvla.policies.checkpoint import load_policy

T_POINTS = (0.0, 0.5, 0.9)


def main() -> None:
    args = script_options(
        {"run": REQUIRED, "data": REQUIRED, "suites": list(SUITES), "samples": 512}, __doc__
    )
    unknown = sorted(set(args.suites) - set(SUITES))
    if unknown:
        raise SystemExit(f"unknown suites {unknown}; the suites are {list(SUITES)}")
    torch.set_num_threads(1)
    policy = load_policy(f"{args.run}/policy.pt")
    demos = TabletopDemos(args.data)
    run_dir = Path(args.run)
    config = run_dir.parents[1] / ".hydra" / "config.yaml"  # the recipe's composed config
    if not config.exists():
        raise SystemExit(f"{config} is missing: run must be a tabletop_vla run (OUT/runs/KEY)")
    cfg = OmegaConf.load(config)
    train, held = split_episodes(
        demos, float(cfg.data.holdout), seed=int(cfg.data.split_seed), tasks=trained_tasks(cfg)
    )
    results = json.loads((run_dir / "results.json").read_text())
    if (len(train), len(held)) != (results["train_episodes"], results["heldout_episodes"]):
        raise SystemExit(f"data is not the set {run_dir} was trained on (its split differs)")
    suite_of = {r["episode"]: r["suite"] for r in demos.manifest["episodes"]}
    t = torch.tensor(T_POINTS)
    print(f"| suite | split | episodes | {' | '.join(f'v-MSE t={x}' for x in T_POINTS)} |")
    print("|---|---|---|" + "---|" * len(T_POINTS))
    for suite in args.suites:
        for name, eps in (("train", train), ("held-out", held)):
            chosen = [e for e in eps if suite_of[e] == suite]
            if not chosen:
                continue
            batch = demos.chunk_loader(
                policy.config.H, args.samples, seed=99, episodes=chosen
            ).sample()
            prof = velocity_profile(
                policy.loss_module(), batch, t, batch_size=128,
                generator=torch.Generator().manual_seed(7),
            )  # fmt: skip
            cells = " | ".join(f"{float(v):.3f}" for v in prof["v_mse"])
            print(f"| {suite} | {name} | {len(chosen)} | {cells} |")


if __name__ == "__main__":
    main()
