# @package _global_
# The paper's full-encoder model (appendix, "Full encoder" column), for a GPU: all 27
# SigLIP-So400m layers and the first 4 pretrained PaliGemma (gemma_2b, width 2048) layers,
# loaded from a local PaliGemma checkpoint in Hugging Face format (nothing is downloaded):
#   python recipes/tabletop_vla/train.py preset=paper_full \
#       policy.vlm.pretrained_path=/path/to/paligemma-3b-pt-224 \
#       policy.vlm.tokenizer_path=/path/to/paligemma-3b-pt-224
# The checkpoint's config sets the tower sizes; the layer counts slice it. The same SimVLA
# head (4 layers, width 768); 150k steps at batch 256, peak lr 2e-4 -> 2e-5 after 1k warmup
# steps, backbone lr multiplier 0.1, EMA 0.99.
device: cuda
policy:
  H: 10
  model_action_dim: 32
  backbone: siglip_gemma
  vlm:
    siglip_layers: 27
    gemma_layers: 4
    image_size: null     # the checkpoint's (224)
    pretrained_path: ???
    tokenizer_path: null
  d_model: 768
  depth: 4
  heads: 12
  mlp_dim: 3072
train:
  steps: 150000
  batch_size: 256
  lr: 2.0e-4
  final_lr: 2.0e-5
  warmup_steps: 1000
  backbone_lr_mult: 0.1
  ema_decay: 0.99
  weight_decay: 1.0e-10
  clip_grad: 1.0
  checkpoint_every: 5000
  log_every: 100
eval:
  heldout_samples: 4096
