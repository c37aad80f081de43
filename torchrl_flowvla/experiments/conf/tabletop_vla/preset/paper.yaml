# @package _global_
# The paper's tiny-ablation table (appendix), for a GPU: pass device=cuda. The paper's
# SigLIP/Gemma backbone cannot be downloaded here, so our encoders run at a GPU width.
device: cuda
policy:
  H: 10
  model_action_dim: 32
  encoder_width: 64
  tokens_per_camera: 64
  language_layers: 2
  d_model: 768
  depth: 4
  heads: 12
  mlp_dim: 3072
train:
  steps: 50000
  batch_size: 64
  lr: 1.0e-4
  final_lr: 1.0e-5
  warmup_steps: 1000
  backbone_lr_mult: 0.1
  ema_decay: 0.99
  weight_decay: 1.0e-10
  clip_grad: 1.0
  checkpoint_every: 2000
  log_every: 100
eval:
  heldout_samples: 4096
