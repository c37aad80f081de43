# @package _global_
# Proves the pipeline in well under 2 minutes: 2 goal tasks x 4 demos, a tiny policy.
data:
  suite_version: 1   # its committed results name version 1 (the goal suite is the same in both)
  path: ${out_dir}/data
  suites: [goal]
  tasks: [6, 8]
  n_per_task: 4
  holdout: 0.25
policy:
  H: 4
  encoder_width: 4
  tokens_per_camera: 4
  d_model: 16
  depth: 1
  heads: 2
  mlp_dim: 32
train:
  steps: 30
  batch_size: 8
  warmup_steps: 5
  log_every: 5
  checkpoint_every: 10
eval:
  t_points: 5
  heldout_samples: 32
closed_loop:
  suites: null
  tasks: null
  init_states: 2
  fs: [1, 2]
  replan: 4
  seed: 0
  workers: 1
  videos: 1
  max_steps: 40       # seconds per cell: the pipeline, not a success rate
