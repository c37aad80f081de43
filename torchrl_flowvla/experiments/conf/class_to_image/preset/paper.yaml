# @package _global_
# Longer training for a GPU (pass device=cuda; use cifar_dir=... for the paper's CIFAR-10).
model:
  hidden_dim: 2048
  depth: 6
train:
  steps: 50000
  batch_size: 256
classifier:
  steps: 4000
eval:
  samples_per_class: 500
  t_points: 21
