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
    flowvla-train preset=cpu ...                      # the same, as an installed command

In code: ``run = tabletop.train_policy(cfg)``, ``cell = tabletop.evaluate_cell(run,
tabletop.eval_config(cfg), label={"schedule": run.schedule})``; ``train_and_evaluate`` is
the two with the run's rows, video and summary.
"""

from __future__ import annotations

from torchrl_flowvla.experiments.tabletop.main import main

if __name__ == "__main__":
    main()
