# @package _global_
# All four suites, 10 init states per task (400 episodes per cell), policies from
# tabletop_vla's cpu preset. Resumable: every policy and every cell is cached.
train_preset: cpu
closed_loop:
  init_states: 10
  workers: 2
