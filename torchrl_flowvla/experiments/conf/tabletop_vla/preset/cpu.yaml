# @package _global_
# One policy over the four suites: about 15 min of training on this 2-core CPU, 0.28M
# parameters (width-16 CNNs, 16 tokens per camera, d=64, depth 3). These are the
# config.yaml defaults, repeated here so the preset reads on its own.
train:
  steps: 6000
  batch_size: 64
data:
  suite_version: 1   # the benchmark version its committed runs name (envs/suites.py);
                     # preset=cpu40 is the 40-task policy on version 2
