out_dir: results/mnist_image_to_text/cpu
device: cpu
threads: 1
amp: false
compile: false
logger: csv
resume: true
data:
  data_dir: null
  test_fraction: 0.2
  n_train: 3750
  n_test: 625
  seed: 0
model:
  encoder_width: 8
  encoder_downsamples: 5
  d_model: 64
  depth: 2
  heads: 4
  mlp_dim: 256
  dropout: 0.0
  aligned_positions: true
train:
  seed: 0
  epochs: 30
  warmup_epochs: 2
  batch_size: 128
  lr: 0.002
  min_lr: 1.0e-06
  weight_decay: 0.01
  grad_clip: 1.0
  log_every: 20
  ce_weight: 2.0
schedules:
- uniform
- beta(0.5, 1.0)
- pure_noise
ablation:
  schedule: beta(0.5, 1.0)
  encoder_widths:
  - 2
  - 4
  - 8
  big_decoder:
    depth: 4
    mlp_dim: 512
eval:
  flow_steps:
  - 1
  - 10
  t_points: 11
  batch_size: 125
