# @package _global_
# LIBERO's protocol: 50 init states per task, policies from tabletop_vla's paper preset
# (a GPU: device=cuda).
train_preset: paper
closed_loop:
  init_states: 50
  workers: 8
