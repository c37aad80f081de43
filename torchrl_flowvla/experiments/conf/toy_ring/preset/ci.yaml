# @package _global_
# Proves the pipeline in well under 2 minutes on a 2-core CPU.
train:
  seeds: [0, 1]
  n_train: 4000
  steps: 150
  batch_size: 256
eval:
  n_heldout: 800
  t_points: 6
  n_mc: 1024
model:
  hidden_dim: 64
  depth: 2
