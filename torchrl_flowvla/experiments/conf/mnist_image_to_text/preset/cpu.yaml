# @package _global_
# The whole study (6 training runs) on a 2-core CPU in well under an hour. Data sizes are the
# paper's; the model is narrower and shallower (d_model 64, 2 layers), trained without dropout
# at lr 2e-3 for 30 epochs.
model:
  encoder_width: 8
  d_model: 64
  depth: 2
  heads: 4
  mlp_dim: 256
  dropout: 0.0
train:
  epochs: 30
  warmup_epochs: 2
  lr: 2.0e-3
ablation:
  encoder_widths: [2, 4, 8]
  big_decoder:
    depth: 4
    mlp_dim: 512
