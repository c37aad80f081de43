out_dir: runs/tabletop_vla/quick_seed1
device: cpu
logger: csv
threads: 1
resume: true
data:
  path: data/quickstart
  key_map: null
  write_if_missing: true
  suites:
  - goal
  tasks:
  - 0
  - 1
  n_per_task: 50
  image_size: 64
  action_dim: 4
  holdout: 0.1
  split_seed: 0
  random_shift: 0
  color_jitter: 0.0
schedule: shift(4)
policy:
  H: 10
  model_action_dim: 32
  supervise_padded: false
  cameras:
  - image
  - wrist_image
  encoder_width: 16
  tokens_per_camera: 16
  language_layers: 1
  d_model: 64
  depth: 3
  heads: 4
  mlp_dim: 256
  dropout: 0.0
  fs: 1
  normalization: quantile
  drop: []
  pooling: avg
  film: false
  language_mode: words
train:
  steps: 5000
  batch_size: 64
  lr: 0.0003
  final_lr: 3.0e-05
  warmup_steps: 300
  backbone_lr_mult: 1.0
  weight_decay: 1.0e-10
  clip_grad: 1.0
  ema_decay: 0.99
  grad_accum: 1
  amp: null
  compile: false
  log_every: 50
  checkpoint_every: 500
  keep_last: 2
  seed: 1
  prefetch: false
  stop_after: null
closed_loop:
  suites: null
  tasks: null
  init_states: 25
  fs:
  - 1
  - 10
  replan: 10
  seed: 0
  workers: 1
  videos: 2
  max_steps: null
eval:
  t_points: 21
  heldout_samples: 512
