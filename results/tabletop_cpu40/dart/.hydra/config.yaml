out_dir: results/tabletop_cpu40/dart
device: cpu
logger: csv
threads: 1
resume: true
data:
  path: /tmp/demos_s2_dart01
  key_map: null
  write_if_missing: true
  suites:
  - spatial
  - object
  - goal
  - long
  tasks:
  - 0
  - 1
  - 2
  - 3
  - 4
  - 5
  - 6
  - 7
  - 8
  - 9
  n_per_task: 50
  image_size: 64
  resize: false
  action_dim: 4
  suite_version: 2
  holdout: 0.1
  split_seed: 0
  random_shift: 0
  color_jitter: 0.0
  early_steps: 0
  early_weight: 1.0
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
  max_instruction_len: 24
  d_model: 64
  depth: 3
  heads: 4
  mlp_dim: 256
  dropout: 0.0
  fs: 1
  normalization: quantile
  drop: []
  action_low: -1.0
  action_high: 1.0
  prefix_cache: true
  pooling: avg
  film: false
  language_mode: words
  backbone: cnn
  vlm: null
  freeze_backbone: false
  language_keypoints: 0
  aux_target_weight: 0.0
train:
  steps: 16000
  lr: 0.001
  final_lr: 3.0e-05
  warmup_steps: 300
  backbone_lr_mult: 1.0
  betas:
  - 0.9
  - 0.95
  eps: 1.0e-08
  weight_decay: 1.0e-10
  clip_grad: 1.0
  ema_decay: 0.99
  grad_accum: 1
  amp: null
  compile: false
  log_every: 50
  checkpoint_every: 500
  keep_last: 2
  seed: 0
  keep_every: 4000
  batch_size: 64
  prefetch: false
  stop_after: null
closed_loop:
  suites: null
  tasks: null
  init_states: 10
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
