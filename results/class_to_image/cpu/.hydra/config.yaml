out_dir: results/class_to_image/cpu
device: cpu
threads: 1
amp: false
compile: false
logger: csv
data:
  data_dir: null
  cifar_dir: null
  test_fraction: 0.2
  seed: 0
model:
  condition_dim: 128
  hidden_dim: 1024
  depth: 4
  time_dim: 128
train:
  seed: 0
  steps: 4000
  warmup_steps: 200
  batch_size: 128
  lr: 0.001
  min_lr: 1.0e-05
  weight_decay: 0.0
  grad_clip: 1.0
  log_every: 50
schedules:
- uniform
- pure_noise
classifier:
  steps: 800
  batch_size: 128
  lr: 0.001
eval:
  flow_steps:
  - 1
  - 10
  samples_per_class: 100
  t_points: 11
