# @package _global_
# LIBERO's protocol: 50 init states per task on all 10 tasks per suite, policies from
# tabletop_vla's paper preset (a GPU: device=cuda).
closed_loop:
  init_states: 50
  workers: 8
long:
  tasks: [0, 1, 2, 3, 4, 5, 6, 7, 8, 9]
  train_preset: paper
