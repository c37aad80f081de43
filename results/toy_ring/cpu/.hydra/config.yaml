out_dir: results/toy_ring/cpu
device: cpu
threads: 1
amp: false
compile: false
logger: csv
toy:
  n_modes: 8
  radius: 4.0
  std: 0.5
conditions:
- none
- group
- mode
schedule: uniform
model:
  condition_dim: 32
  hidden_dim: 256
  depth: 3
  time_dim: 64
train:
  seeds:
  - 0
  - 1
  - 2
  n_train: 20000
  steps: 3000
  batch_size: 512
  lr: 0.001
  weight_decay: 0.0
  betas:
  - 0.9
  - 0.999
  grad_clip: null
  ema_decay: null
  log_every: 100
eval:
  n_heldout: 4000
  t_points: 21
  n_mc: 8192
  flow_steps:
  - 1
  - 10
  follow_corr: 0.9
  follow_rel_gap: 0.25
