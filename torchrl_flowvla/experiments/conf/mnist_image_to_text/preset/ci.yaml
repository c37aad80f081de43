# @package _global_
# Proves the pipeline in under 2 minutes on a 2-core CPU; the numbers mean nothing.
data:
  n_train: 96
  n_test: 32
model:
  encoder_width: 4
  d_model: 32
  depth: 1
  heads: 2
  mlp_dim: 64
train:
  epochs: 1
  warmup_epochs: 0
  batch_size: 32
schedules: [uniform, pure_noise]
ablation:
  encoder_widths: [2, 4]
  big_decoder:
    depth: 2
    mlp_dim: 128
eval:
  t_points: 3
  batch_size: 32
