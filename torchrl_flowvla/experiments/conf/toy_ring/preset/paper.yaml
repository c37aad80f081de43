# @package _global_
# Larger and longer, for a GPU (pass device=cuda).
train:
  seeds: [0, 1, 2]
  n_train: 100000
  steps: 20000
  batch_size: 2048
eval:
  n_heldout: 20000
  t_points: 41
  n_mc: 65536
