"""Does a trained tabletop policy's chunk follow ITS OWN training demo, or the average
demo of the task? A diagnostic of issue 24's object-suite failure.

For every training-split episode of the suite, at a few steps of the episode, the policy's
one-step chunk (fs=1, seeded noise) is compared with the demo's own next H actions: the
cosine between their summed xy motion. The baseline is the task's mean chunk at that step
(the average over its training layouts, what a policy that ignores the layout would
output). A policy that reads its layout has cos(pred, demo) well above cos(mean, demo).

    python scripts/chunk_fit.py run=RUN_DIR data=DATA [suite=object] [at=[0,10,20]]
"""

from __future__ import annotations

from pathlib import Path

import torch
from omegaconf import OmegaConf
from tensordict import TensorDict

from torchrl_flowvla.cli import REQUIRED, script_options
from torchrl_flowvla.data.chunk_loader import split_episodes
from torchrl_flowvla.data.tabletop_dataset import TabletopDemos
from torchrl_flowvla.envs import SUITES
from torchrl_flowvla.experiments.tabletop import trained_tasks
from torchrl_flowvla.policies.checkpoint import load_policy


def cosine(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    return torch.nn.functional.cosine_similarity(a, b, dim=-1)


def main() -> None:
    args = script_options(
        {"run": REQUIRED, "data": REQUIRED, "suite": "object", "at": [0, 10, 20]}, __doc__
    )
    if args.suite not in SUITES:
        raise SystemExit(f"suite={args.suite!r} is not one of {list(SUITES)}")
    torch.set_num_threads(1)
    run_dir = Path(args.run)
    cfg = OmegaConf.load(run_dir.parents[1] / ".hydra" / "config.yaml")
    demos = TabletopDemos(args.data)
    train, _ = split_episodes(
        demos, float(cfg.data.holdout), seed=int(cfg.data.split_seed), tasks=trained_tasks(cfg)
    )
    train = set(train)
    policy = load_policy(run_dir / "policy.pt")
    H = policy.config.H
    episodes = [
        e for e in demos.manifest["episodes"] if e["suite"] == args.suite and e["episode"] in train
    ]
    storage = demos.storage
    print(f"{run_dir}: {len(episodes)} training episodes of {args.suite}, H={H}, fs=1")
    print("| step | cos(pred, own demo) | cos(task mean, own demo) | cos(pred, task mean) |")
    print("|---|---|---|---|")
    for t in args.at:
        chosen = [e for e in episodes if e["length"] > t + H]
        idx = torch.tensor([e["start"] + t for e in chosen])
        obs = storage[idx]["observation"]
        td = TensorDict(
            {"observation": obs.select("image", "wrist_image", "state")}, batch_size=[len(idx)]
        )
        td["language_instruction"] = [demos.instruction(e["task_id"]) for e in chosen]
        gen = torch.Generator().manual_seed(0)
        pred = policy(td, fs=1, generator=gen)["vla_action", "chunk"][..., :2].sum(1)
        demo = torch.stack([storage[e["start"] + t : e["start"] + t + H]["action"] for e in chosen])
        demo = demo[..., :2].sum(1)
        tasks = torch.tensor([e["task"] for e in chosen])
        mean = torch.zeros_like(demo)
        for k in tasks.unique():
            mean[tasks == k] = demo[tasks == k].mean(0)
        print(
            f"| {t} | {cosine(pred, demo).mean():.3f} | {cosine(mean, demo).mean():.3f} | "
            f"{cosine(pred, mean).mean():.3f} |"
        )


if __name__ == "__main__":
    main()
