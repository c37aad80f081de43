"""Train a one-step-capable FlowVLAPolicy on the tabletop demos (the paper's VLA recipe).

  1. the demo dataset (written first by the expert writer if it is missing);
  2. whole episodes held out per task; word vocabulary and norm stats from the data;
  3. a FlowVLAPolicy trained with the Trainer under any time schedule (EMA, warmup-cosine,
     clipping, checkpoints; a killed run resumes from its last checkpoint);
  4. the held-out fixed-time v-MSE profile of the EMA weights, summed over the supervised
     dims, in the paper's coordinate (t = 0 noise) with OpenPI's tau = 1 - t on a second axis;
  5. with ``closed_loop`` set, closed-loop success at each fs on the evaluation init states
     (never a demo's), the paired fs comparison, the per-query latency of each fs and a
     video of one success (the evaluator; cached and resumable per evaluation config).

Every run is cached under ``out_dir/runs/<config hash>/`` with its checkpoints and its
inference weights (``policy.pt``, the EMA), so a study that is killed resumes where it
stopped. The pipeline is :mod:`torchrl_flowvla.experiments.tabletop`; the config and its
presets are ``torchrl_flowvla/experiments/conf/tabletop_vla/``.

    python recipes/tabletop_vla/train.py preset=quick|ci|cpu|paper schedule=uniform out_dir=...
"""

from __future__ import annotations

import hydra
from omegaconf import DictConfig

from torchrl_flowvla.experiments import tabletop


@hydra.main(
    config_path="pkg://torchrl_flowvla.experiments.conf.tabletop_vla",
    config_name="config",
    version_base="1.3",
)
def main(cfg: DictConfig) -> None:
    tabletop.train_and_evaluate(cfg)


if __name__ == "__main__":
    main()
