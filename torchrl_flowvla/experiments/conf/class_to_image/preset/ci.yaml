# @package _global_
model:
  condition_dim: 16
  hidden_dim: 64
  depth: 2
  time_dim: 16
train:
  steps: 40
  warmup_steps: 5
  batch_size: 64
classifier:
  steps: 30
eval:
  samples_per_class: 8
  t_points: 3
