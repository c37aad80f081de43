# @package _global_
# The paper's tiny model (appendix tables "Architecture" and "Training hyperparameters",
# tiny column), for a GPU: pass device=cuda. A 4-layer SigLIP-So400m slice (width 1152,
# 16 heads, patch 14, run at 224 px: the 64 px cameras are resized) and a 4-layer Gemma of
# width 512 (8 heads, one KV head of width 64), random init, under a 4-layer SimVLA head of
# width 768. 50k steps at batch 64, peak lr 1e-4 -> 1e-5 after 1k warmup steps, backbone
# lr multiplier 0.1, EMA 0.99. The WordTokenizer serves the instruction unless
# policy.vlm.tokenizer_path names a local Hugging Face tokenizer.
device: cuda
policy:
  H: 10
  model_action_dim: 32
  backbone: siglip_gemma
  vlm:
    siglip_layers: 4
    siglip_width: 1152
    siglip_heads: 16
    siglip_mlp: 4304
    patch_size: 14
    image_size: 224
    gemma_layers: 4
    gemma_width: 512
    gemma_mlp: 2048
    gemma_heads: 8
    gemma_kv_heads: 1
    gemma_head_dim: 64
    pretrained_path: null
    tokenizer_path: null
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
